//! GroupNorm with careful f32 arithmetic.
//!
//! The official network amplifies every rounding in its early layers about a hundredfold (its
//! 3×3 convs cancel ~35× in their sums), and with burn 0.22's `GroupNorm` the FiLM features of
//! the parity fixtures drifted 2.4e-4 relative from the float64 reference, over the 1e-4
//! tolerance. Here the sums run in two levels (blocks of about √n values, then the blocks), the
//! variance is taken around a first mean (the corrected two-pass algorithm of Chan, Golub and
//! LeVeque), and the elementwise pass centres before it scales: `(x − μ)·(γ/σ) + β`. All in
//! the input dtype, so it runs on every backend (f64 is unreliable on wgpu). Measured on the
//! fixtures: 8.1e-5 (`lelan`) and 3.7e-5 (`lelan_col`), at burn's speed (2.7 ms for 128×112²;
//! burn 2.5 ms). Doing the whole norm in f64 gave 7.3e-5 / 4.0e-5 but cost 19 ms at 112².

use burn::config::Config;
use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};

/// Configuration of a [`GroupNorm`].
#[derive(Config, Debug, PartialEq)]
pub struct GroupNormConfig {
    /// Number of groups the channels are split into.
    pub num_groups: usize,
    /// Number of channels.
    pub num_channels: usize,
    /// Added to the variance, default 1e-5 (PyTorch's).
    #[config(default = 1e-5)]
    pub epsilon: f64,
}

/// Per-group normalisation of `[batch, channels, h, w]` with a per-channel affine map.
#[derive(Module, Debug)]
pub struct GroupNorm {
    /// Per-channel scale (PyTorch `weight`), initialised to 1.
    pub gamma: Param<Tensor<1>>,
    /// Per-channel shift (PyTorch `bias`), initialised to 0.
    pub beta: Param<Tensor<1>>,
    /// Number of groups.
    pub num_groups: usize,
    /// Variance epsilon.
    pub epsilon: f64,
}

impl GroupNormConfig {
    /// Builds the norm with the identity affine map. Panics if the groups do not divide the
    /// channels.
    pub fn init(&self, device: &Device) -> GroupNorm {
        assert!(
            self.num_groups > 0 && self.num_channels.is_multiple_of(self.num_groups),
            "{} groups do not divide {} channels",
            self.num_groups,
            self.num_channels
        );
        GroupNorm {
            gamma: Param::from_tensor(Tensor::ones([self.num_channels], device)),
            beta: Param::from_tensor(Tensor::zeros([self.num_channels], device)),
            num_groups: self.num_groups,
            epsilon: self.epsilon,
        }
    }
}

/// The largest divisor of `n` not above √n (1 for primes): how many blocks each group's sums
/// are split into.
fn block_count(n: usize) -> usize {
    let mut k = (n as f64).sqrt() as usize;
    while k > 1 && !n.is_multiple_of(k) {
        k -= 1;
    }
    k.max(1)
}

impl GroupNorm {
    /// `[batch, channels, h, w]` → same shape.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [batch, channels, h, w] = x.dims();
        let [expected] = self.gamma.val().dims();
        assert_eq!(
            channels, expected,
            "GroupNorm over {expected} channels got {channels}"
        );
        let groups = self.num_groups;
        let n = channels / groups * h * w;
        let blocks = block_count(n);
        // Sums in two levels (blocks of about √n values, then the blocks), so no f32
        // accumulation runs over more than about √n terms.
        let mean = |t: Tensor<4>| t.mean_dim(3).mean_dim(2);
        let grouped = x.clone().reshape([batch, groups, blocks, n / blocks]);
        let rough = mean(grouped.clone());
        // Shifted by the rough mean, the sums below see the spread, not the offset.
        let shifted = grouped - rough.clone();
        let correction = mean(shifted.clone());
        let var = mean(shifted.square()) - correction.clone().square();
        // Per-group mean and 1/σ become per-channel coefficients; the elementwise pass is then
        // `(x − μ)·(γ/σ) + β`, centring before scaling so the offset never meets the scale.
        let per_channel = |t: Tensor<4>| {
            t.reshape([batch, groups, 1])
                .expand([batch, groups, channels / groups])
                .reshape([batch, channels, 1, 1])
        };
        let inv_std = (var + self.epsilon).sqrt().recip();
        let scale = per_channel(inv_std) * self.gamma.val().reshape([1, channels, 1, 1]);
        let mean_c = per_channel(rough + correction);
        let beta = self.beta.val().reshape([1, channels, 1, 1]);
        (x - mean_c) * scale + beta
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    fn relative_error(got: &[f32], expected: &[f64]) -> f64 {
        let (mut diff, mut total) = (0.0, 0.0);
        for (g, e) in got.iter().zip(expected) {
            diff += (*g as f64 - e).powi(2);
            total += e * e;
        }
        (diff / total).sqrt()
    }

    /// Relative error of our norm of one group `[1, channels, side, side]` against f64.
    fn error_of(inputs: Vec<f32>, channels: usize, side: usize) -> f64 {
        let device = Device::flex();
        let values: Vec<f64> = inputs.iter().map(|v| *v as f64).collect();
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        let expected: Vec<f64> = values
            .iter()
            .map(|v| (v - mean) / (var + 1e-5).sqrt())
            .collect();
        let x = Tensor::<4>::from_data(TensorData::new(inputs, [1, channels, side, side]), &device);
        let ours = GroupNormConfig::new(1, channels).init(&device).forward(x);
        relative_error(
            &ours.into_data().try_into_vec_as::<f32>().expect("f32"),
            &expected,
        )
    }

    #[test]
    fn matches_a_float64_reference() {
        // 8 × 112² rectified values, as after the FiLM stem's first conv + ReLU.
        let rectified: Vec<f32> = (0..8 * 112 * 112)
            .map(|i| {
                (0.8 * (0.37 * i as f64).sin() + 0.3 * (0.011 * i as f64).cos() + 0.2).max(0.0)
                    as f32
            })
            .collect();
        let e = error_of(rectified, 8, 112);
        assert!(e < 3e-7, "rectified group: relative error {e:e}");
        // 2 × 112² values at 3.0 ± 0.01: f32 rounding of the inputs alone is ~1e-5 of the spread.
        let offset: Vec<f32> = (0..2 * 112 * 112)
            .map(|i| (3.0 + 0.01 * (0.37 * i as f64).sin()) as f32)
            .collect();
        let e = error_of(offset, 2, 112);
        assert!(e < 1e-5, "offset group: relative error {e:e}");
        assert_eq!(block_count(100_352), 256);
        assert_eq!(block_count(13), 1);
    }
}
