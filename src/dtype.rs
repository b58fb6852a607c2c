//! Storage precision of a tensor: what one element of its buffer is on the device.
//!
//! Host data is always f32: uploads convert to the storage type and readbacks back from it,
//! rounding to nearest even (the `half` crate, and shaders/elementwise_cast.wgsl on the device,
//! which gives the same bits). An f16 tensor's buffer is 2 bytes an element, its size rounded up
//! to wgpu's 4-byte copy and binding granularity.

use crate::error::{Error, Result};
use std::fmt;

/// The element type of a tensor's storage.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Dtype {
    #[default]
    F32,
    F16,
}

impl Dtype {
    /// Every dtype by name (what `--precision` parses).
    pub const NAMES: [(&'static str, Dtype); 2] = [("f32", Dtype::F32), ("f16", Dtype::F16)];

    /// Bytes of one element.
    pub const fn size(self) -> usize {
        match self {
            Dtype::F32 => 4,
            Dtype::F16 => 2,
        }
    }
    /// The WGSL scalar type of one element.
    pub const fn wgsl(self) -> &'static str {
        match self {
            Dtype::F32 => "f32",
            Dtype::F16 => "f16",
        }
    }
    pub const fn name(self) -> &'static str {
        self.wgsl()
    }
    /// Bytes of the buffer holding `n` elements: whole 4-byte words, as wgpu copies and binds.
    pub fn buffer_bytes(self, n: usize) -> u64 {
        ((n * self.size()) as u64).next_multiple_of(4)
    }
    pub fn parse(s: &str) -> Result<Self> {
        let wanted = s.trim();
        Self::NAMES.iter().find(|(name, _)| name.eq_ignore_ascii_case(wanted)).map(|&(_, d)| d).ok_or_else(
            || Error::invalid("precision", format!("unknown precision '{wanted}': expected f32 or f16")),
        )
    }

    /// `values` as the bytes of a buffer of this dtype (f16: rounded to nearest even, padded to
    /// a whole word).
    pub(crate) fn encode(self, values: &[f32]) -> Vec<u8> {
        match self {
            Dtype::F32 => bytemuck::cast_slice(values).to_vec(),
            Dtype::F16 => {
                let mut out: Vec<u8> = values.iter().flat_map(|&x| f32_to_f16(x).to_le_bytes()).collect();
                out.resize(self.buffer_bytes(values.len()) as usize, 0);
                out
            }
        }
    }
    /// The first `n` elements of a buffer of this dtype, as f32 (exact: f16 widens losslessly).
    pub(crate) fn decode(self, bytes: &[u8], n: usize) -> Vec<f32> {
        match self {
            Dtype::F32 => bytemuck::pod_collect_to_vec(&bytes[..4 * n]),
            Dtype::F16 => {
                bytes[..2 * n].chunks_exact(2).map(|b| f16_to_f32(u16::from_le_bytes([b[0], b[1]]))).collect()
            }
        }
    }
}

impl fmt::Display for Dtype {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The f16 nearest `x` (ties to even; past the largest finite f16, infinity), as bits.
pub fn f32_to_f16(x: f32) -> u16 {
    half::f16::from_f32(x).to_bits()
}

/// The f16 with bits `h`, widened to f32 (exactly).
pub fn f16_to_f32(h: u16) -> f32 {
    half::f16::from_bits(h).to_f32()
}

/// `x` rounded to the nearest f16 and back: what storing `x` in an f16 tensor keeps.
pub fn round_to_f16(x: f32) -> f32 {
    f16_to_f32(f32_to_f16(x))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_names_and_padding() {
        assert_eq!((Dtype::F32.size(), Dtype::F16.size()), (4, 2));
        assert_eq!((Dtype::F32.wgsl(), Dtype::F16.wgsl()), ("f32", "f16"));
        assert_eq!(Dtype::F16.buffer_bytes(3), 8);
        assert_eq!(Dtype::F16.buffer_bytes(4), 8);
        assert_eq!(Dtype::F32.buffer_bytes(3), 12);
        assert_eq!(Dtype::parse(" F16 ").unwrap(), Dtype::F16);
        let err = Dtype::parse("bf16").unwrap_err().to_string();
        assert!(err.contains("'bf16'") && err.contains("f32 or f16"), "{err}");
    }

    #[test]
    fn f16_bytes_round_trip_with_padding() {
        let values = [1.0, -2.5, 65504.0];
        let bytes = Dtype::F16.encode(&values);
        assert_eq!(bytes.len(), 8);
        assert_eq!(Dtype::F16.decode(&bytes, 3), values);
        // 1 + 2^-11 is halfway between 1 and the next f16: ties go to even (1).
        assert_eq!(round_to_f16(1.0 + f32::EPSILON * 1024.0), 1.0);
        assert_eq!(round_to_f16(70000.0), f32::INFINITY);
    }
}
