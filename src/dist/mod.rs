//! Data-parallel training over a [`Collective`]: one process per adapter, each with a full copy
//! of the model, each taking its slice of every global batch.
//!
//! Per step every rank computes the gradients of its slice, then they are combined by
//! [`reduce_gradients`]: flattened into buckets of [`BUCKET_FLOATS`], read back to the host and
//! all-reduced, the next bucket's readback queued on the device before the previous bucket is
//! exchanged so the two overlap. Every rank then runs the same Adam update on the same
//! gradients, so the weights stay equal (rank 0's are broadcast once at the start).
//!
//! [`Negatives`] says what each rank's loss contrasts against: its own slice (`local`, the official
//! DDP run) or the whole global batch (`global`, through [`gather_rows`] in the gradient cache).

pub mod collective;
#[cfg(feature = "mpi")]
pub mod mpi;

pub mod step;

pub use collective::{Collective, Single};

use crate::data::loader::Batch;
use crate::error::{Error, Result};
use crate::io::host_tensor::HostTensor;
use crate::tensor::Tensor;

/// Floats per all-reduce bucket: 25 MiB, the bucket size of torch DDP.
pub const BUCKET_FLOATS: usize = 25 * 1024 * 1024 / 4;

/// The negatives of each rank's contrastive loss.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Negatives {
    /// Each rank's loss over its own share of the batch, gradients averaged (the official run:
    /// its DDP code gathers nothing).
    #[default]
    Local,
    /// The gradient cache's embeddings all-gathered: the full-batch loss on every rank, each rank
    /// back-propagating its slice, so N ranks at B/N give the one-process batch-B gradient.
    Global,
}

impl Negatives {
    pub fn parse(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "local" => Ok(Self::Local),
            "global" => Ok(Self::Global),
            other => Err(Error::invalid("negatives", format!("'{other}': expected local or global"))),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Local => "local",
            Self::Global => "global",
        }
    }
}

/// How a run is spread over ranks.
#[derive(Clone, Copy)]
pub struct Parallel<'a> {
    pub group: &'a dyn Collective,
    pub negatives: Negatives,
    /// Floats per all-reduce bucket.
    pub bucket_floats: usize,
}

impl Parallel<'static> {
    /// One process alone.
    pub fn single() -> Self {
        Parallel { group: &Single, negatives: Negatives::Local, bucket_floats: BUCKET_FLOATS }
    }
}

impl Parallel<'_> {
    /// Whether this rank writes the run's files (rank 0).
    pub fn lead(&self) -> bool {
        self.group.rank() == 0
    }

    /// The rows of a global batch of `batch` that this rank takes; the batch must split evenly.
    pub fn rows(&self, batch: usize) -> Result<std::ops::Range<usize>> {
        let n = self.group.size();
        if n == 0 || !batch.is_multiple_of(n) {
            return Err(Error::invalid(
                "train",
                format!("the batch size (--batch-size) {batch} must be a multiple of the {n} ranks"),
            ));
        }
        let per = batch / n;
        let r = self.group.rank();
        Ok(r * per..(r + 1) * per)
    }
}

/// The segments `rows` of `batch`, as a batch of their own.
pub fn shard(batch: &Batch, rows: std::ops::Range<usize>) -> Batch {
    let [_, f, c, h, w] = batch.shape;
    let per = f * c * h * w;
    Batch {
        epoch: batch.epoch,
        index: batch.index,
        pixels: batch.pixels[rows.start * per..rows.end * per].to_vec(),
        shape: [rows.len(), f, c, h, w],
        instructions: batch.instructions[rows.clone()].to_vec(),
        texts: batch.texts[rows.clone()].to_vec(),
        clips: batch.clips[rows.clone()].to_vec(),
        frames: batch.frames[rows.clone()].to_vec(),
        crops: batch.crops[rows].to_vec(),
    }
}

/// Every rank's `local` rows (dimension 0, the same count on every rank), concatenated in rank
/// order on the device, off the tape.
pub fn gather_rows(group: &dyn Collective, local: &Tensor) -> Result<Tensor> {
    if group.size() == 1 {
        return Ok(local.detach());
    }
    let all = group.all_gather(&local.to_vec()?)?;
    let mut shape = local.shape().to_vec();
    shape[0] *= group.size();
    Tensor::from_slice(local.gpu(), &all, &shape)
}

/// The sum over the ranks of a scalar.
pub fn sum_scalar(group: &dyn Collective, x: f32) -> Result<f32> {
    let mut buf = [x];
    group.all_reduce_sum(&mut buf)?;
    Ok(buf[0])
}

/// Every parameter becomes rank `root`'s (the start of a run: one set of initial weights).
pub fn broadcast_parameters<'t>(
    group: &dyn Collective,
    params: impl IntoIterator<Item = &'t Tensor>,
    root: usize,
) -> Result<()> {
    if group.size() == 1 {
        return Ok(());
    }
    for p in params {
        let mut values = p.to_vec()?;
        group.broadcast(&mut values, root)?;
        p.assign_(&Tensor::from_slice(p.gpu(), &values, p.shape())?)?;
    }
    Ok(())
}

/// Combines the ranks' gradients of `params` (name, tensor): each becomes the sum over the ranks
/// times `weight(name)` (1 / N averages). A parameter must have a gradient on every rank or on
/// none. Buckets of `bucket_floats` go through the host; the next bucket's readback is queued on
/// the device before this one is exchanged.
pub fn reduce_gradients<'t>(
    group: &dyn Collective,
    params: impl IntoIterator<Item = (&'t str, &'t Tensor)>,
    weight: impl Fn(&str) -> f32,
    bucket_floats: usize,
) -> Result<()> {
    if group.size() == 1 {
        return Ok(());
    }
    let params: Vec<(&str, &Tensor)> = params.into_iter().collect();
    let grads: Vec<Option<Tensor>> = params.iter().map(|(_, p)| p.grad()).collect();
    // Which parameters have a gradient must agree, or the buckets would differ in length.
    let mut have: Vec<f32> = grads.iter().map(|g| g.is_some() as u8 as f32).collect();
    let mine = have.clone();
    group.all_reduce_sum(&mut have)?;
    let n = group.size() as f32;
    if let Some(i) = (0..have.len()).find(|&i| have[i] != mine[i] * n) {
        return Err(Error::invalid(
            "all-reduce",
            format!("'{}' has a gradient on some ranks only ({} of {n})", params[i].0, have[i]),
        ));
    }
    let with_grad: Vec<(&str, &Tensor, &Tensor)> =
        params.iter().zip(&grads).filter_map(|(&(name, p), g)| g.as_ref().map(|g| (name, p, g))).collect();
    // Consecutive parameters, up to `bucket_floats` per bucket (a larger one alone).
    let mut buckets: Vec<Vec<usize>> = Vec::new();
    let mut filled = 0;
    for (i, (_, p, _)) in with_grad.iter().enumerate() {
        match buckets.last_mut() {
            Some(b) if filled + p.numel() <= bucket_floats => b.push(i),
            _ => {
                buckets.push(vec![i]);
                filled = 0;
            }
        }
        filled += p.numel();
    }
    let start = |b: &[usize]| -> Result<Vec<_>> { b.iter().map(|&i| with_grad[i].2.read_later()).collect() };
    let mut pending = match buckets.first() {
        Some(b) => start(b)?,
        None => return Ok(()),
    };
    for k in 0..buckets.len() {
        // Queued before this bucket's exchange, so the device copies while the network works.
        let next = match buckets.get(k + 1) {
            Some(b) => start(b)?,
            None => Vec::new(),
        };
        let mut flat = Vec::new();
        for values in pending {
            flat.extend(values.wait()?);
        }
        group.all_reduce_sum(&mut flat)?;
        let mut at = 0;
        for &i in &buckets[k] {
            let (name, p, _) = with_grad[i];
            let len = p.numel();
            let w = weight(name);
            let part: Vec<f32> = flat[at..at + len].iter().map(|x| x * w).collect();
            p.set_grad(Some(Tensor::from_slice(p.gpu(), &part, p.shape())?))?;
            at += len;
        }
        pending = next;
    }
    Ok(())
}

/// BatchNorm's running statistics of a checkpoint's tensors averaged over the ranks (they are
/// per rank during training, as in the official DDP run).
pub fn average_running_stats(group: &dyn Collective, tensors: &mut [(String, HostTensor)]) -> Result<()> {
    if group.size() == 1 {
        return Ok(());
    }
    let n = group.size() as f32;
    for (name, t) in tensors.iter_mut() {
        if name.ends_with(".running_mean") || name.ends_with(".running_var") {
            group.all_reduce_sum(&mut t.data)?;
            t.data.iter_mut().for_each(|x| *x /= n);
        }
    }
    Ok(())
}
