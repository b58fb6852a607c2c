//! EPIC-KITCHENS-100 annotation CSVs: one row per narrated clip.
//!
//! The header row is optional. With a header, columns are found by name (extra columns are
//! ignored, order is free); without one, the 15 EPIC-100 columns are read by position. Fields may
//! be quoted (`"['filter', 'v60']"`), with `""` standing for a quote inside a quoted field. Any row
//! that cannot be read is an error naming the file and the line it starts on.

use crate::error::{Error, Result};
use std::fmt::Write as _;
use std::path::Path;

/// The EPIC-KITCHENS-100 columns, in the order the official files use.
pub const EPIC_COLUMNS: [&str; 15] = [
    "narration_id",
    "participant_id",
    "video_id",
    "narration_timestamp",
    "start_timestamp",
    "stop_timestamp",
    "start_frame",
    "stop_frame",
    "narration",
    "verb",
    "verb_class",
    "noun",
    "noun_class",
    "all_nouns",
    "all_noun_classes",
];

/// One annotated clip: frames `start_frame..=stop_frame` (1-based) of `video_id`, narrated by
/// `narration` (the instruction the clip is paired with).
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct Annotation {
    pub narration_id: String,
    pub participant_id: String,
    pub video_id: String,
    pub narration_timestamp: String,
    pub start_timestamp: String,
    pub stop_timestamp: String,
    pub start_frame: u32,
    pub stop_frame: u32,
    pub narration: String,
    pub verb: String,
    pub verb_class: String,
    pub noun: String,
    pub noun_class: String,
    pub all_nouns: String,
    pub all_noun_classes: String,
}

impl Annotation {
    /// The row's fields in [`EPIC_COLUMNS`] order.
    pub fn fields(&self) -> [String; 15] {
        [
            self.narration_id.clone(),
            self.participant_id.clone(),
            self.video_id.clone(),
            self.narration_timestamp.clone(),
            self.start_timestamp.clone(),
            self.stop_timestamp.clone(),
            self.start_frame.to_string(),
            self.stop_frame.to_string(),
            self.narration.clone(),
            self.verb.clone(),
            self.verb_class.clone(),
            self.noun.clone(),
            self.noun_class.clone(),
            self.all_nouns.clone(),
            self.all_noun_classes.clone(),
        ]
    }
}

fn row_error(file: &str, line: usize, detail: impl std::fmt::Display) -> Error {
    Error::invalid("annotations", format!("{file} line {line}: {detail}"))
}

/// Splits CSV text into records, each with the 1-based line it starts on. Quoted fields may hold
/// commas, doubled quotes and line breaks. Blank lines are skipped.
pub fn split_records(text: &str, file: &str) -> Result<Vec<(usize, Vec<String>)>> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut records = Vec::new();
    let mut chars = text.chars().peekable();
    let mut line = 1usize;
    loop {
        let start_line = line;
        let mut fields = Vec::new();
        let mut field = String::new();
        let mut at_field_start = true;
        let mut ended = false;
        let mut any = false;
        loop {
            let Some(c) = chars.next() else {
                ended = true;
                break;
            };
            any = true;
            match c {
                '"' if at_field_start => {
                    // Quoted field: runs to the next lone quote.
                    loop {
                        match chars.next() {
                            None => {
                                return Err(row_error(file, start_line, "a quoted field is never closed"));
                            }
                            Some('"') => {
                                if chars.peek() == Some(&'"') {
                                    chars.next();
                                    field.push('"');
                                } else {
                                    break;
                                }
                            }
                            Some('\n') => {
                                line += 1;
                                field.push('\n');
                            }
                            Some(c) => field.push(c),
                        }
                    }
                    match chars.peek() {
                        None | Some(',') | Some('\n') | Some('\r') => {}
                        Some(c) => {
                            return Err(row_error(
                                file,
                                start_line,
                                format!(
                                    "unexpected '{c}' after the closing quote of field {}",
                                    fields.len() + 1
                                ),
                            ));
                        }
                    }
                    at_field_start = false;
                }
                '"' => {
                    return Err(row_error(
                        file,
                        start_line,
                        format!("a quote inside unquoted field {} (quote the whole field)", fields.len() + 1),
                    ));
                }
                ',' => {
                    fields.push(std::mem::take(&mut field));
                    at_field_start = true;
                }
                '\r' if chars.peek() == Some(&'\n') => {}
                '\n' => {
                    line += 1;
                    break;
                }
                c => {
                    field.push(c);
                    at_field_start = false;
                }
            }
        }
        fields.push(field);
        let blank = fields.len() == 1 && fields[0].trim().is_empty();
        if any && !blank {
            records.push((start_line, fields));
        }
        if ended {
            break;
        }
    }
    Ok(records)
}

fn parse_frame(file: &str, line: usize, column: &str, value: &str) -> Result<u32> {
    let v = value.trim();
    let n: u32 = v.parse().map_err(|_| {
        row_error(file, line, format!("{column} '{value}' is not a frame number (a whole number from 1)"))
    })?;
    if n == 0 {
        return Err(row_error(file, line, format!("{column} is 0, but frames are numbered from 1")));
    }
    Ok(n)
}

/// The first non-blank line and its 1-based number, if it separates fields with tabs and has no
/// comma: a TSV file, which would otherwise fail later with a less helpful message.
fn tab_separated(text: &str) -> Option<usize> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let (n, first) = text.lines().enumerate().find(|(_, l)| !l.trim().is_empty())?;
    (first.contains('\t') && !first.contains(',')).then_some(n + 1)
}

/// Parses annotation CSV bytes: [`parse_annotations`] after checking they are UTF-8 (an error
/// names the line and byte of the first invalid sequence).
pub fn parse_annotation_bytes(bytes: &[u8], file: &str) -> Result<Vec<Annotation>> {
    match std::str::from_utf8(bytes) {
        Ok(text) => parse_annotations(text, file),
        Err(e) => {
            let at = e.valid_up_to();
            let line = bytes[..at].iter().filter(|&&b| b == b'\n').count() + 1;
            let line_start = bytes[..at].iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
            Err(row_error(
                file,
                line,
                format!(
                    "byte {} of the line (0x{:02x}) is not valid UTF-8; annotation files must be UTF-8 text",
                    at - line_start + 1,
                    bytes[at]
                ),
            ))
        }
    }
}

/// Parses annotation CSV text. `file` names the source in errors.
pub fn parse_annotations(text: &str, file: &str) -> Result<Vec<Annotation>> {
    if let Some(line) = tab_separated(text) {
        return Err(row_error(
            file,
            line,
            "this file looks tab-separated; annotations must be comma-separated CSV",
        ));
    }
    let records = split_records(text, file)?;
    let mut rows = records.into_iter().peekable();
    // Column index of each EPIC column, or None when the file does not have it.
    let mut index: [Option<usize>; 15] = std::array::from_fn(Some);
    let mut width = EPIC_COLUMNS.len();
    if let Some((line, first)) = rows.peek() {
        // A header row names at least three of the EPIC columns; a data row names none.
        let names =
            first.iter().filter(|f| EPIC_COLUMNS.iter().any(|c| f.trim().eq_ignore_ascii_case(c))).count();
        if names >= 3 {
            let header: Vec<String> = first.iter().map(|h| h.trim().to_ascii_lowercase()).collect();
            for (k, name) in EPIC_COLUMNS.iter().enumerate() {
                index[k] = header.iter().position(|h| h == name);
            }
            for required in ["video_id", "start_frame", "stop_frame", "narration"] {
                let k = EPIC_COLUMNS.iter().position(|c| *c == required).unwrap();
                if index[k].is_none() {
                    return Err(row_error(
                        file,
                        *line,
                        format!("the header has no '{required}' column (found: {})", header.join(", ")),
                    ));
                }
            }
            width = header.len();
            rows.next();
        }
    }
    let col = |k: usize| EPIC_COLUMNS[k];
    let mut out = Vec::new();
    for (line, fields) in rows {
        if fields.len() != width {
            return Err(row_error(
                file,
                line,
                format!("expected {width} fields, found {} ({:?})", fields.len(), fields.join(",")),
            ));
        }
        let get = |k: usize| index[k].map(|i| fields[i].clone()).unwrap_or_default();
        let start_frame = parse_frame(file, line, col(6), &get(6))?;
        let stop_frame = parse_frame(file, line, col(7), &get(7))?;
        if stop_frame < start_frame {
            return Err(row_error(
                file,
                line,
                format!("stop_frame {stop_frame} comes before start_frame {start_frame}"),
            ));
        }
        let video_id = get(2).trim().to_string();
        if video_id.is_empty()
            || video_id.contains(['/', '\\'])
            || video_id == "."
            || video_id == ".."
            || video_id.contains('\0')
        {
            return Err(row_error(file, line, format!("video_id '{video_id}' is not a folder name")));
        }
        let narration = get(8).trim().to_string();
        if narration.is_empty() {
            return Err(row_error(file, line, "the narration is empty"));
        }
        out.push(Annotation {
            narration_id: get(0),
            participant_id: get(1),
            video_id,
            narration_timestamp: get(3),
            start_timestamp: get(4),
            stop_timestamp: get(5),
            start_frame,
            stop_frame,
            narration,
            verb: get(9),
            verb_class: get(10),
            noun: get(11),
            noun_class: get(12),
            all_nouns: get(13),
            all_noun_classes: get(14),
        });
    }
    Ok(out)
}

/// Reads and parses an annotation CSV file.
pub fn read_annotations(path: &Path) -> Result<Vec<Annotation>> {
    let bytes =
        std::fs::read(path).map_err(|source| Error::Io { path: path.display().to_string(), source })?;
    parse_annotation_bytes(&bytes, &path.display().to_string())
}

/// Quotes a field when it holds a comma, a quote or a line break.
pub fn quote_field(field: &str) -> String {
    if field.contains([',', '"', '\n', '\r']) || field.starts_with(' ') || field.ends_with(' ') {
        format!("\"{}\"", field.replace('"', "\"\""))
    } else {
        field.to_string()
    }
}

/// Annotation rows as CSV text with the full EPIC-100 header.
pub fn annotations_to_csv(rows: &[Annotation]) -> String {
    let mut s = EPIC_COLUMNS.join(",");
    s.push('\n');
    for r in rows {
        let fields: Vec<String> = r.fields().iter().map(|f| quote_field(f)).collect();
        let _ = writeln!(s, "{}", fields.join(","));
    }
    s
}

/// Writes annotation rows as a CSV file with the full EPIC-100 header.
pub fn write_annotations(path: &Path, rows: &[Annotation]) -> Result<()> {
    std::fs::write(path, annotations_to_csv(rows))
        .map_err(|source| Error::Io { path: path.display().to_string(), source })
}

/// An EPIC-style `hh:mm:ss.ss` timestamp for a frame number at `fps`.
pub fn timestamp(frame: u32, fps: f64) -> String {
    let t = (frame.saturating_sub(1)) as f64 / fps;
    let h = (t / 3600.0) as u32;
    let m = ((t - h as f64 * 3600.0) / 60.0) as u32;
    let s = t - h as f64 * 3600.0 - m as f64 * 60.0;
    format!("{h:02}:{m:02}:{s:05.2}")
}
