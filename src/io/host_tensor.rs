//! Tensors on the host: shape, f32 values and the element type they were stored as, and the
//! decoding of stored elements (f16, bf16, f64 and the integer types) to f32.

use crate::{Error, Gpu, Result, Tensor};

/// The element types of torch storages and tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    F16,
    BF16,
    F64,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F64 | DType::I64 => 8,
            DType::F32 | DType::I32 => 4,
            DType::F16 | DType::BF16 | DType::I16 => 2,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    /// PyTorch's name for the type (`torch.float32`, ...).
    pub fn torch_name(self) -> &'static str {
        match self {
            DType::F32 => "float32",
            DType::F16 => "float16",
            DType::BF16 => "bfloat16",
            DType::F64 => "float64",
            DType::I64 => "int64",
            DType::I32 => "int32",
            DType::I16 => "int16",
            DType::I8 => "int8",
            DType::U8 => "uint8",
            DType::Bool => "bool",
        }
    }

    /// Whether values are integers (or booleans), as opposed to floating point.
    pub fn is_integer(self) -> bool {
        !matches!(self, DType::F32 | DType::F16 | DType::BF16 | DType::F64)
    }
}

/// A tensor on the host: shape, f32 values (row-major, contiguous) and the type it was stored as.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
    /// The element type in the file the tensor came from (F32 for tensors made in memory).
    pub dtype: DType,
}

impl HostTensor {
    /// An f32 tensor; `data` must hold exactly the product of `shape` values.
    pub fn new(shape: &[usize], data: Vec<f32>) -> Result<Self> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(Error::shape(
                "HostTensor::new",
                format!("shape {shape:?} needs {n} values, got {}", data.len()),
            ));
        }
        Ok(HostTensor { shape: shape.to_vec(), data, dtype: DType::F32 })
    }

    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// How many values are NaN or infinite.
    pub fn non_finite(&self) -> usize {
        self.data.iter().filter(|v| !v.is_finite()).count()
    }

    /// Copies the values to the device as a constant tensor.
    pub fn upload(&self, gpu: &Gpu) -> Result<Tensor> {
        Tensor::from_slice(gpu, &self.data, &self.shape)
    }

    /// Copies the values to the device as a trainable parameter.
    pub fn upload_parameter(&self, gpu: &Gpu) -> Result<Tensor> {
        Tensor::parameter(gpu, &self.data, &self.shape)
    }
}

/// Reads element `i` of a raw little- (or big-) endian buffer as f32.
pub(crate) fn element(raw: &[u8], dtype: DType, i: usize, big_endian: bool) -> f32 {
    let n = dtype.size();
    let mut b = [0u8; 8];
    b[..n].copy_from_slice(&raw[i * n..i * n + n]);
    if big_endian {
        b[..n].reverse();
    }
    match dtype {
        DType::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        DType::F16 => f16_to_f32(u16::from_le_bytes([b[0], b[1]])),
        DType::BF16 => f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16),
        DType::F64 => f64::from_le_bytes(b) as f32,
        DType::I64 => i64::from_le_bytes(b) as f32,
        DType::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        DType::I16 => i16::from_le_bytes([b[0], b[1]]) as f32,
        DType::I8 => b[0] as i8 as f32,
        DType::U8 => b[0] as f32,
        DType::Bool => (b[0] != 0) as u8 as f32,
    }
}

/// IEEE half to single precision, exact for every value (subnormals, infinities, NaN).
pub fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x3ff) as u32;
    let bits = match exp {
        0 if man == 0 => sign,
        0 => {
            // Subnormal: man * 2^-24, exact in f32.
            let v = man as f32 / 16_777_216.0;
            return if sign != 0 { -v } else { v };
        }
        31 => sign | 0x7f80_0000 | (man << 13),
        _ => sign | ((exp + 112) << 23) | (man << 13),
    };
    f32::from_bits(bits)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_precision() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x8000).to_bits(), 0x8000_0000);
        assert_eq!(f16_to_f32(0x7c00), f32::INFINITY);
        assert!(f16_to_f32(0x7e00).is_nan());
        assert_eq!(f16_to_f32(0x3555), 0.333_251_95);
    }
}
