//! GroupNorm with accurate f32 statistics.
//!
//! burn 0.22's `GroupNorm` sums each group (up to 8 × 112² = 100 352 values in the FiLM stem)
//! in f32 and subtracts that mean once. The official network amplifies such rounding about a
//! hundredfold (its 3×3 convs cancel ~35× in the sum), and with it the FiLM features drifted
//! 2.4e-4 relative from the float64 reference on the parity fixtures, over the 1e-4 tolerance.
//! Here the norm runs in f64 with the mean corrected by a second pass over the centred values
//! (the corrected two-pass algorithm of Chan, Golub and LeVeque) and is rounded to the input
//! dtype once, after the affine map. PyTorch's CPU GroupNorm is similarly careful (cascade
//! sums). A fused single-pass kernel is the speed issue's business; this is the reference.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::tensor::{DType, Device, Tensor};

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
        // Statistics and the affine map in f64, one rounding back to the input dtype at the end:
        // every f32 rounding here is amplified by the cancelling convs that follow.
        let dtype = x.dtype();
        let wide = if dtype == DType::F64 {
            x
        } else {
            x.cast(DType::F64)
        };
        let grouped = wide.reshape([batch, groups, channels / groups * h * w]);
        let shifted = grouped.clone() - grouped.mean_dim(2);
        let centered = shifted.clone() - shifted.mean_dim(2);
        let var = centered.clone().square().mean_dim(2);
        let normalised = (centered / (var + self.epsilon).sqrt()).reshape([batch, channels, h, w]);
        let gamma = self
            .gamma
            .val()
            .cast(DType::F64)
            .reshape([1, channels, 1, 1]);
        let beta = self
            .beta
            .val()
            .cast(DType::F64)
            .reshape([1, channels, 1, 1]);
        let out = normalised * gamma + beta;
        if dtype == DType::F64 {
            out
        } else {
            out.cast(dtype)
        }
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

    #[test]
    fn matches_a_float64_reference_on_a_large_offset_group() {
        // One group of 2 × 112² values around 3.0 with sd ≈ 0.01: the case where a one-pass
        // f32 mean loses digits. The reference is computed in f64 from the same f32 inputs.
        let device = Device::flex();
        let n = 2 * 112 * 112;
        let inputs: Vec<f32> = (0..n)
            .map(|i| (3.0 + 0.01 * (0.37 * i as f64).sin()) as f32)
            .collect();
        let values: Vec<f64> = inputs.iter().map(|v| *v as f64).collect();
        let mean = values.iter().sum::<f64>() / n as f64;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
        let expected: Vec<f64> = values
            .iter()
            .map(|v| (v - mean) / (var + 1e-5).sqrt())
            .collect();
        let x = Tensor::<4>::from_data(
            TensorData::new(inputs, [1, 2, 112, 112]),
            (&device, DType::F32),
        );
        let ours = GroupNormConfig::new(1, 2).init(&device).forward(x.clone());
        let stock = burn::nn::GroupNormConfig::new(1, 2)
            .init(&device)
            .forward(x);
        let ours = relative_error(
            &ours.into_data().try_into_vec_as::<f32>().expect("f32"),
            &expected,
        );
        let stock = relative_error(
            &stock.into_data().try_into_vec_as::<f32>().expect("f32"),
            &expected,
        );
        eprintln!("relative error: corrected two-pass {ours:e}, burn GroupNorm {stock:e}");
        assert!(ours < 1e-6, "corrected two-pass relative error {ours:e}");
        assert!(
            ours < stock,
            "corrected two-pass {ours:e} is not better than burn's {stock:e}"
        );
    }
}
