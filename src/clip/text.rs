//! CLIP's text cleaning before BPE: open_clip's `whitespace_clean(basic_clean(text)).lower()`.
//!
//! `basic_clean` is `ftfy.fix_text`, then `html.unescape` twice, then `strip`. Of ftfy this keeps
//! the deterministic character fixes that change ordinary text: Latin ligatures (`ﬁ` -> `fi`),
//! halfwidth/fullwidth forms (`Ａ` -> `A`, ideographic space -> space), curly quotes to straight
//! ones (`’` -> `'`), removal of ANSI terminal escapes and unwanted control characters, and NFC normalisation. It leaves out
//! ftfy's heuristic repairs (mojibake such as `cafÃ©`, C1 controls read as Windows-1252, ANSI
//! terminal escapes, its own extra HTML unescaping), so text that needs those cleans differently.

use super::text_tables::{
    CONTROL_CHARS, HTML5, INVALID_CHARREFS, INVALID_CODEPOINTS, LIGATURES, PY_WHITESPACE, WIDTH_MAP,
};
use tokenizers::normalizers::unicode::NFC;
use tokenizers::{NormalizedString, Normalizer};

/// Python's `str.isspace()`.
pub fn is_py_space(c: char) -> bool {
    PY_WHITESPACE.binary_search(&c).is_ok()
}

/// open_clip's cleaning for CLIP (`clean='lower'`): character fixes, HTML unescaping (twice),
/// whitespace runs collapsed to one space, ends trimmed, lowercased.
pub fn clean(text: &str) -> String {
    let fixed = fix_text(text);
    let unescaped = html_unescape(&html_unescape(&fixed));
    let collapsed = unescaped.split(is_py_space).filter(|w| !w.is_empty()).collect::<Vec<_>>().join(" ");
    collapsed.to_lowercase()
}

/// ftfy's deterministic fixes, repeated until nothing changes (as `ftfy.fix_text` loops).
pub fn fix_text(text: &str) -> String {
    let mut text = text.to_string();
    for _ in 0..8 {
        let mut out = String::with_capacity(text.len());
        for c in text.chars() {
            if let Ok(i) = LIGATURES.binary_search_by_key(&c, |e| e.0) {
                out.push_str(LIGATURES[i].1);
            } else if let Ok(i) = WIDTH_MAP.binary_search_by_key(&c, |e| e.0) {
                out.push_str(WIDTH_MAP[i].1);
            } else {
                out.push(c);
            }
        }
        let out: String = out
            .chars()
            .map(|c| match c {
                '\u{2bc}' | '\u{2018}'..='\u{201b}' => '\'',
                '\u{201c}'..='\u{201f}' => '"',
                c => c,
            })
            .collect();
        let out: String = remove_terminal_escapes(&out)
            .chars()
            .filter(|c| CONTROL_CHARS.binary_search(c).is_err())
            .collect();
        let mut n = NormalizedString::from(out.as_str());
        let out = match NFC.normalize(&mut n) {
            Ok(()) => n.get().to_string(),
            Err(_) => out,
        };
        if out == text {
            break;
        }
        text = out;
    }
    text
}

/// ftfy's `remove_terminal_escapes`: ANSI sequences `ESC [ (digits|;)* letter` (ASCII digits).
fn remove_terminal_escapes(s: &str) -> String {
    if !s.contains('\x1b') {
        return s.to_string();
    }
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(at) = rest.find('\x1b') {
        out.push_str(&rest[..at]);
        let after = &rest[at + 1..];
        let params = after
            .strip_prefix('[')
            .map(|p| p.bytes().take_while(|b| b.is_ascii_digit() || *b == b';').count());
        match params {
            Some(n) if after.as_bytes().get(1 + n).is_some_and(|b| b.is_ascii_alphabetic()) => {
                rest = &after[n + 2..];
            }
            _ => {
                out.push('\x1b');
                rest = after;
            }
        }
    }
    out.push_str(rest);
    out
}

/// Python's `html.unescape`: named references (HTML5's list, the longest known prefix for names
/// without ';'), decimal and hex references with the HTML5 fix-ups.
pub fn html_unescape(s: &str) -> String {
    if !s.contains('&') {
        return s.to_string();
    }
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(at) = rest.find('&') {
        out.push_str(&rest[..at]);
        let after = &rest[at + 1..];
        match char_ref(after) {
            Some((len, replacement)) => {
                out.push_str(&replacement);
                rest = &after[len..];
            }
            None => {
                out.push('&');
                rest = after;
            }
        }
    }
    out.push_str(rest);
    out
}

/// Matches Python's `&(#[0-9]+;?|#[xX][0-9a-fA-F]+;?|[^\t\n\f <&#;]{1,32};?)` after an '&':
/// the byte length matched and its replacement.
fn char_ref(s: &str) -> Option<(usize, String)> {
    let b = s.as_bytes();
    if b.first() == Some(&b'#') {
        let (hex, start) = if matches!(b.get(1), Some(b'x' | b'X')) { (true, 2) } else { (false, 1) };
        let digits = b[start..]
            .iter()
            .take_while(|c| if hex { c.is_ascii_hexdigit() } else { c.is_ascii_digit() })
            .count();
        if digits == 0 {
            return None;
        }
        let mut end = start + digits;
        if b.get(end) == Some(&b';') {
            end += 1;
        }
        let radix = if hex { 16 } else { 10 };
        // Saturate: anything past U+10FFFF is replaced the same way.
        let num = s[start..start + digits]
            .chars()
            .try_fold(0u64, |acc, c| {
                let v = acc * radix + c.to_digit(radix as u32).unwrap() as u64;
                if v > 0x10ffff { None } else { Some(v) }
            })
            .unwrap_or(u64::MAX);
        let text = if let Some(&(_, c)) = INVALID_CHARREFS.iter().find(|e| e.0 as u64 == num) {
            c.to_string()
        } else if (0xd800..=0xdfff).contains(&num) || num > 0x10ffff {
            '\u{fffd}'.to_string()
        } else if INVALID_CODEPOINTS.binary_search(&(num as u32)).is_ok() {
            String::new()
        } else {
            char::from_u32(num as u32).map(String::from).unwrap_or_else(|| '\u{fffd}'.to_string())
        };
        return Some((end, text));
    }
    // Named: up to 32 characters outside the delimiters, then an optional ';'.
    let mut end = 0;
    for (n, c) in s.char_indices().take(32) {
        if matches!(c, '\t' | '\n' | '\x0c' | ' ' | '<' | '&' | '#' | ';') {
            break;
        }
        end = n + c.len_utf8();
    }
    if end == 0 {
        return None;
    }
    if b.get(end) == Some(&b';') {
        end += 1;
    }
    let name = &s[..end];
    if let Some(v) = lookup(name) {
        return Some((end, v.to_string()));
    }
    // The longest known prefix of at least two characters (names without ';' such as "amp").
    let bounds: Vec<usize> = name.char_indices().map(|(i, _)| i).skip(2).collect();
    for &x in bounds.iter().rev() {
        if let Some(v) = lookup(&name[..x]) {
            return Some((end, format!("{v}{}", &name[x..])));
        }
    }
    Some((end, format!("&{name}")))
}

fn lookup(name: &str) -> Option<&'static str> {
    HTML5.binary_search_by(|e| e.0.cmp(name)).ok().map(|i| HTML5[i].1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unescape_like_python() {
        let cases = [
            ("a &amp; b", "a & b"),
            ("&amp;amp;", "&amp;"),
            ("&lt;&gt;&quot;&#39;&#x41;&#X42;", "<>\"'AB"),
            ("&ampx", "&x"),
            ("&copy2020", "\u{a9}2020"),
            ("&notit;", "\u{ac}it;"),
            ("&#128;&#0;&#xD800;&#1114112;&#1;", "\u{20ac}\u{fffd}\u{fffd}\u{fffd}"),
            ("&#;&#x;& &", "&#;&#x;& &"),
            ("&unknown;", "&unknown;"),
            ("&", "&"),
        ];
        for (input, want) in cases {
            assert_eq!(html_unescape(input), want, "{input}");
        }
    }

    #[test]
    fn cleaning() {
        assert_eq!(clean("  Pick\tUP\n the  CUP!  "), "pick up the cup!");
        assert_eq!(clean("don\u{2019}t"), "don't");
        assert_eq!(clean("\u{fb01}ne \u{ff21}\u{3000}b"), "fine a b");
        assert_eq!(clean("cafe\u{301}"), "caf\u{e9}");
        assert_eq!(clean("a\u{1c}b\u{7}c"), "abc");
        assert_eq!(clean(""), "");
        assert_eq!(clean("a\x1b[31mred\x1b[0m \x1b[x \x1b[?"), "ared [?");
    }
}
