//! The velocity head (official `DenseNetwork_lelan`, reference §6), and ours with several
//! proposed paths and a selector.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor, activation};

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
    /// Paths the head proposes (ours; 1, the default, is the official head): each has its own
    /// last layer, and a selector over the input picks the one the commands are.
    #[config(default = 1)]
    pub path_modes: usize,
}

impl VelocityHeadConfig {
    /// Builds the head with random weights.
    pub fn init(&self, device: &Device) -> VelocityHead {
        let mut widths = vec![self.d_input];
        widths.extend(&self.hidden);
        widths.push(2 * self.horizon);
        let last = [widths[widths.len() - 2], widths[widths.len() - 1]];
        let extra = self.path_modes.max(1) - 1;
        VelocityHead {
            layers: widths
                .windows(2)
                .map(|w| LinearConfig::new(w[0], w[1]).init(device))
                .collect(),
            modes: (0..extra)
                .map(|_| LinearConfig::new(last[0], last[1]).init(device))
                .collect(),
            selector: (extra > 0).then(|| zero_selector(self.d_input, self.path_modes, device)),
            horizon: self.horizon,
            v_max_mps: self.v_max_mps,
            w_max_radps: self.w_max_radps,
        }
    }
}

/// The selector of `paths` paths over inputs of width `d_input`: a linear map whose weight and
/// bias start at zero, every path equally likely.
pub fn zero_selector(d_input: usize, paths: usize, device: &Device) -> Linear {
    LinearConfig::new(d_input, paths)
        .with_initializer(Initializer::Zeros)
        .init(device)
}

/// Every path a head with several proposes ([`VelocityHeadConfig::path_modes`] > 1).
#[derive(Debug, Clone)]
pub struct PathModes {
    /// Linear velocity commands `[batch, modes, N]`, m/s.
    pub v_mps: Tensor<3>,
    /// Angular velocity commands `[batch, modes, N]`, rad/s.
    pub w_radps: Tensor<3>,
    /// The selector's logits `[batch, modes]`; the commands are the path of the largest (the
    /// first of equal ones).
    pub logits: Tensor<2>,
}

/// MLP with ReLU between layers and a sigmoid at the end, split into `v = v_max·s[:N]` ∈
/// [0, v_max] and `ω = ω_max·2(s[N:] − ½)` ∈ [−ω_max, ω_max] (positive ω turns left).
///
/// With several paths (ours) the hidden features feed one last layer per path (`layers`'
/// last for the first, `modes` for the others), and `selector` (a linear map of the head's
/// input) scores them.
#[derive(Module, Debug)]
pub struct VelocityHead {
    /// The linear layers (official `network.0`, `.2`, `.4`).
    pub layers: Vec<Linear>,
    /// The last layers of the paths after the first (empty for the official head).
    pub modes: Vec<Linear>,
    /// `Linear(d_input → paths)`, the selector's logits; `None` with one path.
    pub selector: Option<Linear>,
    /// Commands per prediction N.
    pub horizon: usize,
    /// Linear velocity scale, m/s.
    pub v_max_mps: f64,
    /// Angular velocity scale, rad/s.
    pub w_max_radps: f64,
}

impl VelocityHead {
    /// `[batch, d_input]` → `(v [batch, N] m/s, ω [batch, N] rad/s)`: the selected path's
    /// commands (the only one for the official head).
    pub fn forward(&self, x: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let (v, w, _) = self.forward_modes(x);
        (v, w)
    }

    /// [`VelocityHead::forward`], with every proposed path and the selector's logits for a
    /// head with several.
    pub fn forward_modes(&self, x: Tensor<2>) -> (Tensor<2>, Tensor<2>, Option<PathModes>) {
        let input = x.clone();
        let mut hidden = x;
        let last = self.layers.len() - 1;
        for layer in &self.layers[..last] {
            hidden = activation::relu(layer.forward(hidden));
        }
        let n = self.horizon;
        let commands = |layer: &Linear| {
            let s = activation::sigmoid(layer.forward(hidden.clone()));
            let v = s.clone().narrow(1, 0, n) * self.v_max_mps;
            let w = (s.narrow(1, n, n) - 0.5) * (2.0 * self.w_max_radps);
            (v, w)
        };
        let (v, w) = commands(&self.layers[last]);
        let Some(selector) = &self.selector else {
            return (v, w, None);
        };
        let (mut vs, mut ws) = (vec![v.unsqueeze_dim(1)], vec![w.unsqueeze_dim(1)]);
        for layer in &self.modes {
            let (v, w) = commands(layer);
            vs.push(v.unsqueeze_dim(1));
            ws.push(w.unsqueeze_dim(1));
        }
        let modes = PathModes {
            v_mps: Tensor::cat(vs, 1),
            w_radps: Tensor::cat(ws, 1),
            logits: selector.forward(input),
        };
        let chosen = modes.logits.clone().argmax(1);
        let (v, w) = (
            select_path(modes.v_mps.clone(), chosen.clone()),
            select_path(modes.w_radps.clone(), chosen),
        );
        (v, w, Some(modes))
    }
}

/// Row `index[b]` of each `paths[b]`: `[batch, modes, N]`, `[batch, 1]` → `[batch, N]`.
pub fn select_path(paths: Tensor<3>, index: Tensor<2, Int>) -> Tensor<2> {
    let [batch, _, n] = paths.dims();
    let index = index.reshape([batch, 1, 1]).repeat_dim(2, n);
    paths.gather(1, index).reshape([batch, n])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Param;
    use burn::tensor::TensorData;

    #[test]
    fn the_commands_are_the_path_of_the_largest_logit_the_first_of_equal_ones() {
        let device = Device::flex();
        let mut head = VelocityHeadConfig::new(4, vec![3], 2, 0.5, 1.0)
            .with_path_modes(2)
            .init(&device);
        // Logits (x0 − x1, 0): sample 0 picks path 0, sample 1 path 1, sample 2 (equal) path 0.
        let weight = Tensor::<2>::from_data(
            TensorData::new(vec![1.0f32, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [4, 2]),
            &device,
        );
        head.selector = Some(Linear {
            weight: Param::from_tensor(weight),
            bias: None,
        });
        let x = Tensor::<2>::from_data(
            TensorData::new(
                vec![
                    2.0f32, 1.0, 0.3, -0.2, 0.0, 1.5, 0.7, 0.1, 0.5, 0.5, -0.4, 0.9,
                ],
                [3, 4],
            ),
            &device,
        );
        let (v, w, modes) = head.forward_modes(x);
        let modes = modes.expect("two paths");
        let rows = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().expect("f32");
        let path = |t: &Tensor<3>, b: usize, p: usize| -> Vec<f32> {
            t.clone()
                .narrow(0, b, 1)
                .narrow(1, p, 1)
                .reshape([2])
                .into_data()
                .try_to_vec::<f32>()
                .expect("f32")
        };
        let (v, w) = (rows(v), rows(w));
        for (b, chosen) in [0usize, 1, 0].into_iter().enumerate() {
            assert_eq!(
                v[2 * b..2 * b + 2],
                path(&modes.v_mps, b, chosen)[..],
                "v of sample {b}"
            );
            assert_eq!(
                w[2 * b..2 * b + 2],
                path(&modes.w_radps, b, chosen)[..],
                "ω of sample {b}"
            );
            let other = path(&modes.v_mps, b, 1 - chosen);
            assert_ne!(
                v[2 * b..2 * b + 2],
                other[..],
                "the paths of sample {b} differ"
            );
        }
    }
}
