//! The statistics the evaluation reports: correlations with time, ranks, means and spreads.

/// Pearson's correlation of `y` with its index; 0 when either is constant.
pub fn correlation_with_time(y: &[f32]) -> f64 {
    let y: Vec<f64> = y.iter().map(|&v| v as f64).collect();
    pearson_with_index(&y)
}

/// Spearman's rank correlation of `y` with its index: Pearson's correlation of `y`'s ranks (ties
/// share their mean rank) with the index; 0 when `y` is constant.
pub fn rank_correlation_with_time(y: &[f32]) -> f64 {
    pearson_with_index(&ranks(y))
}

fn pearson_with_index(y: &[f64]) -> f64 {
    let n = y.len() as f64;
    if y.len() < 2 {
        return 0.0;
    }
    let mean_t = (n - 1.0) / 2.0;
    let mean_y = y.iter().sum::<f64>() / n;
    let (mut sty, mut stt, mut syy) = (0.0, 0.0, 0.0);
    for (t, &v) in y.iter().enumerate() {
        let (dt, dy) = (t as f64 - mean_t, v - mean_y);
        sty += dt * dy;
        stt += dt * dt;
        syy += dy * dy;
    }
    if stt == 0.0 || syy == 0.0 { 0.0 } else { sty / (stt * syy).sqrt() }
}

/// The 1-based rank of each value in ascending order; tied values share the mean of their ranks.
pub fn ranks(y: &[f32]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..y.len()).collect();
    order.sort_by(|&a, &b| y[a].total_cmp(&y[b]));
    let mut out = vec![0.0; y.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i + 1;
        while j < order.len() && y[order[j]] == y[order[i]] {
            j += 1;
        }
        // Positions i..j (0-based) hold one value: ranks i+1..=j, whose mean is (i + 1 + j) / 2.
        let rank = (i + 1 + j) as f64 / 2.0;
        for &k in &order[i..j] {
            out[k] = rank;
        }
        i = j;
    }
    out
}

/// Where `scores[own]` stands among `scores`, best (largest) first: 1 + the number of other
/// entries at least as large, so a tie counts against `own` and a constant row ranks last.
pub fn rank_of(scores: &[f32], own: usize) -> usize {
    1 + scores.iter().enumerate().filter(|&(k, &s)| k != own && s >= scores[own]).count()
}

/// Mean and sample standard deviation (n - 1 in the denominator; 0 for fewer than two values).
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (0.0, 0.0);
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() < 2 {
        return (mean, 0.0);
    }
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pearson_and_spearman_with_time() {
        assert!((correlation_with_time(&[0.1, 0.2, 0.3, 0.4]) - 1.0).abs() < 1e-9);
        assert!((correlation_with_time(&[3.0, 1.0, -1.0]) + 1.0).abs() < 1e-9);
        assert_eq!(correlation_with_time(&[0.5, 0.5, 0.5]), 0.0);
        assert_eq!(correlation_with_time(&[0.5]), 0.0);
        // t = 0..3 against y = (0, 1, 0, 1): cov 0.5 / sqrt(5 * 1) over n.
        assert!((correlation_with_time(&[0.0, 1.0, 0.0, 1.0]) - 0.4472135955).abs() < 1e-6);
        // Monotone but far from linear: Spearman 1, Pearson below 1.
        let y = [0.0, 0.01, 0.02, 5.0];
        assert!((rank_correlation_with_time(&y) - 1.0).abs() < 1e-12);
        assert!(correlation_with_time(&y) < 0.9);
        // Ranks (1, 2.5, 2.5, 4) against t: 4.5 / sqrt(5 * 4.5).
        let tied = rank_correlation_with_time(&[0.0, 1.0, 1.0, 2.0]);
        assert!((tied - 4.5 / (5.0f64 * 4.5).sqrt()).abs() < 1e-12, "{tied}");
        assert_eq!(rank_correlation_with_time(&[2.0, 2.0]), 0.0);
    }

    #[test]
    fn ranks_share_ties_and_rank_of_counts_ties_against_own() {
        assert_eq!(ranks(&[3.0, 1.0, 2.0, 1.0]), vec![4.0, 1.5, 3.0, 1.5]);
        assert_eq!(rank_of(&[0.1, 0.5, 0.3], 1), 1);
        assert_eq!(rank_of(&[0.1, 0.5, 0.3], 0), 3);
        assert_eq!(rank_of(&[0.2, 0.2, 0.2], 1), 3);
        let (m, s) = mean_std(&[1.0, 2.0, 3.0]);
        assert_eq!((m, s), (2.0, 1.0));
        assert_eq!(mean_std(&[4.0]), (4.0, 0.0));
    }
}
