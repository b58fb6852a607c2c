//! Image files (PNG and JPEG, told by their content): the one decoding rule for every reader of
//! images, the data pipeline's frames (`data --decode`, the loader) and CLIP's preprocessing
//! (`embed --image`, `reward`). A file cut short is an error, never a partly grey image: a JPEG
//! must end with its end-of-image marker and a PNG with its IEND chunk (trailing padding
//! allowed), which is also how PIL, the official loader, refuses a cut-off scan.

use crate::error::{Error, Result};
use image::{DynamicImage, ImageFormat, ImageReader, Limits};
use std::io::Cursor;
use std::path::Path;

const OP: &str = "image";

fn bad(name: &str, detail: impl std::fmt::Display) -> Error {
    Error::invalid(OP, format!("{name}: {detail}"))
}

/// Reads and decodes an image file; every error names the file.
pub fn read_image(path: &Path) -> Result<DynamicImage> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| Error::Io { path: name.clone(), source })?;
    decode_image(&bytes, &name)
}

/// Decodes image bytes (PNG or JPEG, told by their content); `name` (a path) is in every error.
/// Truncated files, empty images and images whose decoded size is above the decoder's memory
/// limit (the `image` crate's default, 512 MiB) are errors.
pub fn decode_image(bytes: &[u8], name: &str) -> Result<DynamicImage> {
    let format =
        image::guess_format(bytes).map_err(|e| bad(name, format!("not a PNG or JPEG image ({e})")))?;
    if !image_complete(format, bytes) {
        return Err(bad(name, truncated(format)));
    }
    let limits = Limits::default();
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    reader.limits(limits.clone());
    let img = reader.decode().map_err(|e| match e {
        image::ImageError::Limits(limit) => {
            let mut header = ImageReader::with_format(Cursor::new(bytes), format);
            header.no_limits();
            let size = match header.into_dimensions() {
                Ok((w, h)) => format!("{w}x{h} pixels"),
                Err(_) => "of a size the header does not say".into(),
            };
            let max = limits.max_alloc.map(|b| format!("{} MiB", b >> 20)).unwrap_or_else(|| "none".into());
            bad(
                name,
                format!(
                    "the image is {size}, too large to decode within the memory limit of {max} ({limit})"
                ),
            )
        }
        other => bad(name, format!("cannot decode image: {other}")),
    })?;
    if img.width() == 0 || img.height() == 0 {
        return Err(bad(name, format!("the image is empty ({}x{})", img.width(), img.height())));
    }
    Ok(img)
}

/// What a truncated file of `format` lacks.
pub fn truncated(format: ImageFormat) -> &'static str {
    match format {
        ImageFormat::Png => "truncated PNG (no IEND chunk at the end)",
        _ => "truncated JPEG (no end-of-image marker)",
    }
}

/// Whether the end of a file of `format` (its last bytes are enough: 64 cover the padding most
/// writers leave) is the format's end marker; formats without one count as complete.
pub fn image_complete(format: ImageFormat, tail: &[u8]) -> bool {
    match format {
        ImageFormat::Jpeg => jpeg_complete(tail),
        ImageFormat::Png => png_complete(tail),
        _ => true,
    }
}

/// Bytes without trailing padding (zeros, spaces, line ends).
fn unpadded(bytes: &[u8]) -> &[u8] {
    let mut end = bytes.len();
    while end > 0 && matches!(bytes[end - 1], 0 | b'\n' | b'\r' | b' ') {
        end -= 1;
    }
    &bytes[..end]
}

/// Whether JPEG bytes end with the end-of-image marker (trailing padding allowed).
pub fn jpeg_complete(bytes: &[u8]) -> bool {
    let b = unpadded(bytes);
    b.len() >= 4 && b.ends_with(&[0xFF, 0xD9])
}

/// Whether PNG bytes end with the IEND chunk (length 0, type, CRC; trailing padding allowed).
pub fn png_complete(bytes: &[u8]) -> bool {
    const IEND: [u8; 12] = [0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82];
    unpadded(bytes).ends_with(&IEND)
}
