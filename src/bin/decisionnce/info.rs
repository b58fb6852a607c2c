//! `decisionnce info`: what the engine sees and what it chose.

use decisionnce::info::{AdapterReport, adapters_found};
use decisionnce::{AdapterChoice, Result};

pub fn run(choice: AdapterChoice) -> Result<()> {
    let adapters = adapters_found();
    outln!("adapters found: {}", adapters.len())?;
    for a in &adapters {
        outln!("  - {a}")?;
    }
    let gpu = crate::open_gpu(choice)?;
    let report = AdapterReport::gather(&gpu, adapters);
    outln!("chosen ({choice}): {}", report.chosen)?;
    if let Some(hint) = &report.gl_hint {
        outln!("  note: {hint}")?;
    }
    outln!("features the engine uses:")?;
    for f in &report.features {
        outln!("  {:<16} {}", f.name, f.state())?;
    }
    outln!("key limits:")?;
    for (name, value) in &report.limits {
        outln!("  {name:<33} {value}")?;
    }
    outln!("matmul kernel: {}", report.matmul_kernel)?;
    Ok(())
}
