//! Floating-point operation counts of one forward pass, per stage, from the config alone, for
//! benchmarks that report achieved GFLOP/s. A multiply-add counts as 2 FLOPs; normalisations,
//! activations and additions are not counted (they are < 1 % of the total).

use crate::config::LelanConfig;

/// FLOPs of one sample's forward pass, by stage.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageFlops {
    /// FiLM generator Linear.
    pub film_generator: f64,
    /// FiLM stride-2 stem convs.
    pub film_stem: f64,
    /// FiLM residual blocks.
    pub film_residual: f64,
    /// FiLM deep convs and the token projection.
    pub film_deep: f64,
    /// EfficientNet history branch (all frames) and its projection.
    pub history: f64,
    /// Transformer encoder.
    pub transformer: f64,
    /// Velocity head.
    pub head: f64,
}

impl StageFlops {
    /// Sum over stages.
    pub fn total(&self) -> f64 {
        self.film_generator
            + self.film_stem
            + self.film_residual
            + self.film_deep
            + self.history
            + self.transformer
            + self.head
    }
}

fn conv(c_in: usize, c_out: usize, k: usize, groups: usize, side_out: usize) -> f64 {
    2.0 * (c_out * (c_in / groups) * k * k * side_out * side_out) as f64
}

fn linear(i: usize, o: usize) -> f64 {
    2.0 * (i * o) as f64
}

/// Output side of a stride-2 stem conv of kernel `k` ("same" padding `k / 2`) over `side`.
fn stem_side(side: usize, k: usize) -> usize {
    (side + 2 * (k / 2) - k) / 2 + 1
}

/// Side of the FiLM network's maps after its stride-2 stem, where the residual blocks run.
pub fn residual_side(config: &LelanConfig) -> usize {
    config
        .film
        .stem_kernels
        .iter()
        .fold(config.image_size_px, |side, &k| stem_side(side, k))
}

/// FLOPs per sample of one training step: each layer's forward, its weight gradient (the same
/// products) and its input gradient (the same again), less the input gradients of the
/// convolutions that read images, which nothing needs. Normalisations, activations and the
/// optimiser are not counted.
pub fn training_step_flops(config: &LelanConfig) -> f64 {
    let f = &config.film;
    let mut images = f.stem_kernels.first().map_or(0.0, |&k| {
        conv(3, f.channels, k, 1, stem_side(config.image_size_px, k))
    });
    if let Some(h) = &config.history {
        // EfficientNet's 3×3 stride-2 stem, once per frame.
        let side = h.image_size_px.div_ceil(2);
        images += (h.context_frames + 1) as f64 * conv(3, h.encoder.stem_channels, 3, 1, side);
    }
    3.0 * forward_flops(config).total() - images
}

/// FLOPs per sample of `config`'s forward pass.
pub fn forward_flops(config: &LelanConfig) -> StageFlops {
    let f = &config.film;
    let c = f.channels;
    let mut s = StageFlops {
        film_generator: linear(config.text_dim, f.num_residual_blocks * 2 * c),
        ..Default::default()
    };
    let mut side = config.image_size_px;
    let mut c_in = 3;
    for &k in &f.stem_kernels {
        side = stem_side(side, k);
        s.film_stem += conv(c_in, c, k, 1, side);
        c_in = c;
    }
    s.film_residual =
        f.num_residual_blocks as f64 * (conv(c + 2, c, 1, 1, side) + conv(c, c, 3, 1, side));
    for &c_out in &f.deep_channels {
        side = (side + 2 - 3) / 2 + 1;
        s.film_deep += conv(c_in, c_out, 3, 1, side);
        c_in = c_out;
    }
    s.film_deep += linear(c_in * side * side, config.d_model);
    if let Some(h) = &config.history {
        let e = &h.encoder;
        let mut side = h.image_size_px.div_ceil(2);
        let mut per_frame = conv(3, e.stem_channels, 3, 1, side);
        for b in &e.blocks {
            let x = b.expanded();
            if b.expand_ratio != 1 {
                per_frame += conv(b.channels_in, x, 1, 1, side);
            }
            side = side.div_ceil(b.stride);
            per_frame += conv(x, x, b.kernel, x, side)
                + 2.0 * linear(x, b.squeeze())
                + conv(x, b.channels_out, 1, 1, side);
        }
        let last = e.blocks.last().map_or(e.stem_channels, |b| b.channels_out);
        per_frame +=
            conv(last, e.head_channels, 1, 1, side) + linear(e.head_channels, config.d_model);
        s.history = per_frame * (h.context_frames + 1) as f64;
    }
    let (d, t) = (config.d_model, config.num_tokens());
    let per_layer = t as f64
        * (linear(d, 3 * d) + linear(d, d) + linear(d, config.d_ff) + linear(config.d_ff, d))
        + 2.0 * 2.0 * (t * t * d) as f64;
    s.transformer = per_layer * config.num_layers as f64;
    let mut widths = vec![d];
    widths.extend(&config.head_hidden);
    widths.push(2 * config.horizon);
    s.head = widths.windows(2).map(|w| linear(w[0], w[1])).sum();
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn film_conv_stack_matches_the_hand_count() {
        // burn-cpu-speed.md: the FiLM conv stack + Linear is 1.9576 GMAC = 3.915 GFLOP.
        let s = forward_flops(&LelanConfig::official());
        let stack = s.film_stem + s.film_residual + s.film_deep;
        assert!((stack / 1e9 - 3.915).abs() < 0.001, "{stack}");
        // Stage split of the same document: 1.397 / 2.058 / 0.460 GFLOP.
        assert!((s.film_stem / 1e9 - 1.397).abs() < 0.001);
        assert!((s.film_residual / 1e9 - 2.058).abs() < 0.001);
        assert!((s.film_deep / 1e9 - 0.460).abs() < 0.001);
    }

    #[test]
    fn a_training_step_is_three_forwards_less_the_image_convs_input_gradients() {
        // official(): the 5×5 stride-2 stem conv 3 → 128 at 112², 2·128·75·112² FLOPs.
        let official = LelanConfig::official();
        let first = 2.0 * (128 * 75 * 112 * 112) as f64;
        assert_eq!(first, 240_844_800.0);
        let forward = forward_flops(&official).total();
        assert_eq!(training_step_flops(&official), 3.0 * forward - first);
        // official_col(): also EfficientNet-B0's 3×3 stride-2 stem 3 → 32 at 48², two frames.
        let col = LelanConfig::official_col();
        let stems = first + 2.0 * 2.0 * (32 * 27 * 48 * 48) as f64;
        let forward = forward_flops(&col).total();
        assert_eq!(training_step_flops(&col), 3.0 * forward - stems);
        // The residual blocks of official() run at 28² (224 → 112 → 56 → 28), tiny()'s at 12².
        assert_eq!(residual_side(&official), 28);
        assert_eq!(residual_side(&LelanConfig::tiny()), 12);
    }
}
