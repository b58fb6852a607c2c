//! The software adapter's vector width.
//!
//! lavapipe (Mesa's Vulkan on the CPU) compiles every shader for one SIMD width, its subgroup
//! size: 256-bit vectors (8 lanes of f32) unless `LP_NATIVE_VECTOR_WIDTH` says otherwise, even on
//! CPUs with AVX-512, where Mesa leaves 512 bits off by default (on some Intel parts the wide
//! units lower the clock). Measured on an AMD EPYC with AVX-512 (2 cores), at 512 bits (16 lanes)
//! the engine's GEMM kernels run 1.14-1.9x faster (with their 16-lane register blocks, see
//! `ops::subgroup_gemm_block`) and an RN50 training step 1.28x (17.2 -> 13.4 s). So before the
//! first wgpu instance of the process the engine sets `LP_NATIVE_VECTOR_WIDTH=512` where the CPU
//! has the AVX-512 subsets LLVM's 512-bit code uses, unless the variable is already set:
//! `LP_NATIVE_VECTOR_WIDTH=256` keeps Mesa's default. Mesa reads it once per process, when its
//! driver first loads, so a program that embeds the engine and opens its own Vulkan instance
//! first should set it itself. Hardware drivers ignore it.

use std::ffi::OsStr;
use std::sync::Once;
use std::sync::atomic::{AtomicBool, Ordering};

/// Mesa's variable for llvmpipe's and lavapipe's SIMD width in bits.
pub const VECTOR_WIDTH_VAR: &str = "LP_NATIVE_VECTOR_WIDTH";

/// The width the engine asks for, given the variable's current value and whether the CPU has
/// AVX-512 (F, BW, DQ and VL): 512 where it is unset and the CPU has them, else nothing (a user's
/// setting, whatever it is, stands).
fn width_to_set(current: Option<&OsStr>, avx512: bool) -> Option<&'static str> {
    (current.is_none() && avx512).then_some("512")
}

/// Whether the CPU has the AVX-512 subsets 512-bit LLVM code for lavapipe's shaders uses.
fn cpu_has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512vl")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Sets `LP_NATIVE_VECTOR_WIDTH` as [`width_to_set`] says, once per process; called before every
/// wgpu instance the engine creates.
pub(crate) fn prefer_wide_vectors() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if let Some(width) = width_to_set(std::env::var_os(VECTOR_WIDTH_VAR).as_deref(), cpu_has_avx512()) {
            // SAFETY: done once, before the engine's first wgpu instance loads the Vulkan
            // drivers (the only readers of this variable). Rust's own environment accesses are
            // serialised with this write; what remains is a C library in another thread reading
            // the environment at this very moment, which an embedding program avoids by setting
            // the variable itself before it starts threads (see the module's documentation).
            unsafe { std::env::set_var(VECTOR_WIDTH_VAR, width) };
            SET_BY_ENGINE.store(true, Ordering::Relaxed);
        }
    });
}

/// `LP_NATIVE_VECTOR_WIDTH` as this process has it, and whether the engine set it (rather than
/// the environment the process started with); `None` where it is unset. For `info`.
pub fn vector_width_setting() -> Option<(String, bool)> {
    let value = std::env::var(VECTOR_WIDTH_VAR).ok()?;
    Some((value, SET_BY_ENGINE.load(Ordering::Relaxed)))
}

static SET_BY_ENGINE: AtomicBool = AtomicBool::new(false);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wide_vectors_only_where_unset_and_the_cpu_has_avx512() {
        assert_eq!(width_to_set(None, true), Some("512"));
        assert_eq!(width_to_set(None, false), None);
        // A user's choice stands, even one the engine would not make.
        assert_eq!(width_to_set(Some(OsStr::new("256")), true), None);
        assert_eq!(width_to_set(Some(OsStr::new("512")), false), None);
        assert_eq!(width_to_set(Some(OsStr::new("")), true), None);
    }
}
