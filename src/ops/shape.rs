//! Layout ops: permute, transpose, broadcast (expand). All are one strided gather
//! (`strided_copy` in shaders/elementwise.wgsl); reshape lives on Tensor and copies nothing.

use super::contiguous_strides;
use super::elementwise::{broadcast_shape, broadcast_strides, strided_copy};
use crate::error::{Error, Result};
use crate::tensor::Tensor;

impl Tensor {
    /// Reorders dimensions: output dimension d is input dimension `perm[d]`.
    pub fn permute(&self, perm: &[usize]) -> Result<Tensor> {
        let rank = self.rank();
        let mut seen = vec![false; rank];
        if perm.len() != rank || perm.iter().any(|&p| p >= rank || std::mem::replace(&mut seen[p], true)) {
            return Err(Error::invalid(
                "permute",
                format!("{perm:?} is not a permutation of the {rank} dimensions of {:?}", self.shape()),
            ));
        }
        let in_strides = contiguous_strides(self.shape());
        let out_shape: Vec<usize> = perm.iter().map(|&p| self.shape()[p]).collect();
        let strides: Vec<usize> = perm.iter().map(|&p| in_strides[p]).collect();
        let out = strided_copy(self, &out_shape, &strides, 1.0)?;
        let mut inverse = vec![0; rank];
        for (d, &p) in perm.iter().enumerate() {
            inverse[p] = d;
        }
        Ok(out.record("permute", &[self], Box::new(move |g, _| Ok(vec![Some(g.permute(&inverse)?)]))))
    }

    /// Swaps two dimensions (negative counts from the end).
    pub fn transpose(&self, d0: isize, d1: isize) -> Result<Tensor> {
        let (a, b) = (self.axis(d0, "transpose")?, self.axis(d1, "transpose")?);
        let mut perm: Vec<usize> = (0..self.rank()).collect();
        perm.swap(a, b);
        self.permute(&perm)
    }

    /// Broadcasts to `shape` (NumPy rules), materialising the copies.
    pub fn expand(&self, shape: &[usize]) -> Result<Tensor> {
        let target = broadcast_shape("expand", self.shape(), shape)?;
        if target != shape {
            return Err(Error::shape(
                "expand",
                format!("{:?} cannot be broadcast to {shape:?}", self.shape()),
            ));
        }
        let strides = broadcast_strides(self.shape(), shape);
        let out = strided_copy(self, shape, &strides, 1.0)?;
        let from = self.shape().to_vec();
        Ok(out.record("expand", &[self], Box::new(move |g, _| Ok(vec![Some(g.sum_to_shape(&from)?)]))))
    }
}

/// Plain-CPU references for the tests.
pub mod cpu {
    use super::contiguous_strides;

    pub fn permute(x: &[f32], shape: &[usize], perm: &[usize]) -> Vec<f32> {
        let in_strides = contiguous_strides(shape);
        let out_shape: Vec<usize> = perm.iter().map(|&p| shape[p]).collect();
        let n = x.len();
        let mut out = vec![0.0; n];
        for (i, o) in out.iter_mut().enumerate() {
            let (mut rem, mut src) = (i, 0);
            for d in (0..out_shape.len()).rev() {
                src += (rem % out_shape[d]) * in_strides[perm[d]];
                rem /= out_shape[d];
            }
            *o = x[src];
        }
        out
    }
}
