//! Whether composite ops run their fused kernels (the default) or the unfused composition of
//! single ops they replace, which stays their reference. `DECISIONNCE_FUSION=off` (or `bench
//! train --unfused`) runs the unfused paths, for comparison.

use std::sync::atomic::{AtomicU8, Ordering};

const UNSET: u8 = 0;
const ON: u8 = 1;
const OFF: u8 = 2;

static STATE: AtomicU8 = AtomicU8::new(UNSET);

/// Whether fused kernels run: `set_enabled`'s last value, else the environment (anything but
/// `off`, `0` or `false` in DECISIONNCE_FUSION means on).
pub fn enabled() -> bool {
    match STATE.load(Ordering::Relaxed) {
        ON => true,
        OFF => false,
        _ => {
            let off = super::env_says_off("DECISIONNCE_FUSION");
            STATE.store(if off { OFF } else { ON }, Ordering::Relaxed);
            !off
        }
    }
}

/// Turns the fused kernels on or off for the whole process.
pub fn set_enabled(on: bool) {
    STATE.store(if on { ON } else { OFF }, Ordering::Relaxed);
}
