//! Learning rate per optimiser step.

/// Linear warm-up from `peak / warmup` to `peak` over the first `warmup` steps, then a
/// cosine from `peak` to 0 at `total` steps (and 0 after).
pub fn learning_rate(step: usize, peak: f64, warmup: usize, total: usize) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1);
    let t = ((step - warmup) as f64 / span as f64).min(1.0);
    peak * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warm_up_then_cosine() {
        assert!((learning_rate(0, 1e-4, 4, 104) - 0.25e-4).abs() < 1e-15);
        assert!((learning_rate(3, 1e-4, 4, 104) - 1e-4).abs() < 1e-15);
        assert!((learning_rate(4, 1e-4, 4, 104) - 1e-4).abs() < 1e-15);
        assert!(
            (learning_rate(54, 1e-4, 4, 104) - 0.5e-4).abs() < 1e-15,
            "half-way down the cosine"
        );
        assert!(learning_rate(104, 1e-4, 4, 104).abs() < 1e-20);
        assert!(
            learning_rate(500, 1e-4, 4, 104).abs() < 1e-20,
            "no rise after the end (PyTorch's cosine rises again)"
        );
    }
}
