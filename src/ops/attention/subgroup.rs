//! Generates the straight-line bodies of shaders/attention_subgroup.wgsl for one variant.
//!
//! Everything that touches the head dimension or a lane index is unrolled here, as the matmul
//! generator does, so that each owned column is a named vec4 register and each
//! subgroupBroadcast takes a literal lane: what the SIMD compilers of CPU adapters turn into
//! plain register shuffles rather than memory traffic.

// Generators index COMP by the lane number that also names the generated WGSL variables.
#![allow(clippy::needless_range_loop)]

use crate::dtype::Dtype;
use crate::gpu::{ShaderSource, Template};
use crate::ops::shader;
use std::fmt::Write;
use std::ops::Range;

const COMP: [&str; 4] = ["x", "y", "z", "w"];

/// Which entry point a program implements.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) enum Pass {
    Forward,
    BackwardQ,
    BackwardKv,
}

impl Pass {
    pub fn entry(self) -> &'static str {
        match self {
            Pass::Forward => "attention_forward",
            Pass::BackwardQ => "attention_backward_q",
            Pass::BackwardKv => "attention_backward_kv",
        }
    }
    /// The marker in shaders/attention_subgroup.wgsl where this pass's body goes.
    fn marker(self) -> &'static str {
        match self {
            Pass::Forward => "FORWARD",
            Pass::BackwardQ => "BACKWARD_Q",
            Pass::BackwardKv => "BACKWARD_KV",
        }
    }
}

/// One generated program.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) struct SubgroupVariant {
    pub pass: Pass,
    pub lanes: u32,
    /// The exact head dimension.
    pub d: u32,
    /// Owned rows per lane, in fours: a workgroup owns 4 * lanes * groups rows.
    pub groups: u32,
    /// Causal programs skip the key (or query) steps a whole group cannot see.
    pub causal: bool,
    /// Storage of q, k, v, o and their gradients (the arithmetic is f32 either way).
    pub dtype: Dtype,
}

/// Every pass's first lines: the head's row in lse and delta (`hq`) and where its rows are in
/// each tensor (`hr`: attention_params.wgsl's `head_rows`).
const HEAD_BASES: &str = "    let hq = head * p.lq;
    let hr = head_rows(head);
";

/// Which part of attention_params.wgsl's `placement` a tensor's rows follow: Q and dQ, K and dK,
/// V and dV, O and dO.
#[derive(Clone, Copy)]
enum Place {
    Q,
    K,
    V,
    O,
}

impl Place {
    /// The index of row `r` of the workgroup's head (in rows of d elements).
    fn row(self, r: &str) -> String {
        let t = match self {
            Place::Q => "q",
            Place::K => "k",
            Place::V => "v",
            Place::O => "o",
        };
        format!("hr.{t}b + ({r}) * hr.{t}s")
    }
}

impl SubgroupVariant {
    /// Rows one workgroup owns.
    pub fn own(&self) -> u32 {
        4 * self.lanes * self.groups
    }
    fn d4(&self) -> u32 {
        self.d.div_ceil(4)
    }
    /// Rows are vec4 arrays when the head dimension is a multiple of 4.
    fn vec(&self) -> bool {
        self.d.is_multiple_of(4)
    }

    /// vec4 `c4` of row `row` (an element-row index) of `buf`; zero past the head dimension.
    fn load(&self, buf: &str, row: &str, c4: u32) -> String {
        let f16 = self.dtype == Dtype::F16;
        if self.vec() {
            let x = format!("{buf}[({row}) * {}u + {c4}u]", self.d4());
            return if f16 { format!("vec4<f32>({x})") } else { x };
        }
        let parts: Vec<String> = (0..4)
            .map(|u| {
                let c = 4 * c4 + u;
                if c >= self.d {
                    return "0.0".into();
                }
                let x = format!("{buf}[({row}) * {}u + {c}u]", self.d);
                if f16 { format!("f32({x})") } else { x }
            })
            .collect();
        format!("vec4<f32>({})", parts.join(", "))
    }

    /// Stores `vals` (four scalar expressions) as vec4 `c4` of row `row` of `buf`.
    fn store(&self, out: &mut String, indent: &str, buf: &str, row: &str, c4: u32, vals: &[String]) {
        let f16 = self.dtype == Dtype::F16;
        if self.vec() {
            let v = format!("vec4<f32>({})", vals.join(", "));
            let v = if f16 { format!("Row({v})") } else { v };
            let _ = writeln!(out, "{indent}{buf}[({row}) * {}u + {c4}u] = {v};", self.d4());
            return;
        }
        for (u, val) in vals.iter().enumerate() {
            let c = 4 * c4 + u as u32;
            if c < self.d {
                let v = if f16 { format!("S({val})") } else { val.clone() };
                let _ = writeln!(out, "{indent}{buf}[({row}) * {}u + {c}u] = {v};", self.d);
            }
        }
    }

    /// Owned row indices `own{n}` (vec4<u32>, one per group) for workgroup row block r0.
    fn own_rows(&self, out: &mut String) {
        out.push_str("    let r0 = wg.x * OWN;\n");
        for n in 0..self.groups {
            let _ = writeln!(
                out,
                "    let own{n} = vec4<u32>(r0 + {}u + 4u * lane) + vec4<u32>(0u, 1u, 2u, 3u);",
                4 * self.lanes * n
            );
        }
    }

    /// Loads the owned rows of `buf` (placed as `place`, length `len`) transposed: `{name}{n}_{c}`
    /// is column c of group n's four rows, times `scale` when given.
    fn load_owned(
        &self,
        out: &mut String,
        buf: &str,
        place: Place,
        len: &str,
        name: &str,
        scale: Option<&str>,
    ) {
        for n in 0..self.groups {
            for r in 0..4 {
                for c4 in 0..self.d4() {
                    let row = place.row(&format!("min(own{n}.{}, {len} - 1u)", COMP[r]));
                    let _ = writeln!(out, "    let {name}l{n}_{r}_{c4} = {};", self.load(buf, &row, c4));
                }
            }
            for c in 0..self.d {
                let (c4, u) = (c / 4, COMP[(c % 4) as usize]);
                let cols: Vec<String> = (0..4).map(|r| format!("{name}l{n}_{r}_{c4}.{u}")).collect();
                let tail = scale.map(|s| format!(" * {s}")).unwrap_or_default();
                let _ = writeln!(out, "    let {name}{n}_{c} = vec4<f32>({}){tail};", cols.join(", "));
            }
        }
    }

    /// Declares accumulators `{name}{n}_{c}` = 0.
    fn zeros(&self, out: &mut String, name: &str) {
        for n in 0..self.groups {
            for c in 0..self.d {
                let _ = writeln!(out, "    var {name}{n}_{c} = vec4<f32>(0.0);");
            }
        }
    }

    /// Loads this lane's streamed row: `{name}{c4}` for every c4.
    fn load_stream(&self, out: &mut String, buf: &str, row: &str, name: &str, scale: Option<&str>) {
        let tail = scale.map(|s| format!(" * {s}")).unwrap_or_default();
        for c4 in 0..self.d4() {
            let _ = writeln!(out, "        let {name}{c4} = {}{tail};", self.load(buf, row, c4));
        }
    }

    /// Declares `b{stream}_{jj}_{c}`: column c of streamed row jj (the row lane jj loaded),
    /// broadcast to every lane. Each broadcast is emitted once and shared by every group and
    /// every use: on lavapipe a broadcast is a small loop over the lanes that nothing merges.
    fn bcast(&self, out: &mut String, stream: &str, jj: u32, c: u32) {
        let _ = writeln!(
            out,
            "        let b{stream}_{jj}_{c} = vec4<f32>(subgroupBroadcast({stream}{}.{}, {jj}u));",
            c / 4,
            COMP[(c % 4) as usize]
        );
    }

    /// `{res}{n}_{jj}` = streamed row jj . owned rows (vec4 over the 4 owned rows of group n),
    /// declaring the broadcasts when `define`.
    #[allow(clippy::too_many_arguments)]
    fn dot(
        &self,
        out: &mut String,
        stream: &str,
        owned: &str,
        res: &str,
        jj: u32,
        groups: Range<u32>,
        define: bool,
    ) {
        for c in 0..self.d {
            if define {
                self.bcast(out, stream, jj, c);
            }
            for n in groups.clone() {
                let b = format!("b{stream}_{jj}_{c}");
                if c == 0 {
                    let _ = writeln!(out, "        var {res}{n}_{jj} = {b} * {owned}{n}_0;");
                } else {
                    let _ = writeln!(out, "        {res}{n}_{jj} = fma({b}, {owned}{n}_{c}, {res}{n}_{jj});");
                }
            }
        }
    }

    /// `{acc}{n}_{c}` += sum over the streamed rows jj of row jj's column c times `{w}{n}_{jj}`,
    /// first scaling the accumulator by `corr{n}` when given; declares the broadcasts when
    /// `define`.
    #[allow(clippy::too_many_arguments)]
    fn axpy(
        &self,
        out: &mut String,
        stream: &str,
        w: &str,
        acc: &str,
        groups: Range<u32>,
        define: bool,
        corr: Option<&str>,
    ) {
        for c in 0..self.d {
            for jj in 0..self.lanes {
                if define {
                    self.bcast(out, stream, jj, c);
                }
                let b = format!("b{stream}_{jj}_{c}");
                for n in groups.clone() {
                    let prev = match corr {
                        Some(k) if jj == 0 => format!("{acc}{n}_{c} * {k}{n}"),
                        _ => format!("{acc}{n}_{c}"),
                    };
                    let _ = writeln!(out, "        {acc}{n}_{c} = fma({b}, {w}{n}_{jj}, {prev});");
                }
            }
        }
    }

    /// Stores the owned accumulators `{acc}{n}_{c}` (times `scale`) into rows of `buf` (placed as
    /// `place`).
    fn store_owned(
        &self,
        out: &mut String,
        buf: &str,
        place: Place,
        len: &str,
        acc: &str,
        scale: &dyn Fn(u32, usize) -> String,
    ) {
        for n in 0..self.groups {
            for r in 0..4usize {
                let _ = writeln!(out, "    if (own{n}.{} < {len}) {{", COMP[r]);
                let row = place.row(&format!("own{n}.{}", COMP[r]));
                for c4 in 0..self.d4() {
                    let vals: Vec<String> = (0..4)
                        .map(|u| {
                            let c = 4 * c4 + u;
                            if c < self.d {
                                format!("{acc}{n}_{c}.{}{}", COMP[r], scale(n, r))
                            } else {
                                "0.0".into()
                            }
                        })
                        .collect();
                    self.store(out, "        ", buf, &row, c4, &vals);
                }
                out.push_str("    }\n");
            }
        }
    }

    /// Sum of `{name}{n}_{jj}` over jj.
    fn sum_over_lanes(&self, name: &str, n: u32) -> String {
        let terms: Vec<String> = (0..self.lanes).map(|jj| format!("{name}{n}_{jj}")).collect();
        format!("({})", terms.join(" + "))
    }

    /// The streamed-row loop over `var` from `start`, in phases: phase m runs while `var` is
    /// below its end expression with its range of groups active (the others are all masked
    /// there). Each phase is a do-while loop: a lavapipe loop whose exit test comes first runs
    /// one more, fully masked, trip. An empty phase costs one step that the masks make a no-op.
    fn phased_loop(
        &self,
        out: &mut String,
        var: &str,
        start: &str,
        phases: &[(String, Range<u32>)],
        body: &dyn Fn(&Self, &mut String, Range<u32>),
    ) {
        let _ = writeln!(out, "    var {var} = {start};");
        for (end, groups) in phases {
            out.push_str(
                "    loop {
",
            );
            body(self, out, groups.clone());
            let _ = writeln!(
                out,
                "        continuing {{\n            {var} = {var} + LANES;\n            break if {var} >= {end};\n        }}\n    }}"
            );
        }
    }

    /// Query-side phases (forward, dQ): with a causal mask, keys past group m's last query are
    /// hidden from it, so after the first 4 * lanes keys beyond the block start group 0 drops
    /// out, and so on.
    fn query_phases(&self) -> Vec<(String, Range<u32>)> {
        let g = self.groups;
        if !self.causal {
            return vec![("p.lk".into(), 0..g)];
        }
        let w = 4 * self.lanes;
        (0..g)
            .map(|m| {
                let end =
                    if m + 1 == g { "kend".to_string() } else { format!("min(kend, r0 + {}u)", w * (m + 1)) };
                (end, m..g)
            })
            .collect()
    }

    fn forward(&self) -> String {
        let mut s = String::new();
        s.push_str(HEAD_BASES);
        self.own_rows(&mut s);
        self.load_owned(&mut s, "q", Place::Q, "p.lq", "qt", Some("p.qscale"));
        for n in 0..self.groups {
            self.limit(&mut s, n);
            let _ = writeln!(s, "    var m{n} = vec4<f32>(MASKED);\n    var l{n} = vec4<f32>(0.0);");
        }
        self.zeros(&mut s, "o");
        s.push_str("    let kend = min(p.lk, r0 + OWN);\n");
        self.phased_loop(&mut s, "j0", "0u", &self.query_phases(), &|v, s, groups| {
            s.push_str("        let kr = min(j0 + lane, p.lk - 1u);\n");
            v.load_stream(s, "k", &Place::K.row("kr"), "k", None);
            v.load_stream(s, "v", &Place::V.row("kr"), "v", None);
            for jj in 0..v.lanes {
                for n in groups.clone() {
                    let _ = writeln!(s, "        let ok{n}_{jj} = vec4<u32>(j0 + {jj}u) <= lim{n};");
                }
                v.dot(s, "k", "qt", "s", jj, groups.clone(), true);
                for n in groups.clone() {
                    let _ = writeln!(
                        s,
                        "        let sm{n}_{jj} = select(vec4<f32>(MASKED), s{n}_{jj}, ok{n}_{jj});"
                    );
                }
            }
            for n in groups.clone() {
                let mut mx = format!("m{n}");
                for jj in 0..v.lanes {
                    mx = format!("max({mx}, sm{n}_{jj})");
                }
                let _ = writeln!(s, "        let mx{n} = {mx};");
                let _ = writeln!(s, "        let corr{n} = exp2(m{n} - mx{n});");
                for jj in 0..v.lanes {
                    let _ = writeln!(
                        s,
                        "        let p{n}_{jj} = select(vec4<f32>(0.0), exp2(sm{n}_{jj} - mx{n}), ok{n}_{jj});"
                    );
                }
                let _ = writeln!(s, "        l{n} = l{n} * corr{n} + {};", v.sum_over_lanes("p", n));
                let _ = writeln!(s, "        m{n} = mx{n};");
            }
            v.axpy(s, "v", "p", "o", groups, true, Some("corr"));
        });
        for n in 0..self.groups {
            let _ = writeln!(s, "    let inv{n} = 1.0 / l{n};");
        }
        self.store_owned(&mut s, "o", Place::O, "p.lq", "o", &|n, r| format!(" * inv{n}.{}", COMP[r]));
        for n in 0..self.groups {
            for r in 0..4 {
                let c = COMP[r];
                let _ = writeln!(
                    s,
                    "    if (own{n}.{c} < p.lq) {{ lse[hq + own{n}.{c}] = (m{n}.{c} + log2(l{n}.{c})) * LN2; }}"
                );
            }
        }
        s
    }

    /// `lim{n}`: the last key each owned query of group n may see.
    fn limit(&self, out: &mut String, n: u32) {
        if self.causal {
            let _ = writeln!(out, "    let lim{n} = min(own{n}, vec4<u32>(p.lk - 1u));");
        } else {
            let _ = writeln!(out, "    let lim{n} = vec4<u32>(p.lk - 1u);");
        }
    }

    /// Per-owned-row scalars of `buf` as a vec4 per group: `{name}{n}`.
    fn owned_scalars(&self, out: &mut String, buf: &str, name: &str, scale: &str) {
        for n in 0..self.groups {
            let parts: Vec<String> =
                (0..4).map(|r| format!("{buf}[hq + min(own{n}.{}, p.lq - 1u)]", COMP[r])).collect();
            let _ = writeln!(out, "    let {name}{n} = vec4<f32>({}){scale};", parts.join(", "));
        }
    }

    fn backward_q(&self) -> String {
        let mut s = String::new();
        s.push_str(HEAD_BASES);
        self.own_rows(&mut s);
        self.load_owned(&mut s, "q", Place::Q, "p.lq", "qt", Some("p.qscale"));
        self.load_owned(&mut s, "d_o", Place::O, "p.lq", "gt", None);
        self.owned_scalars(&mut s, "lse", "l2", " * LOG2E");
        self.owned_scalars(&mut s, "delta", "dl", "");
        for n in 0..self.groups {
            self.limit(&mut s, n);
        }
        self.zeros(&mut s, "a");
        s.push_str("    let kend = min(p.lk, r0 + OWN);\n");
        self.phased_loop(&mut s, "j0", "0u", &self.query_phases(), &|v, s, groups| {
            s.push_str("        let kr = min(j0 + lane, p.lk - 1u);\n");
            v.load_stream(s, "k", &Place::K.row("kr"), "k", None);
            v.load_stream(s, "v", &Place::V.row("kr"), "v", None);
            for jj in 0..v.lanes {
                v.dot(s, "k", "qt", "s", jj, groups.clone(), true);
                v.dot(s, "v", "gt", "dp", jj, groups.clone(), true);
                for n in groups.clone() {
                    let _ = writeln!(
                        s,
                        "        let ds{n}_{jj} = select(vec4<f32>(0.0), exp2(s{n}_{jj} - l2{n}), vec4<u32>(j0 + {jj}u) <= lim{n}) * (dp{n}_{jj} - dl{n});"
                    );
                }
            }
            v.axpy(s, "k", "ds", "a", groups, false, None);
        });
        self.store_owned(&mut s, "dq", Place::Q, "p.lq", "a", &|_, _| " * p.scale".into());
        s
    }

    fn backward_kv(&self) -> String {
        let mut s = String::new();
        s.push_str(HEAD_BASES);
        self.own_rows(&mut s);
        self.load_owned(&mut s, "k", Place::K, "p.lk", "kt", None);
        self.load_owned(&mut s, "v", Place::V, "p.lk", "vt", None);
        self.zeros(&mut s, "ak");
        self.zeros(&mut s, "av");
        // Causal: queries before the block's first key see none of its keys, and key group n
        // joins once the queries reach its first key.
        let (start, phases) = if self.causal {
            let w = 4 * self.lanes;
            let g = self.groups;
            let phases = (0..g)
                .map(|m| {
                    let end = if m + 1 == g {
                        "p.lq".to_string()
                    } else {
                        format!("min(p.lq, r0 + {}u)", w * (m + 1))
                    };
                    (end, 0..m + 1)
                })
                .collect();
            ("r0", phases)
        } else {
            ("0u", vec![("p.lq".to_string(), 0..self.groups)])
        };
        self.phased_loop(&mut s, "i0", start, &phases, &|v, s, groups| {
            s.push_str("        let iq = min(i0 + lane, p.lq - 1u);\n        let ir = hq + iq;\n");
            v.load_stream(s, "q", &Place::Q.row("iq"), "q", Some("p.qscale"));
            v.load_stream(s, "d_o", &Place::O.row("iq"), "g", None);
            s.push_str("        let lr = lse[ir] * LOG2E;\n        let dr = delta[ir];\n");
            for ii in 0..v.lanes {
                v.dot(s, "q", "kt", "s", ii, groups.clone(), true);
                v.dot(s, "g", "vt", "dp", ii, groups.clone(), true);
                let _ = writeln!(s, "        let lb{ii} = vec4<f32>(subgroupBroadcast(lr, {ii}u));");
                let _ = writeln!(s, "        let db{ii} = vec4<f32>(subgroupBroadcast(dr, {ii}u));");
                let valid = format!("i0 + {ii}u < p.lq");
                for n in groups.clone() {
                    let ok = if v.causal {
                        format!("(own{n} <= vec4<u32>(i0 + {ii}u)) & vec4<bool>({valid})")
                    } else {
                        format!("vec4<bool>({valid})")
                    };
                    let _ = writeln!(
                        s,
                        "        let pp{n}_{ii} = select(vec4<f32>(0.0), exp2(s{n}_{ii} - lb{ii}), {ok});"
                    );
                    let _ = writeln!(s, "        let ds{n}_{ii} = pp{n}_{ii} * (dp{n}_{ii} - db{ii});");
                }
            }
            v.axpy(s, "g", "pp", "av", groups.clone(), false, None);
            v.axpy(s, "q", "ds", "ak", groups, false, None);
        });
        // Q was scaled by log2(e) / sqrt(d); dK wants 1 / sqrt(d).
        self.store_owned(&mut s, "dk", Place::K, "p.lk", "ak", &|_, _| " * LN2".into());
        self.store_owned(&mut s, "dv", Place::V, "p.lk", "av", &|_, _| String::new());
        s
    }

    /// The program's name in the pipeline cache.
    pub fn key(&self) -> String {
        let storage = if self.dtype == Dtype::F16 { " f16" } else { "" };
        format!(
            "attention_subgroup[{:?} l={} d={} g={} causal={}{storage}]",
            self.pass, self.lanes, self.d, self.groups, self.causal as u8
        )
    }

    /// shaders/attention_subgroup.wgsl with this variant's constants, row type and the body of
    /// its pass.
    pub fn source(&self) -> ShaderSource {
        let body = match self.pass {
            Pass::Forward => self.forward(),
            Pass::BackwardQ => self.backward_q(),
            Pass::BackwardKv => self.backward_kv(),
        };
        let elem = self.dtype.wgsl();
        Template::new(shader("attention_subgroup"), self.key())
            .storage(self.dtype)
            .set_u32("LANES", self.lanes)
            .set_u32("OWN", self.own())
            .set("Row", if self.vec() { format!("vec4<{elem}>") } else { elem.to_string() })
            .fill(self.pass.marker(), body)
            .build()
    }
}
