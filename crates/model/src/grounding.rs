//! The grounding head (ours; the official network has none): where in the image the prompt
//! points.
//!
//! The FiLM network modulates the maps of its residual blocks by the prompt. This head reads
//! every position of the last modulated map, channels last `[batch, h·w, C]`, and gives one
//! logit per position. Trained with [`grounding_objective`] against the prompted object's box
//! in the image, it asks the modulated map itself to say where the named object is: a signal
//! for every position of the map, where the pose objective reaches the FiLM network only
//! through the 24 commands. The commands do not read the head; a policy without one is the
//! same network.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::{Device, Tensor, activation};

/// Configuration of a [`GroundingHead`].
#[derive(Config, Debug, PartialEq)]
pub struct GroundingHeadConfig {
    /// Channels of each map position (the FiLM network's `channels`).
    pub channels: usize,
    /// Hidden widths of the per-position MLP (empty: one linear map to the logit).
    pub hidden: Vec<usize>,
    /// Whether the commands read the head too ([`GroundingHead::fused_token`]): the map pooled
    /// where the head points and the pointed position, projected to the FiLM token's width
    /// and added to it. The projection starts at zero, so a policy given a fused head starts
    /// out as it was.
    pub fused: bool,
    /// The token width the fused projection outputs (the policy's `d_model`).
    pub d_model: usize,
}

impl GroundingHeadConfig {
    /// Builds the head with random weights.
    pub fn init(&self, device: &Device) -> GroundingHead {
        let mut widths = vec![self.channels];
        widths.extend(&self.hidden);
        widths.push(1);
        GroundingHead {
            layers: widths
                .windows(2)
                .map(|w| LinearConfig::new(w[0], w[1]).init(device))
                .collect(),
            fusion: self.fused.then(|| {
                LinearConfig::new(self.channels + 2, self.d_model)
                    .with_initializer(Initializer::Zeros)
                    .init(device)
            }),
        }
    }
}

/// Per-position MLP (ReLU between layers) from a map position's channels to one logit.
#[derive(Module, Debug)]
pub struct GroundingHead {
    /// The linear layers; the last has one output.
    pub layers: Vec<Linear>,
    /// Linear(C + 2 → d_model) of the fused head ([`GroundingHeadConfig::fused`]).
    pub fusion: Option<Linear>,
}

impl GroundingHead {
    /// `[batch, positions, C]` (channels last) → logits `[batch, positions]`.
    pub fn forward(&self, map: Tensor<3>) -> Tensor<2> {
        let [batch, positions, _] = map.dims();
        let last = self.layers.len() - 1;
        let mut x = map;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x);
            if i < last {
                x = activation::relu(x);
            }
        }
        x.reshape([batch, positions])
    }
}

impl GroundingHead {
    /// For a fused head, what it adds to the FiLM token `[batch, d_model]`: with `p` the
    /// softmax of `logits` `[batch, h·w]` over the positions of `map` `[batch, h·w, C]` (a
    /// square grid, [`grid_side`]), `fusion([Σ p·map, Σ p·x, Σ p·y])`, x and y each position's
    /// coordinates in [−1, 1] as the FiLM network's coordinate maps. `None` for a head that is
    /// not fused.
    pub fn fused_token(&self, map: Tensor<3>, logits: Tensor<2>) -> Option<Tensor<2>> {
        let fusion = self.fusion.as_ref()?;
        let [batch, positions, channels] = map.dims();
        let side = grid_side(positions);
        let p = activation::softmax(logits, 1).reshape([batch, 1, positions]);
        let pooled = p.clone().matmul(map).reshape([batch, channels]);
        let device = p.device();
        let (xs, ys) = crate::vision::coordinate_maps(1, side, side, &device, p.dtype());
        let grid = Tensor::cat(
            vec![xs.reshape([positions, 1]), ys.reshape([positions, 1])],
            1,
        )
        .reshape([1, positions, 2])
        .expand([batch, positions, 2]);
        let at = p.matmul(grid).reshape([batch, 2]);
        Some(fusion.forward(Tensor::cat(vec![pooled, at], 1)))
    }
}

/// The side of the square grid of `positions` cells (the FiLM network's maps are square: its
/// input images are).
pub fn grid_side(positions: usize) -> usize {
    (positions as f64).sqrt().round() as usize
}

/// `[batch, C, h, w]` → `[batch, h·w, C]`, position `y·w + x`: the layout the head reads.
pub fn channels_last(map: Tensor<4>) -> Tensor<3> {
    map.flatten::<3>(2, 3).swap_dims(1, 2)
}

/// Cross-entropy between the softmax of `logits` `[batch, positions]` over the positions and
/// `target` `[batch, positions]`, each row a distribution over where the object is (rows
/// summing to 0 are left out), averaged over the rows that count; 0 when none does.
pub fn grounding_objective(logits: Tensor<2>, target: Tensor<2>) -> Tensor<1> {
    let [batch, _] = logits.dims();
    let counted = target.clone().sum_dim(1).greater_elem(0.0).float();
    let rows = counted.clone().sum().clamp_min(1.0);
    let per_row = -(activation::log_softmax(logits, 1) * target).sum_dim(1);
    (per_row * counted).reshape([batch]).sum() / rows
}

/// Where each object is on a `side` × `side` grid of the image: `boxes` `[batch, 4]` as
/// `(top, bottom, left, right)` fractions of the image's side → `[batch, side²]`, position
/// `y·side + x`, each cell the fraction of the box's area it holds (rows sum to 1; to 0 for a
/// box without area, which [`grounding_objective`] leaves out).
pub fn box_target(boxes: Tensor<2>, side: usize) -> Tensor<2> {
    let [batch, _] = boxes.dims();
    let device = boxes.device();
    let edges = |offset: f32| {
        let v: Vec<f32> = (0..side)
            .map(|i| (i as f32 + offset) / side as f32)
            .collect();
        Tensor::<1>::from_floats(v.as_slice(), &device).reshape([1, side])
    };
    let (starts, ends) = (edges(0.0), edges(1.0));
    let overlap = |lo: Tensor<2>, hi: Tensor<2>| {
        // [batch, 1] against [1, side]: the length of [lo, hi] ∩ [start, end].
        (hi.min_pair(ends.clone()) - lo.max_pair(starts.clone())).clamp_min(0.0)
    };
    let column = |k: usize| boxes.clone().narrow(1, k, 1);
    let rows = overlap(column(0), column(1)); // [batch, side]
    let cols = overlap(column(2), column(3));
    let cells = rows.reshape([batch, side, 1]) * cols.reshape([batch, 1, side]);
    let cells = cells.reshape([batch, side * side]);
    let area = cells.clone().sum_dim(1);
    let total = area.clone().clamp_min(1e-12);
    cells / total
}

/// For each row of `logits` `[batch, positions]`, whether its largest logit falls on a cell
/// the object covers (`target > 0`); `None` for a row whose target has no area.
pub fn pointing(logits: Tensor<2>, target: Tensor<2>) -> Vec<Option<bool>> {
    let best = logits.argmax(1); // [batch, 1]
    let at_best = target.clone().gather(1, best);
    let counted = target.sum_dim(1);
    let host = |t: Tensor<2>| {
        t.into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap_or_default()
    };
    host(at_best)
        .into_iter()
        .zip(host(counted))
        .map(|(at, total)| (total > 0.0).then_some(at > 0.0))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    #[test]
    fn objective_is_the_cross_entropy_of_the_softmax() {
        let device = Device::flex();
        // Row 0: logits (0, ln 3) → p = (1/4, 3/4); target (1/2, 1/2) → −½ ln ¼ − ½ ln ¾.
        // Row 1: target all zeros → left out.
        let logits = Tensor::<2>::from_data(
            TensorData::new(vec![0.0f32, 3f32.ln(), 5.0, -1.0], [2, 2]),
            &device,
        );
        let target = Tensor::<2>::from_data(
            TensorData::new(vec![0.5f32, 0.5, 0.0, 0.0], [2, 2]),
            &device,
        );
        let j = grounding_objective(logits, target).into_scalar::<f64>();
        let expected = -0.5 * (0.25f64.ln() + 0.75f64.ln());
        assert!((j - expected).abs() < 1e-6, "{j} against {expected}");
    }

    #[test]
    fn box_target_holds_each_cells_share_of_the_box() {
        let device = Device::flex();
        // Grid of 4: box rows [0.25, 0.5] (all of row 1), columns [0.125, 0.5]: half of
        // column 0's cell, all of column 1's → shares 1/3 and 2/3 in row 1. The second box has
        // no area.
        let boxes = Tensor::<2>::from_data(
            TensorData::new(vec![0.25f32, 0.5, 0.125, 0.5, 0.3, 0.3, 0.1, 0.9], [2, 4]),
            &device,
        );
        let t = box_target(boxes, 4).into_data();
        let t = t.as_slice::<f32>().expect("f32");
        let mut expected = vec![0.0f32; 32];
        expected[4] = 1.0 / 3.0;
        expected[5] = 2.0 / 3.0;
        for (i, (a, b)) in t.iter().zip(&expected).enumerate() {
            assert!((a - b).abs() < 1e-6, "cell {i}: {a} against {b}");
        }
        let logits = Tensor::<2>::from_data(
            TensorData::new(
                (0..32)
                    .map(|i| if i == 5 || i == 16 + 5 { 1.0f32 } else { 0.0 })
                    .collect::<Vec<_>>(),
                [2, 16],
            ),
            &device,
        );
        let target = Tensor::<2>::from_data(TensorData::new(expected, [2, 16]), &device);
        assert_eq!(pointing(logits, target.clone()), vec![Some(true), None]);
        // Pointing at cell 6 (outside the box) misses.
        let miss = Tensor::<2>::from_data(
            TensorData::new(
                (0..16)
                    .map(|i| if i == 6 { 1.0f32 } else { 0.0 })
                    .collect::<Vec<_>>(),
                [1, 16],
            ),
            &device,
        );
        assert_eq!(pointing(miss, target.narrow(0, 0, 1)), vec![Some(false)]);
    }

    /// With the fusion set to the identity, the fused token is its input: the map pooled by
    /// the softmax and the pointed coordinates, checked for a head that points at one cell and
    /// for one that points nowhere in particular.
    #[test]
    fn fused_token_pools_the_map_where_the_head_points() {
        let device = Device::flex();
        let mut head = GroundingHeadConfig::new(2, Vec::new(), true, 4).init(&device);
        let eye: Vec<f32> = (0..16)
            .map(|i| if i % 5 == 0 { 1.0 } else { 0.0 })
            .collect();
        head.fusion = Some(Linear {
            weight: burn::module::Param::from_tensor(Tensor::from_data(
                TensorData::new(eye, [4, 4]),
                &device,
            )),
            bias: Some(burn::module::Param::from_tensor(Tensor::zeros(
                [4],
                &device,
            ))),
        });
        // A 2 × 2 grid, channels (10·position, 1).
        let map = Tensor::<3>::from_data(
            TensorData::new(
                vec![0.0f32, 1.0, 10.0, 1.0, 20.0, 1.0, 30.0, 1.0],
                [1, 4, 2],
            ),
            &device,
        );
        let token = |logits: Vec<f32>| {
            let logits = Tensor::<2>::from_data(TensorData::new(logits, [1, 4]), &device);
            head.fused_token(map.clone(), logits)
                .expect("fused")
                .into_data()
                .try_to_vec::<f32>()
                .expect("f32")
        };
        // Pointing at position 2 (y = 1, x = 0): its channels, x = −1, y = +1.
        let at = token(vec![-50.0, -50.0, 50.0, -50.0]);
        for (a, b) in at.iter().zip([20.0, 1.0, -1.0, 1.0]) {
            assert!((a - b).abs() < 1e-4, "{at:?}");
        }
        // Uniform: the mean of the map, the grid's centre.
        let mean = token(vec![0.0; 4]);
        for (a, b) in mean.iter().zip([15.0, 1.0, 0.0, 0.0]) {
            assert!((a - b).abs() < 1e-5, "{mean:?}");
        }
    }

    #[test]
    fn channels_last_puts_position_y_w_plus_x_first() {
        let device = Device::flex();
        // [1, 2, 2, 3]: channel c, row y, column x holds 100c + 10y + x.
        let values: Vec<f32> = (0..2)
            .flat_map(|c| {
                (0..2).flat_map(move |y| (0..3).map(move |x| (100 * c + 10 * y + x) as f32))
            })
            .collect();
        let map = Tensor::<4>::from_data(TensorData::new(values, [1, 2, 2, 3]), &device);
        let last = channels_last(map).into_data();
        let last = last.as_slice::<f32>().expect("f32");
        // Position y = 1, x = 2 (index 5), channel 1.
        assert_eq!(last[5 * 2 + 1], 112.0);
        assert_eq!(last[2 * 2], 2.0);
    }
}
