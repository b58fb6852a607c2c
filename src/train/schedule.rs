//! Learning-rate schedule: linear warmup, then cosine decay to a floor.

/// `lr(step)` for step = 0, 1, ...: rises linearly from `base / warmup` to `base` over the first
/// `warmup` steps, then follows half a cosine from `base` down to `min_lr` at `total` steps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CosineSchedule {
    pub base: f32,
    pub min_lr: f32,
    pub warmup: u64,
    pub total: u64,
}

impl CosineSchedule {
    pub fn lr(&self, step: u64) -> f32 {
        if step < self.warmup {
            return self.base * (step + 1) as f32 / self.warmup as f32;
        }
        let span = self.total.saturating_sub(self.warmup).max(1);
        let t = ((step - self.warmup) as f64 / span as f64).min(1.0);
        let cos = 0.5 * (1.0 + (std::f64::consts::PI * t).cos());
        (self.min_lr as f64 + (self.base - self.min_lr) as f64 * cos) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::CosineSchedule;

    #[test]
    fn warmup_then_cosine() {
        let s = CosineSchedule { base: 1.0, min_lr: 0.0, warmup: 10, total: 110 };
        assert!((s.lr(0) - 0.1).abs() < 1e-6);
        assert!((s.lr(9) - 1.0).abs() < 1e-6);
        assert!((s.lr(10) - 1.0).abs() < 1e-6);
        assert!((s.lr(60) - 0.5).abs() < 1e-6);
        assert!(s.lr(110).abs() < 1e-6 && s.lr(500).abs() < 1e-6);
        let flat = CosineSchedule { base: 2.0, min_lr: 2.0, warmup: 0, total: 5 };
        assert_eq!(flat.lr(3), 2.0);
    }
}
