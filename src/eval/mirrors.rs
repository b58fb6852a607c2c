//! Instructions that undo each other ("open drawer" and "close drawer"): the mirror test compares
//! a clip's own instruction with its twin, which single frames cannot tell apart.

use crate::data::annotations::{quote_field, split_records};
use crate::data::printable;
use crate::error::{Error, Result};
use std::collections::HashMap;
use std::path::Path;

/// Pairs of mirrored instructions, looked up from either side.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Mirrors {
    twin: HashMap<String, String>,
    pairs: usize,
}

impl Mirrors {
    /// No pairs: the mirror test is left out.
    pub fn none() -> Mirrors {
        Mirrors::default()
    }

    /// From pairs (a, b): each side's twin is the other. An instruction may belong to one pair
    /// only, and may not be its own twin.
    pub fn from_pairs<A: AsRef<str>, B: AsRef<str>>(
        pairs: impl IntoIterator<Item = (A, B)>,
    ) -> Result<Mirrors> {
        let mut m = Mirrors::default();
        for (a, b) in pairs {
            m.insert(a.as_ref(), b.as_ref()).map_err(|detail| Error::invalid("mirrors", detail))?;
        }
        Ok(m)
    }

    fn insert(&mut self, a: &str, b: &str) -> std::result::Result<(), String> {
        if a == b {
            return Err(format!("'{}' is paired with itself", printable(a)));
        }
        for (x, y) in [(a, b), (b, a)] {
            match self.twin.get(x) {
                Some(old) if old == y => return Ok(()),
                Some(old) => {
                    return Err(format!(
                        "'{}' is paired with both '{}' and '{}'",
                        printable(x),
                        printable(old),
                        printable(y)
                    ));
                }
                None => {}
            }
        }
        self.twin.insert(a.to_owned(), b.to_owned());
        self.twin.insert(b.to_owned(), a.to_owned());
        self.pairs += 1;
        Ok(())
    }

    /// The mirrored pairs of the built-in synthetic grammar among `instructions` (each
    /// instruction of the grammar with its twin, whether or not the twin is among them).
    pub fn synthetic<S: AsRef<str>>(instructions: &[S]) -> Result<Mirrors> {
        let pairs = instructions.iter().filter_map(|t| {
            crate::data::synthetic::mirror_of(t.as_ref()).map(|m| (t.as_ref().to_owned(), m))
        });
        Mirrors::from_pairs(pairs)
    }

    /// A CSV file of pairs, one `instruction,its mirror` per line (fields quoted as in the
    /// annotation CSVs when they hold commas or quotes; blank lines skipped).
    pub fn read(path: &Path) -> Result<Mirrors> {
        let file = path.display().to_string();
        let text =
            std::fs::read_to_string(path).map_err(|source| Error::Io { path: file.clone(), source })?;
        let mut m = Mirrors::default();
        for (line, fields) in split_records(&text, &file)? {
            let [a, b] = fields.as_slice() else {
                return Err(Error::invalid(
                    "mirrors",
                    format!(
                        "{file} line {line}: expected two instructions separated by a comma, found {} fields",
                        fields.len()
                    ),
                ));
            };
            let (a, b) = (a.trim(), b.trim());
            if a.is_empty() || b.is_empty() {
                return Err(Error::invalid(
                    "mirrors",
                    format!("{file} line {line}: an instruction is empty"),
                ));
            }
            m.insert(a, b)
                .map_err(|detail| Error::invalid("mirrors", format!("{file} line {line}: {detail}")))?;
        }
        if m.pairs == 0 {
            return Err(Error::invalid("mirrors", format!("{file}: no pairs of instructions")));
        }
        Ok(m)
    }

    /// The pairs as CSV text that [`Mirrors::read`] reads back, in `order`'s order (each pair once,
    /// at the first of its two instructions that `order` names).
    pub fn to_csv<S: AsRef<str>>(&self, order: &[S]) -> String {
        let mut out = String::new();
        let mut done: Vec<&str> = Vec::new();
        for a in order.iter().map(AsRef::as_ref) {
            if let Some(b) = self.of(a)
                && !done.contains(&a)
            {
                done.extend([a, b]);
                out.push_str(&format!("{},{}\n", quote_field(a), quote_field(b)));
            }
        }
        out
    }

    /// The pairs whose two sides are both among `instructions`, as indices into it (smaller
    /// index first, in the order of the first side): what the training sampler keeps together.
    pub fn index_pairs<S: AsRef<str>>(&self, instructions: &[S]) -> Vec<[u32; 2]> {
        let index: HashMap<&str, u32> =
            instructions.iter().enumerate().map(|(i, t)| (t.as_ref(), i as u32)).collect();
        let mut out = Vec::new();
        for (i, text) in instructions.iter().enumerate() {
            if let Some(&j) = self.of(text.as_ref()).and_then(|twin| index.get(twin))
                && (i as u32) < j
            {
                out.push([i as u32, j]);
            }
        }
        out
    }

    /// The twin of `instruction`, if it has one.
    pub fn of(&self, instruction: &str) -> Option<&str> {
        self.twin.get(instruction).map(String::as_str)
    }

    /// How many pairs there are.
    pub fn pairs(&self) -> usize {
        self.pairs
    }

    pub fn is_empty(&self) -> bool {
        self.pairs == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_read_both_ways_and_bad_files_are_refused() {
        let dir = std::env::temp_dir().join(format!("decisionnce-mirrors-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.csv");
        std::fs::write(&path, "open drawer,close drawer\n\n\"put a, b\",\"take \"\"b\"\"\"\n").unwrap();
        let m = Mirrors::read(&path).unwrap();
        assert_eq!(m.pairs(), 2);
        assert_eq!(m.of("close drawer"), Some("open drawer"));
        assert_eq!(m.of("take \"b\""), Some("put a, b"));
        assert_eq!(m.of("open door"), None);
        // Written and read back.
        std::fs::write(&path, m.to_csv(&["close drawer", "open drawer", "put a, b"])).unwrap();
        assert_eq!(Mirrors::read(&path).unwrap(), m);
        for (text, needle) in [
            ("a,b,c\n", "line 1: expected two instructions"),
            ("a\n", "found 1 fields"),
            ("a,b\nb,c\n", "line 2: 'b' is paired with both 'a' and 'c'"),
            ("a,a\n", "paired with itself"),
            (" ,b\n", "empty"),
            ("\n\n", "no pairs"),
            ("\"a,b\n", "never closed"),
        ] {
            std::fs::write(&path, text).unwrap();
            let e = Mirrors::read(&path).unwrap_err().to_string();
            assert!(e.contains(needle), "{text:?}: {e}");
        }
        let e = Mirrors::read(&dir.join("absent.csv")).unwrap_err().to_string();
        assert!(e.contains("absent.csv"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn index_pairs_keep_only_pairs_with_both_sides_present() {
        let m = Mirrors::from_pairs([("open a", "close a"), ("on", "off"), ("up", "down")]).unwrap();
        let texts = ["off", "open a", "x", "close a", "on", "up"];
        assert_eq!(m.index_pairs(&texts), vec![[0, 4], [1, 3]]);
        assert!(Mirrors::none().index_pairs(&texts).is_empty());
    }
}
