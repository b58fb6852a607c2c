//! Embedding lookup (token ids -> rows of a [vocab, width] table) and the gather of one row per
//! sequence at a given position, each with its backward. Kernels: shaders/embedding.wgsl.
//!
//! Indices come as host slices of u32: the text tower's token ids and end-of-text positions are
//! produced on the host by the tokenizer, so they are validated there (an out-of-range id is an
//! error, not a clamped read) and uploaded with the batch. The embedding backward groups the
//! positions by id on the host from that same slice, so that one device thread per (distinct
//! id, column) sums its own positions: repeated ids are handled without float atomics and the
//! summation order is fixed.
//!
//! The table is an f32 parameter; [`Tensor::embedding_as`] gathers it straight into an f16
//! output (rounding only the rows it reads), and its gradient stays f32, summed in f32 from the
//! f16 output gradient. `gather_positions` keeps its input's dtype.

use super::{WG, row_threads, shader};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::{Binding, Gpu, ShaderSource, Template, grid_1d};
use crate::tensor::{Tensor, numel};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    width: u32,
    row: u32,
    len: u32,
}

/// Uploads u32 indices (bit for bit, in an f32 tensor's storage; kernels read them as u32).
pub(crate) fn upload_indices(gpu: &Gpu, values: &[u32]) -> Result<Tensor> {
    // Keep at least one element so that the binding is never empty.
    let data: Vec<u32> = if values.is_empty() { vec![0] } else { values.to_vec() };
    Tensor::from_slice(gpu, bytemuck::cast_slice(&data), &[data.len()])
}

/// The element types of one program: the source's (table or x) and the output's.
#[derive(Clone, Copy)]
struct Types {
    src: Dtype,
    out: Dtype,
}

fn key(t: Types) -> String {
    format!("embedding[{}>{}]", t.src, t.out)
}

/// shaders/embedding.wgsl reading `t.src` and writing `t.out` (with its gradient).
fn variant(t: Types) -> ShaderSource {
    Template::new(shader("embedding"), key(t)).storage(t.out).set("T", t.src.wgsl()).build()
}

/// Every generated embedding program (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    [Types { src: Dtype::F32, out: Dtype::F16 }, Types { src: Dtype::F16, out: Dtype::F16 }]
        .into_iter()
        .map(variant)
        .collect()
}

fn dispatch(
    gpu: &Gpu,
    entry: &'static str,
    types: Types,
    n: usize,
    width: usize,
    len: usize,
    b: &[Binding<'_>],
) -> Result<()> {
    let groups = grid_1d(n, WG);
    let p = Params { n: n as u32, width: width as u32, row: row_threads(groups), len: len as u32 };
    let kernel = match (types.src, types.out) {
        (Dtype::F32, Dtype::F32) => gpu.kernel(shader("embedding"), entry)?,
        (Dtype::F16, Dtype::F32) => {
            return Err(Error::invalid("embedding", "no f16 source into an f32 output"));
        }
        _ => {
            gpu.require_f16("embedding")?;
            gpu.generated_kernel(&key(types), entry, || variant(types))?
        }
    };
    gpu.dispatch(&kernel, bytemuck::bytes_of(&p), b, groups)
}

/// Positions grouped by id: (distinct ids, positions in id order, group starts).
fn group_by_id(ids: &[u32]) -> (Vec<u32>, Vec<u32>, Vec<u32>) {
    let mut order: Vec<u32> = (0..ids.len() as u32).collect();
    // Stable: within an id the positions stay ascending, so sums run in a fixed order.
    order.sort_by_key(|&p| ids[p as usize]);
    let (mut distinct, mut starts) = (Vec::new(), Vec::new());
    for (k, &p) in order.iter().enumerate() {
        let id = ids[p as usize];
        if distinct.last() != Some(&id) {
            distinct.push(id);
            starts.push(k as u32);
        }
    }
    starts.push(order.len() as u32);
    (distinct, order, starts)
}

impl Tensor {
    /// Rows of this [vocab, width] table for each id: the result has shape `[*shape, width]`
    /// where `shape` holds `ids.len()` elements (e.g. [batch, context]).
    pub fn embedding(&self, ids: &[u32], shape: &[usize]) -> Result<Tensor> {
        self.embedding_as(ids, shape, Dtype::F32)
    }

    /// As [`Tensor::embedding`] into an output stored as `dtype`: an f32 table gathered
    /// straight into f16 rows. The table's gradient stays f32.
    pub fn embedding_as(&self, ids: &[u32], shape: &[usize], dtype: Dtype) -> Result<Tensor> {
        let op = "embedding";
        if self.dtype() != Dtype::F32 {
            return Err(Error::invalid(
                op,
                format!(
                    "the table must be an f32 parameter, got {} (use embedding_as for an f16 output)",
                    self.dtype()
                ),
            ));
        }
        let [vocab, width] = *self.shape() else {
            return Err(Error::shape(
                op,
                format!("the table must be [vocab, width], got {:?}", self.shape()),
            ));
        };
        if numel(shape) != ids.len() {
            return Err(Error::shape(
                op,
                format!("{} ids cannot fill shape {shape:?} ({} elements)", ids.len(), numel(shape)),
            ));
        }
        if let Some((p, &id)) = ids.iter().enumerate().find(|(_, id)| **id as usize >= vocab) {
            return Err(Error::invalid(
                op,
                format!("id {id} at position {p} is outside the vocabulary of {vocab}"),
            ));
        }
        let gpu = self.gpu();
        let mut out_shape = shape.to_vec();
        out_shape.push(width);
        let out = Tensor::empty_dtype(gpu, &out_shape, dtype)?;
        let index = upload_indices(gpu, ids)?;
        let types = Types { src: Dtype::F32, out: dtype };
        dispatch(
            gpu,
            "embedding_forward",
            types,
            out.numel(),
            width,
            0,
            &[self.bind(1), index.bind(2), out.bind(3)],
        )?;
        let ids = ids.to_vec();
        Ok(out.record(
            op,
            &[self],
            Box::new(move |g, _| {
                let gpu = g.gpu();
                let grad = Tensor::zeros(gpu, &[vocab, width])?;
                let (distinct, order, starts) = group_by_id(&ids);
                let (d, o, s) = (
                    upload_indices(gpu, &distinct)?,
                    upload_indices(gpu, &order)?,
                    upload_indices(gpu, &starts)?,
                );
                dispatch(
                    gpu,
                    "embedding_backward",
                    types,
                    distinct.len() * width,
                    width,
                    0,
                    &[d.bind(2), g.bind(4), o.bind(5), s.bind(6), grad.bind(7)],
                )?;
                Ok(vec![Some(grad)])
            }),
        ))
    }

    /// For this [batch, len, width] tensor, row `positions[b]` of each sequence b: [batch, width]
    /// (CLIP's text features are taken at the end-of-text token).
    pub fn gather_positions(&self, positions: &[u32]) -> Result<Tensor> {
        let op = "gather_positions";
        let [batch, len, width] = *self.shape() else {
            return Err(Error::shape(
                op,
                format!("needs a [batch, len, width] tensor, got {:?}", self.shape()),
            ));
        };
        if positions.len() != batch {
            return Err(Error::shape(op, format!("{} positions for a batch of {batch}", positions.len())));
        }
        if let Some((b, &at)) = positions.iter().enumerate().find(|(_, p)| **p as usize >= len) {
            return Err(Error::invalid(
                op,
                format!("position {at} of sequence {b} is past its length {len}"),
            ));
        }
        let gpu = self.gpu();
        let dtype = self.dtype();
        let out = Tensor::empty_dtype(gpu, &[batch, width], dtype)?;
        let index = upload_indices(gpu, positions)?;
        let types = Types { src: dtype, out: dtype };
        dispatch(
            gpu,
            "gather_forward",
            types,
            batch * width,
            width,
            len,
            &[self.bind(1), index.bind(2), out.bind(3)],
        )?;
        Ok(out.record(
            op,
            &[self],
            Box::new(move |g, _| {
                let grad = Tensor::empty_dtype(g.gpu(), &[batch, len, width], dtype)?;
                grad.fill_(0.0)?;
                dispatch(
                    g.gpu(),
                    "gather_backward",
                    types,
                    batch * width,
                    width,
                    len,
                    &[index.bind(2), grad.bind(3), g.bind(4)],
                )?;
                Ok(vec![Some(grad)])
            }),
        ))
    }
}

/// Plain-CPU references.
pub mod cpu {
    /// Rows of a [vocab, width] table for each id.
    pub fn embedding(table: &[f32], width: usize, ids: &[u32]) -> Vec<f32> {
        ids.iter().flat_map(|&id| table[id as usize * width..][..width].iter().copied()).collect()
    }

    /// d table from d out: the rows of g added into the rows of their ids.
    pub fn embedding_backward(g: &[f32], width: usize, ids: &[u32], vocab: usize) -> Vec<f32> {
        let mut out = vec![0.0f32; vocab * width];
        for (p, &id) in ids.iter().enumerate() {
            for c in 0..width {
                out[id as usize * width + c] += g[p * width + c];
            }
        }
        out
    }

    /// Row `positions[b]` of each sequence of a [batch, len, width] tensor.
    pub fn gather_positions(x: &[f32], len: usize, width: usize, positions: &[u32]) -> Vec<f32> {
        positions
            .iter()
            .enumerate()
            .flat_map(|(b, &at)| x[(b * len + at as usize) * width..][..width].iter().copied())
            .collect()
    }
}
