//! The velocity head (official `DenseNetwork_lelan`, reference §6).

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor, activation};

/// Configuration of a [`VelocityHead`].
#[derive(Config, Debug, PartialEq)]
pub struct VelocityHeadConfig {
    /// Input width (d_model).
    pub d_input: usize,
    /// Hidden widths (official [64, 16]).
    pub hidden: Vec<usize>,
    /// Commands per prediction N; the last layer outputs 2N.
    pub horizon: usize,
    /// Linear velocity at sigmoid 1, m/s (official 0.5).
    pub v_max_mps: f64,
    /// Angular velocity magnitude at sigmoid 0 or 1, rad/s (official 1.0).
    pub w_max_radps: f64,
}

impl VelocityHeadConfig {
    /// Builds the head with random weights.
    pub fn init(&self, device: &Device) -> VelocityHead {
        let mut widths = vec![self.d_input];
        widths.extend(&self.hidden);
        widths.push(2 * self.horizon);
        VelocityHead {
            layers: widths
                .windows(2)
                .map(|w| LinearConfig::new(w[0], w[1]).init(device))
                .collect(),
            horizon: self.horizon,
            v_max_mps: self.v_max_mps,
            w_max_radps: self.w_max_radps,
        }
    }
}

/// MLP with ReLU between layers and a sigmoid at the end, split into `v = v_max·s[:N]` ∈
/// [0, v_max] and `ω = ω_max·2(s[N:] − ½)` ∈ [−ω_max, ω_max] (positive ω turns left).
#[derive(Module, Debug)]
pub struct VelocityHead {
    /// The linear layers (official `network.0`, `.2`, `.4`).
    pub layers: Vec<Linear>,
    /// Commands per prediction N.
    pub horizon: usize,
    /// Linear velocity scale, m/s.
    pub v_max_mps: f64,
    /// Angular velocity scale, rad/s.
    pub w_max_radps: f64,
}

impl VelocityHead {
    /// `[batch, d_input]` → `(v [batch, N] m/s, ω [batch, N] rad/s)`.
    pub fn forward(&self, x: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let mut x = x;
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x);
            x = if i < last {
                activation::relu(x)
            } else {
                activation::sigmoid(x)
            };
        }
        let n = self.horizon;
        let v = x.clone().narrow(1, 0, n) * self.v_max_mps;
        let w = (x.narrow(1, n, n) - 0.5) * (2.0 * self.w_max_radps);
        (v, w)
    }
}
