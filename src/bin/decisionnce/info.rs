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
    let precisions: Vec<&str> = report.precisions.iter().map(|d| d.name()).collect();
    outln!("precisions: {}", precisions.join(", "))?;
    match (report.cooperative_matrix, report.matrix_shapes.as_slice()) {
        (false, _) => outln!("cooperative matrices: no (EXPERIMENTAL_COOPERATIVE_MATRIX not offered)")?,
        (true, []) => outln!("cooperative matrices: the feature, but no configurations")?,
        (true, shapes) => {
            outln!("cooperative matrices (M x N x K, A/B -> C; not used by the engine yet):")?;
            for s in shapes {
                outln!("  {s}")?;
            }
        }
    }
    outln!("key limits:")?;
    for (name, value) in &report.limits {
        outln!("  {name:<33} {value}")?;
    }
    outln!("matmul kernel: {}", report.matmul_kernel)?;
    if report.software {
        let lanes = gpu.fixed_subgroup_size().map_or_else(|| "-".to_owned(), |l| l.to_string());
        match &report.software_vector_width {
            Some((value, true)) => outln!(
                "software vectors: LP_NATIVE_VECTOR_WIDTH={value}, set by the engine (this CPU has AVX-512; \
                 LP_NATIVE_VECTOR_WIDTH=256 keeps Mesa's default), {lanes} lanes"
            )?,
            Some((value, false)) => outln!(
                "software vectors: LP_NATIVE_VECTOR_WIDTH={value}, from the environment, {lanes} lanes"
            )?,
            None => outln!("software vectors: Mesa's default width, {lanes} lanes")?,
        }
    }
    Ok(())
}
