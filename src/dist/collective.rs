//! The collective operations data-parallel training needs, over flat f32 buffers, with the
//! single-process implementation ([`Single`]); the MPI one is in `dist::mpi` (feature `mpi`).

use crate::error::{Error, Result};

/// A group of ranks that run the same program in lockstep: every rank calls the same operations
/// in the same order with buffers of the same length.
pub trait Collective {
    /// This process's rank, 0..size.
    fn rank(&self) -> usize;
    /// The number of ranks.
    fn size(&self) -> usize;
    /// Every rank's `buf` becomes the element-wise sum over the ranks.
    fn all_reduce_sum(&self, buf: &mut [f32]) -> Result<()>;
    /// Every rank's `local` (the same length on every rank), concatenated in rank order.
    fn all_gather(&self, local: &[f32]) -> Result<Vec<f32>>;
    /// The element-wise sum over the ranks of `buf` (size x n long), of which this rank keeps
    /// its part n (rank r: elements r*n..(r+1)*n).
    fn reduce_scatter_sum(&self, buf: &[f32]) -> Result<Vec<f32>>;
    /// Every rank's `buf` becomes rank `root`'s.
    fn broadcast(&self, buf: &mut [f32], root: usize) -> Result<()>;
    /// Returns once every rank has called it.
    fn barrier(&self) -> Result<()>;
    /// Where this rank runs, for messages ("rank 1 of 4").
    fn describe(&self) -> String {
        format!("rank {} of {}", self.rank(), self.size())
    }
}

/// One process alone: every operation is the identity.
#[derive(Clone, Copy, Debug, Default)]
pub struct Single;

impl Collective for Single {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn all_reduce_sum(&self, _buf: &mut [f32]) -> Result<()> {
        Ok(())
    }
    fn all_gather(&self, local: &[f32]) -> Result<Vec<f32>> {
        Ok(local.to_vec())
    }
    fn reduce_scatter_sum(&self, buf: &[f32]) -> Result<Vec<f32>> {
        part_len(buf.len(), 1)?;
        Ok(buf.to_vec())
    }
    fn broadcast(&self, _buf: &mut [f32], root: usize) -> Result<()> {
        check_root(root, 1)
    }
    fn barrier(&self) -> Result<()> {
        Ok(())
    }
}

/// A root rank that exists.
pub(crate) fn check_root(root: usize, size: usize) -> Result<()> {
    if root < size {
        Ok(())
    } else {
        Err(Error::invalid("collective", format!("broadcast from rank {root} of {size}")))
    }
}

/// The length of each rank's part when `len` elements are scattered over `size` ranks.
pub(crate) fn part_len(len: usize, size: usize) -> Result<usize> {
    if size == 0 || !len.is_multiple_of(size) {
        return Err(Error::invalid(
            "collective",
            format!("reduce-scatter of {len} elements does not split evenly over {size} ranks"),
        ));
    }
    Ok(len / size)
}

#[cfg(test)]
mod tests {
    use super::{Collective, Single};

    #[test]
    fn one_process_alone_is_the_identity_and_refuses_what_a_group_would() {
        let s = Single;
        assert_eq!((s.rank(), s.size()), (0, 1));
        let mut v = vec![1.0, -2.0, 3.5];
        s.all_reduce_sum(&mut v).unwrap();
        assert_eq!(v, [1.0, -2.0, 3.5]);
        assert_eq!(s.all_gather(&v).unwrap(), v);
        assert_eq!(s.reduce_scatter_sum(&v).unwrap(), v);
        s.broadcast(&mut v, 0).unwrap();
        assert!(s.broadcast(&mut v, 1).is_err(), "no rank 1");
        s.barrier().unwrap();
        assert!(super::part_len(5, 2).is_err() && super::part_len(6, 2).unwrap() == 3);
        assert!(super::part_len(3, 0).is_err());
    }
}
