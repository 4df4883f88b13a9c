//! The learning-rate schedule: the reference's linear decay to 0 over the run's frame budget.
//!
//! It is a function of frames (real environment steps consumed), not of updates, so a resumed run and a
//! run with other batch sizes follow the same curve.

/// Learning rate after `frames` of `total_frames`: `lr * (1 - frames / total_frames)`, never below 0;
/// the constant `lr` when `decay` is off.
pub fn learning_rate(lr: f64, frames: u64, total_frames: u64, decay: bool) -> f64 {
    if !decay || total_frames == 0 {
        return lr;
    }
    let left = 1.0 - frames as f64 / total_frames as f64;
    lr * left.max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decays_linearly_to_zero_at_the_budget() {
        let lr = 7e-4;
        assert_eq!(learning_rate(lr, 0, 25_000_000, true), lr);
        assert!((learning_rate(lr, 12_500_000, 25_000_000, true) - 3.5e-4).abs() < 1e-12);
        assert!((learning_rate(lr, 20_000_000, 25_000_000, true) - 1.4e-4).abs() < 1e-12);
        assert_eq!(learning_rate(lr, 25_000_000, 25_000_000, true), 0.0);
        assert_eq!(learning_rate(lr, 30_000_000, 25_000_000, true), 0.0);
        assert_eq!(learning_rate(lr, 20_000_000, 25_000_000, false), lr);
    }
}
