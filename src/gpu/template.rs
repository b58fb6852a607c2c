//! WGSL programs generated from the shader files.
//!
//! WGSL has no includes, constants set from outside or code generation, so the engine does those
//! three things to the text, the same way for every kernel:
//! - a line `// @part NAME` is replaced by the shared part `shaders/NAME.wgsl` (declarations
//!   several programs use: a `Params` struct and its bindings, helpers). Module-scope
//!   declarations may come in any order, so a part may be spliced in anywhere at module scope.
//! - [`Template::set`] rewrites the value of a module-scope `const NAME: T = ...;` or
//!   `alias NAME = ...;`, keeping its comment.
//! - [`Template::fill`] replaces a marker line `// @NAME`, or the region from `// @NAME_BEGIN`
//!   to `// @NAME_END`, with generated code.
//!
//! Every file as it stands (parts spliced) is the default variant and valid WGSL, so naga checks
//! it without an adapter. Generated programs are not cached here: the device's pipeline cache is
//! keyed by the program's key and generates the source only when it has no pipeline for it.

use super::ShaderSource;
use std::fmt::{Display, Write};

/// `code` with every `// @part NAME` line replaced by that part from `parts` (name, text),
/// itself expanded. Panics on an unknown part: the shader files are part of the program.
pub fn splice_parts(code: &str, parts: &[(&str, &str)]) -> String {
    let mut out = String::with_capacity(code.len());
    for line in code.lines() {
        match line.trim().strip_prefix("// @part ") {
            Some(name) => {
                let (_, text) = parts
                    .iter()
                    .find(|(n, _)| *n == name.trim())
                    .unwrap_or_else(|| panic!("shader part '{name}' is not in ops::SHADER_PARTS"));
                out.push_str(&splice_parts(text, parts));
            }
            None => {
                out.push_str(line);
                out.push('\n');
            }
        }
    }
    out
}

/// One generated variant of a shader program.
pub struct Template<'a> {
    key: String,
    base: &'a str,
    consts: Vec<(&'static str, String)>,
    fills: Vec<(String, String)>,
}

impl<'a> Template<'a> {
    /// A variant of `base` (a shader file with its parts spliced) cached under `key`.
    pub fn new(base: &'a ShaderSource, key: impl Into<String>) -> Self {
        Self { key: key.into(), base: &base.code, consts: Vec::new(), fills: Vec::new() }
    }
    /// Sets module constant (or alias) `name` to the WGSL expression `value`.
    pub fn set(mut self, name: &'static str, value: impl Display) -> Self {
        self.consts.push((name, value.to_string()));
        self
    }
    /// Sets a `u32` module constant.
    pub fn set_u32(self, name: &'static str, value: u32) -> Self {
        self.set(name, format_args!("{value}u"))
    }
    /// Stores the program's tensors as `dtype`: the storage alias `S` set to it, and for f16 the
    /// `enable f16;` directive at the file's `// @ENABLE` line, which the f32 text must not have
    /// so that it validates on adapters without the feature. Every file with f16 variants
    /// declares `alias S = f32;` for what it loads and stores, and keeps its arithmetic in f32.
    pub fn storage(self, dtype: crate::dtype::Dtype) -> Self {
        match dtype {
            crate::dtype::Dtype::F32 => self,
            crate::dtype::Dtype::F16 => self.set("S", "f16").fill("ENABLE", "enable f16;\n"),
        }
    }
    /// Replaces marker `// @NAME` (or the region `// @NAME_BEGIN` .. `// @NAME_END`) with `code`.
    pub fn fill(mut self, marker: impl Into<String>, code: impl Into<String>) -> Self {
        self.fills.push((marker.into(), code.into()));
        self
    }

    pub fn build(self) -> ShaderSource {
        let extra: usize = self.fills.iter().map(|(_, c)| c.len()).sum();
        let mut out = String::with_capacity(self.base.len() + extra);
        let mut skip_to: Option<String> = None;
        for line in self.base.lines() {
            let trimmed = line.trim();
            if let Some(end) = &skip_to {
                if trimmed == end {
                    skip_to = None;
                }
                continue;
            }
            if let Some(marker) = trimmed.strip_prefix("// @") {
                let region = marker.strip_suffix("_BEGIN");
                if let Some((name, code)) =
                    self.fills.iter().find(|(name, _)| name == marker || Some(name.as_str()) == region)
                {
                    out.push_str(code);
                    if region == Some(name.as_str()) {
                        skip_to = Some(format!("// @{name}_END"));
                    }
                    continue;
                }
            }
            match self.consts.iter().find_map(|(name, value)| set_line(line, name, value)) {
                Some(set) => out.push_str(&set),
                None => out.push_str(line),
            }
            out.push('\n');
        }
        ShaderSource::new(self.key, out)
    }
}

/// `line` with its value set, if it declares constant or alias `name`:
/// `const NAME: T = VALUE; // comment` or `alias NAME = VALUE; // comment`.
fn set_line(line: &str, name: &str, value: &str) -> Option<String> {
    let comment = line.find("//").map(|i| &line[i..]).unwrap_or("");
    let mut out = String::new();
    if let Some(rest) = line.strip_prefix("const ").and_then(|r| r.strip_prefix(name)) {
        let ty = rest.strip_prefix(':')?.split('=').next().unwrap_or("").trim();
        let _ = write!(out, "const {name}: {ty} = {value}; {comment}");
    } else if let Some(rest) = line.strip_prefix("alias ").and_then(|r| r.strip_prefix(name)) {
        rest.trim_start().strip_prefix('=')?;
        let _ = write!(out, "alias {name} = {value}; {comment}");
    } else {
        return None;
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sets_constants_fills_markers_and_regions() {
        let base = ShaderSource::new(
            "t",
            "const A: u32 = 1u; // a\nconst AB: bool = false;\nalias R = f32;\n// @BODY\nx\n// @R_BEGIN\ny\n// @R_END\nz\n",
        );
        let out = Template::new(&base, "t[v]")
            .set_u32("A", 7)
            .set("R", "vec4<f32>")
            .fill("BODY", "b\n")
            .fill("R", "r\n")
            .build();
        assert_eq!(out.key, "t[v]");
        assert_eq!(
            out.code,
            "const A: u32 = 7u; // a\nconst AB: bool = false;\nalias R = vec4<f32>; \nb\nx\nr\nz\n"
        );
    }

    #[test]
    fn splices_parts_recursively() {
        let parts = [("p", "p1\n// @part q\n"), ("q", "q1\n")];
        assert_eq!(splice_parts("a\n// @part p\nb\n", &parts), "a\np1\nq1\nb\n");
    }
}
