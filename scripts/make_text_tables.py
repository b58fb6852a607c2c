#!/usr/bin/env python3
"""Writes src/clip/text_tables.rs: the data CLIP's text cleaning needs, taken from Python itself.

- HTML5 named character references, and the numeric-reference fix-ups of `html.unescape`
  (Python's html module), which open_clip's `basic_clean` applies twice;
- ftfy's deterministic character fixes (Latin ligatures, halfwidth/fullwidth forms, unwanted
  control characters), which `basic_clean` applies through `ftfy.fix_text`;
- the characters Python's `str.isspace()` accepts (`str.split()` / `str.strip()` in
  `whitespace_clean`).

Run: python3 scripts/make_text_tables.py  (needs ftfy: pip install ftfy)
"""
import html
import html.entities
import os
import sys

import ftfy
import ftfy.chardata as cd


def rs_str(s):
    out = []
    for c in s:
        if c.isascii() and (c.isalnum() or c in " _-.,:;!?()[]{}<>=+*/|~^@#$%&'`"):
            out.append(c)
        else:
            out.append("\\u{%x}" % ord(c))
    return '"' + "".join(out) + '"'


def rs_char(c):
    return "'\\u{%x}'" % ord(c)


def main():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = os.path.join(root, "src", "clip", "text_tables.rs")
    lines = [
        "//! Character tables for CLIP's text cleaning, written by scripts/make_text_tables.py from",
        f"//! Python {sys.version.split()[0]} (html.entities, html) and ftfy {ftfy.__version__}; rerun the script rather than",
        "//! editing.",
        "",
        "/// HTML5 named character references without the leading '&' (with and without ';'), sorted.",
        "pub(super) static HTML5: &[(&str, &str)] = &[",
    ]
    for k in sorted(html.entities.html5, key=lambda s: s.encode()):
        lines.append(f"    ({rs_str(k)}, {rs_str(html.entities.html5[k])}),")
    lines.append("];")
    lines.append("")
    lines.append("/// Numeric references `html.unescape` replaces instead of decoding (Windows-1252 fix-ups).")
    lines.append("pub(super) static INVALID_CHARREFS: &[(u32, char)] = &[")
    for k in sorted(html._invalid_charrefs):
        lines.append(f"    ({k:#x}, {rs_char(html._invalid_charrefs[k])}),")
    lines.append("];")
    lines.append("")
    lines.append("/// Code points `html.unescape` drops from numeric references, sorted.")
    lines.append("pub(super) static INVALID_CODEPOINTS: &[u32] = &[")
    cps = sorted(html._invalid_codepoints)
    for i in range(0, len(cps), 8):
        lines.append("    " + " ".join(f"{c:#x}," for c in cps[i:i + 8]))
    lines.append("];")
    lines.append("")
    for name, table, doc in [
        ("LIGATURES", cd.LIGATURES, "ftfy's `fix_latin_ligatures`"),
        ("WIDTH_MAP", cd.WIDTH_MAP, "ftfy's `fix_character_width`"),
    ]:
        lines.append(f"/// {doc}: character -> replacement, sorted.")
        lines.append(f"pub(super) static {name}: &[(char, &str)] = &[")
        for k in sorted(table):
            lines.append(f"    ({rs_char(chr(k))}, {rs_str(table[k])}),")
        lines.append("];")
        lines.append("")
    lines.append("/// ftfy's `remove_control_chars`: characters removed, sorted.")
    lines.append("pub(super) static CONTROL_CHARS: &[char] = &[")
    cc = sorted(cd.CONTROL_CHARS)
    assert all(v is None for v in cd.CONTROL_CHARS.values())
    for i in range(0, len(cc), 8):
        lines.append("    " + " ".join(rs_char(chr(c)) + "," for c in cc[i:i + 8]))
    lines.append("];")
    lines.append("")
    lines.append("/// Python's `str.isspace()` characters, sorted.")
    lines.append("pub(super) static PY_WHITESPACE: &[char] = &[")
    ws = [c for c in map(chr, range(0x110000)) if c.isspace()]
    for i in range(0, len(ws), 8):
        lines.append("    " + " ".join(rs_char(c) + "," for c in ws[i:i + 8]))
    lines.append("];")
    with open(out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
