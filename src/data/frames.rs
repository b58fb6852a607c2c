//! Frames on disk in the EPIC-KITCHENS layout: `<root>/<video_id>/frame_%010d.jpg`, numbered from 1.

use super::{FrameError, FrameSource, FrameStatus};
pub use crate::io::image::jpeg_complete;
use crate::io::image::{decode_image, image_complete};
use image::RgbImage;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The file that holds frame `frame` (1-based) of `video_id`.
pub fn frame_path(root: &Path, video_id: &str, frame: u32) -> PathBuf {
    root.join(video_id).join(frame_file_name(frame))
}

/// `frame_0000000042.jpg`.
pub fn frame_file_name(frame: u32) -> String {
    format!("frame_{frame:010}.jpg")
}

/// Decodes an image file (JPEG or PNG, told by its content) to 8-bit RGB, by the one rule of
/// [`crate::io::image`] (a truncated file is unreadable).
pub fn decode_file(path: &Path) -> Result<RgbImage, FrameError> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(FrameError::Missing),
        Err(e) => return Err(FrameError::Unreadable(format!("{}: {e}", path.display()))),
    };
    to_rgb(decode_image(&bytes, &path.display().to_string()))
}

/// Decodes image bytes (JPEG or PNG) to 8-bit RGB, as [`decode_file`] does.
pub fn decode_bytes(bytes: &[u8]) -> Result<RgbImage, FrameError> {
    to_rgb(decode_image(bytes, "image bytes"))
}

fn to_rgb(img: crate::Result<image::DynamicImage>) -> Result<RgbImage, FrameError> {
    img.map(|i| i.into_rgb8()).map_err(|e| FrameError::Unreadable(e.to_string()))
}

/// The last bytes of a file, for the end-of-image check without reading it all.
fn file_tail(path: &Path, n: u64) -> std::io::Result<Vec<u8>> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(path)?;
    let len = f.metadata()?.len();
    f.seek(SeekFrom::Start(len.saturating_sub(n)))?;
    let mut tail = Vec::new();
    f.read_to_end(&mut tail)?;
    Ok(tail)
}

/// Frames read from JPEG files under a root folder.
pub struct EpicFrames {
    root: PathBuf,
}

impl EpicFrames {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        EpicFrames { root: root.into() }
    }
    pub fn root(&self) -> &Path {
        &self.root
    }
}

impl FrameSource for EpicFrames {
    fn describe(&self) -> String {
        format!("frames under {}", self.root.display())
    }

    fn has_video(&self, video_id: &str) -> bool {
        self.root.join(video_id).is_dir()
    }

    fn locate(&self, video_id: &str, frame: u32) -> String {
        frame_path(&self.root, video_id, frame).display().to_string()
    }

    fn load(&self, video_id: &str, frame: u32) -> Result<Arc<RgbImage>, FrameError> {
        decode_file(&frame_path(&self.root, video_id, frame)).map(Arc::new)
    }

    fn probe(&self, video_id: &str, frame: u32, decode: bool) -> FrameStatus {
        let path = frame_path(&self.root, video_id, frame);
        if decode {
            return match decode_file(&path) {
                Ok(_) => FrameStatus::Found,
                Err(FrameError::Missing) => FrameStatus::Missing,
                Err(FrameError::Unreadable(_)) => FrameStatus::Unreadable,
            };
        }
        // Without decoding: the file exists, has an image header and its format's end marker.
        match std::fs::metadata(&path) {
            Err(_) => return FrameStatus::Missing,
            Ok(m) if m.len() == 0 || !m.is_file() => return FrameStatus::Unreadable,
            Ok(_) => {}
        }
        let Ok(reader) = image::ImageReader::open(&path).and_then(|r| r.with_guessed_format()) else {
            return FrameStatus::Unreadable;
        };
        let Some(format) = reader.format() else {
            return FrameStatus::Unreadable;
        };
        match reader.into_dimensions() {
            Ok((w, h)) if w > 0 && h > 0 => {}
            _ => return FrameStatus::Unreadable,
        }
        if !file_tail(&path, 64).map(|t| image_complete(format, &t)).unwrap_or(false) {
            return FrameStatus::Unreadable;
        }
        FrameStatus::Found
    }
}
