//! Files the engine reads and writes: tensors in the safetensors format (objective inputs and
//! outputs, model checkpoints) and images (`image`: the decoding rule every image reader uses).

pub mod image;
pub mod safetensors;

pub use self::safetensors::{TensorFile, write_f32};

use crate::error::{Error, Result};
use std::path::Path;

/// Refuses an output path that names one of `inputs`, so writing the output cannot replace an
/// input: the same path string, or (when both exist) the same file reached another way (after
/// canonicalisation, or as a hard link on Unix). `op` names the command in the error.
pub fn refuse_overwrite_input(out: &Path, inputs: &[&Path], op: &'static str) -> Result<()> {
    for &input in inputs {
        if out == input || same_existing_file(out, input) {
            return Err(Error::invalid(
                op,
                format!(
                    "the output {} is the input {}: refusing to overwrite an input, choose another output path",
                    out.display(),
                    input.display()
                ),
            ));
        }
    }
    Ok(())
}

/// Whether both paths exist and are the same file.
fn same_existing_file(a: &Path, b: &Path) -> bool {
    if let (Ok(ca), Ok(cb)) = (a.canonicalize(), b.canonicalize()) {
        if ca == cb {
            return true;
        }
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(ma), Ok(mb)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return ma.dev() == mb.dev() && ma.ino() == mb.ino();
        }
    }
    false
}
