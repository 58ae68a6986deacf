//! EfficientNet-B0 (the `lelan_col` history encoder) for inference on a CPU device, with its
//! weights prepared once, in the frame of `prepared.rs`: activations on the host channels
//! last, all frames of a call stacked as the rows of one matrix product per dense 1×1 or
//! stem convolution, and the rest as host loops that run over the channels of one position
//! (so they vectorise): the depthwise convolutions, GroupNorm with swish fused into its
//! normalising pass, squeeze-excitation (pooled mean, two small linear maps, gate multiplied
//! in place) and the skip add. The passes run under `vectorised` (AVX-512 or AVX2 chosen at
//! run time, not the SSE2 our code is built for), GroupNorm's statistics summed per channel
//! so that they vectorise too (docs/speed.md has the figures). Inference only.

use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor, TensorData};
use pulp::{Simd, WithSimd};
use rayon::prelude::*;

use lelan_model::vision::{ConvNorm, EfficientNet, MbConv};

use crate::CpuError;
use crate::prepared::film::{
    Affine, Pass, PreparedConv, PreparedNorm, ROWS_PER_TASK, Scratch, StageTimes, bias_or_zeros,
    host, padding, values, values_mut, vectorised,
};

/// What follows a GroupNorm.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Activation {
    Identity,
    Swish,
}

/// `e^x` in plain f32 arithmetic, so that loops over it vectorise (`f32::exp` is a libm
/// call): Cody–Waite range reduction `x = n·ln 2 + r`, |r| ≤ ln 2 / 2, Cephes' degree-6
/// polynomial for `e^r`, and `2^n` built in the exponent bits. Within 2 ulp of `f32::exp` on
/// [−87, 88] (tested); clamped outside, where `e^x` leaves the normal range; NaN stays NaN.
/// No step converts
/// a float to an integer with `as` (a saturating cast, with a NaN check per lane that keeps
/// the loop scalar): `n` is read from the bits of the rounded sum instead.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest by adding 1.5·2²³ (no libm call, unlike `round`): the sum's low
    // mantissa bits then hold n + 2²², whatever the sign of n.
    const ROUND: f32 = 12_582_912.0;
    // `clamp` keeps NaN (both comparisons fail), and so the result is NaN.
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * LOG2E + ROUND;
    let n = shifted - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_1e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let e_r = p * r * r + r + 1.0;
    // n + 127 in the exponent field: the bits of `shifted` are ROUND's bits plus n.
    let two_n = (shifted.to_bits().wrapping_sub(ROUND.to_bits()) as i32 + 127) << 23;
    e_r * f32::from_bits(two_n as u32)
}

#[inline(always)]
fn swish(v: f32) -> f32 {
    v / (1.0 + exp(-v))
}

#[inline(always)]
fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + exp(-v))
}

#[derive(Debug, Clone)]
struct PreparedConvNorm {
    conv: PreparedConv,
    norm: PreparedNorm,
}

/// A depthwise convolution: weights `[k², C]` (tap-major, so a tap's weights run along the
/// channels of a position).
#[derive(Debug, Clone)]
struct Depthwise {
    weight: Vec<f32>,
    channels: usize,
    kernel: usize,
    stride: usize,
    padding: [usize; 2],
    norm: PreparedNorm,
}

/// A 1×1 conv with bias as a host matrix `[c_in, c_out]` (squeeze-excitation's two maps).
#[derive(Debug, Clone)]
struct Dense {
    weight: Vec<f32>,
    bias: Vec<f32>,
    c_out: usize,
}

#[derive(Debug, Clone)]
struct PreparedMbConv {
    expand: Option<PreparedConvNorm>,
    depthwise: Depthwise,
    se_reduce: Dense,
    se_expand: Dense,
    project: PreparedConvNorm,
    skip: bool,
}

/// [`EfficientNet`] with its weights prepared for [`PreparedEfficientNet::forward`].
#[derive(Debug)]
pub struct PreparedEfficientNet {
    stem: PreparedConvNorm,
    blocks: Vec<PreparedMbConv>,
    head: PreparedConvNorm,
    device: Device,
    scratch: Scratch,
}

impl PreparedConvNorm {
    fn new(block: &ConvNorm) -> Result<Self, String> {
        let conv = PreparedConv::build(&block.conv)?;
        // The 1×1 convs take the thin product where their maps have few positions.
        let conv = match block.conv.kernel_size {
            [1, 1] => conv.with_thin_product()?,
            _ => conv,
        };
        Ok(Self {
            conv,
            norm: PreparedNorm::new(&block.norm)?,
        })
    }

    /// `frames` channel-major images `[frames, c_in, h, w]` → conv → GroupNorm per frame →
    /// activation, channels last.
    fn forward_channel_major(
        &self,
        x: &[f32],
        hw: [usize; 2],
        frames: usize,
        act: Activation,
        pass: &mut Pass,
    ) -> (TensorData, [usize; 2]) {
        let (y, hw) = self.conv.forward_channel_major(x, hw, frames, pass);
        (self.norm_frames(y, frames, act, pass), hw)
    }

    /// A 1×1 conv on `x` `[frames·n, c_in]` (its own row matrix, moved in and handed back
    /// unchanged; the thin product where one frame has few positions), then GroupNorm per
    /// frame and `act`.
    fn forward_1x1(
        &self,
        x: TensorData,
        frames: usize,
        act: Activation,
        pass: &mut Pass,
    ) -> (TensorData, TensorData) {
        let n = x.num_elements() / self.conv.c_in();
        let (y, x) = self.conv.multiply_frames(x, n, frames);
        pass.matmul();
        (self.norm_frames(y, frames, act, pass), x)
    }

    fn norm_frames(
        &self,
        mut y: TensorData,
        frames: usize,
        act: Activation,
        pass: &mut Pass,
    ) -> TensorData {
        let per_frame = values(&y).len() / frames;
        for frame in values_mut(&mut y).chunks_mut(per_frame) {
            group_norm(frame, self.conv.bias(), &self.norm, act);
        }
        pass.fused();
        y
    }
}

/// In place on one frame `[n, C]`: `+ bias`, GroupNorm, activation.
fn group_norm(y: &mut [f32], bias: &[f32], norm: &PreparedNorm, act: Activation) {
    let c = bias.len();
    let (mean, scale) = norm.add_bias_and_stats_by_channel(y, bias);
    let beta = norm.beta();
    let (mean, scale) = (mean.as_slice(), scale.as_slice());
    y.par_chunks_mut(ROWS_PER_TASK * c)
        .for_each(|rows| match act {
            Activation::Identity => vectorised(Affine {
                rows,
                mean,
                scale,
                beta,
            }),
            Activation::Swish => vectorised(AffineSwish {
                rows,
                mean,
                scale,
                beta,
            }),
        });
}

/// On rows `[r, C]` in place: `swish((v − mean)·scale + beta)` per channel ([`Affine`] and
/// then swish, in one pass).
struct AffineSwish<'a> {
    rows: &'a mut [f32],
    mean: &'a [f32],
    scale: &'a [f32],
    beta: &'a [f32],
}

impl WithSimd for AffineSwish<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        for row in self.rows.chunks_mut(self.mean.len()) {
            for (((v, m), a), b) in row.iter_mut().zip(self.mean).zip(self.scale).zip(self.beta) {
                *v = swish((*v - m) * a + b);
            }
        }
    }
}

impl Depthwise {
    fn new(block: &ConvNorm) -> Result<Self, String> {
        let conv = &block.conv;
        let [c, one, k, kw] = conv.weight.val().dims();
        if one != 1 || conv.groups != c || k != kw || conv.stride[0] != conv.stride[1] {
            return Err(format!(
                "depthwise conv [{c}, {one}, {k}, {kw}] with {} groups, stride {:?}",
                conv.groups, conv.stride
            ));
        }
        let w = host(conv.weight.val().reshape([c, k * k]))?;
        let weight = (0..k * k * c).map(|i| w[(i % c) * k * k + i / c]).collect();
        Ok(Self {
            weight,
            channels: c,
            kernel: k,
            stride: conv.stride[0],
            padding: padding(conv)?,
            norm: PreparedNorm::new(&block.norm)?,
        })
    }

    fn output_side(&self, side: usize) -> usize {
        (side + self.padding[0] + self.padding[1] - self.kernel) / self.stride + 1
    }

    /// One frame `[h·w, C]` → `out` `[h_o·w_o, C]` (zeros on entry), then GroupNorm and
    /// swish.
    fn forward_into(&self, x: &[f32], [h, w]: [usize; 2], out: &mut [f32], zeros: &[f32]) {
        let wo = self.output_side(w);
        let c = self.channels;
        out.par_chunks_mut(wo * c)
            .enumerate()
            .for_each(|(oy, out_row)| {
                vectorised(DepthwiseRow {
                    conv: self,
                    x,
                    hw: [h, w],
                    oy,
                    out_row,
                })
            });
        group_norm(out, zeros, &self.norm, Activation::Swish);
    }
}

/// Output row `oy` of a [`Depthwise`] convolution of one frame `x` `[h·w, C]`.
struct DepthwiseRow<'a> {
    conv: &'a Depthwise,
    x: &'a [f32],
    hw: [usize; 2],
    oy: usize,
    out_row: &'a mut [f32],
}

impl WithSimd for DepthwiseRow<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let Self {
            conv,
            x,
            hw: [h, w],
            oy,
            out_row,
        } = self;
        let (c, k, s, p) = (conv.channels, conv.kernel, conv.stride, conv.padding[0]);
        // (input offset, weight offset) of each tap inside the image, in (i, j) order.
        let mut taps = Vec::with_capacity(k * k);
        for (ox, out) in out_row.chunks_mut(c).enumerate() {
            taps.clear();
            for i in 0..k {
                let yy = oy * s + i;
                if yy < p || yy - p >= h {
                    continue;
                }
                for j in 0..k {
                    let xx = ox * s + j;
                    if xx >= p && xx - p < w {
                        taps.push((((yy - p) * w + xx - p) * c, (i * k + j) * c));
                    }
                }
            }
            depthwise_position(x, &conv.weight, &taps, out);
        }
    }
}

/// One output position of a depthwise convolution: `out[ch] = Σ_taps x[src + ch]·w[tap + ch]`,
/// the taps summed in their order, in register blocks of 64 channels (four AVX-512 registers,
/// so four independent chains of adds, not one), then of 16, then the rest; each output is
/// written once, not once per tap.
#[inline(always)]
fn depthwise_position(x: &[f32], weight: &[f32], taps: &[(usize, usize)], out: &mut [f32]) {
    let c0 = depthwise_blocks::<64>(x, weight, taps, out, 0);
    let c0 = depthwise_blocks::<16>(x, weight, taps, out, c0);
    let rest = &mut out[c0..];
    let n = rest.len();
    rest.fill(0.0);
    for &(src, tap) in taps {
        for ((o, v), t) in rest
            .iter_mut()
            .zip(&x[src + c0..][..n])
            .zip(&weight[tap + c0..][..n])
        {
            *o += v * t;
        }
    }
}

/// [`depthwise_position`] on the whole blocks of `L` channels from channel `c0`; returns the
/// channel after the last block.
#[inline(always)]
fn depthwise_blocks<const L: usize>(
    x: &[f32],
    weight: &[f32],
    taps: &[(usize, usize)],
    out: &mut [f32],
    mut c0: usize,
) -> usize {
    for block in out[c0..].chunks_exact_mut(L) {
        let mut acc = [0.0f32; L];
        for &(src, tap) in taps {
            let v = &x[src + c0..][..L];
            let t = &weight[tap + c0..][..L];
            for l in 0..L {
                acc[l] += v[l] * t[l];
            }
        }
        block.copy_from_slice(&acc);
        c0 += L;
    }
    c0
}

impl Dense {
    fn new(conv: &Conv2d) -> Result<Self, String> {
        let [c_out, c_in, _, _] = conv.weight.val().dims();
        let w = host(conv.weight.val().reshape([c_out, c_in]))?;
        Ok(Self {
            weight: (0..c_in * c_out)
                .map(|i| w[(i % c_out) * c_in + i / c_out])
                .collect(),
            bias: bias_or_zeros(conv)?,
            c_out,
        })
    }

    /// `x [c_in]` → `bias + x·W` (a vector update across the outputs per input).
    fn forward(&self, x: &[f32]) -> Vec<f32> {
        vectorised(DenseForward { dense: self, x })
    }
}

/// [`Dense::forward`]'s loop.
struct DenseForward<'a> {
    dense: &'a Dense,
    x: &'a [f32],
}

impl WithSimd for DenseForward<'_> {
    type Output = Vec<f32>;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> Vec<f32> {
        let mut y = self.dense.bias.clone();
        for (v, row) in self
            .x
            .iter()
            .zip(self.dense.weight.chunks(self.dense.c_out))
        {
            for (o, w) in y.iter_mut().zip(row) {
                *o += v * w;
            }
        }
        y
    }
}

/// Per channel, the mean over the positions of one frame `[n, C]` (in f64).
fn channel_means(x: &[f32], c: usize) -> Vec<f32> {
    vectorised(ChannelMeans { x, c })
}

/// [`channel_means`]' loop.
struct ChannelMeans<'a> {
    x: &'a [f32],
    c: usize,
}

impl WithSimd for ChannelMeans<'_> {
    type Output = Vec<f32>;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> Vec<f32> {
        let mut sums = vec![0.0f64; self.c];
        for row in self.x.chunks(self.c) {
            for (s, v) in sums.iter_mut().zip(row) {
                *s += *v as f64;
            }
        }
        let n = (self.x.len() / self.c) as f64;
        sums.into_iter().map(|s| (s / n) as f32).collect()
    }
}

/// Rows `[r, C]` multiplied in place by a per-channel gate.
struct Gate<'a> {
    rows: &'a mut [f32],
    gate: &'a [f32],
}

impl WithSimd for Gate<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        for row in self.rows.chunks_mut(self.gate.len()) {
            for (v, g) in row.iter_mut().zip(self.gate) {
                *v *= g;
            }
        }
    }
}

impl PreparedMbConv {
    fn new(block: &MbConv) -> Result<Self, String> {
        Ok(Self {
            expand: block
                .expand
                .as_ref()
                .map(PreparedConvNorm::new)
                .transpose()?,
            depthwise: Depthwise::new(&block.depthwise)?,
            se_reduce: Dense::new(&block.se_reduce)?,
            se_expand: Dense::new(&block.se_expand)?,
            project: PreparedConvNorm::new(&block.project)?,
            skip: block.skip,
        })
    }

    /// `frames` maps `[frames·h·w, C_in]` → `[frames·h_o·w_o, C_out]`.
    fn forward(
        &self,
        input: TensorData,
        [h, w]: [usize; 2],
        frames: usize,
        pass: &mut Pass,
    ) -> (TensorData, [usize; 2]) {
        let (expanded, input) = match &self.expand {
            Some(e) => {
                let (y, x) = e.forward_1x1(input, frames, Activation::Swish, pass);
                (y, Some(x))
            }
            None => (input, None),
        };
        let d = &self.depthwise;
        let c = d.channels;
        let (ho, wo) = (d.output_side(h), d.output_side(w));
        let zeros = vec![0.0f32; c];
        let mut gated = vec![0.0f32; frames * ho * wo * c];
        let x = values(&expanded);
        for (frame, out) in x
            .chunks(x.len() / frames)
            .zip(gated.chunks_mut(ho * wo * c))
        {
            d.forward_into(frame, [h, w], out, &zeros);
            // Squeeze-excitation: the pooled mean through reduce → swish → expand → sigmoid.
            let squeezed = channel_means(out, c);
            let hidden: Vec<f32> = self
                .se_reduce
                .forward(&squeezed)
                .into_iter()
                .map(swish)
                .collect();
            let gate: Vec<f32> = self
                .se_expand
                .forward(&hidden)
                .into_iter()
                .map(sigmoid)
                .collect();
            out.par_chunks_mut(ROWS_PER_TASK * c)
                .for_each(|rows| vectorised(Gate { rows, gate: &gate }));
        }
        pass.fused();
        // Without an expansion the block's input is the depthwise conv's input.
        let input = input.unwrap_or(expanded);
        let n = gated.len();
        let (mut y, _) = self.project.forward_1x1(
            TensorData::new(gated, [n]),
            frames,
            Activation::Identity,
            pass,
        );
        if self.skip {
            for (v, i) in values_mut(&mut y).iter_mut().zip(values(&input)) {
                *v += i;
            }
            pass.fused();
        }
        (y, [ho, wo])
    }
}

/// Prepares an [`EfficientNet`] for inference on a CPU device (module docs).
pub trait PrepareEfficientNet {
    /// This encoder with its weights prepared for fast inference on a CPU device; errors name
    /// a layer that cannot be prepared.
    fn prepare(&self) -> Result<PreparedEfficientNet, CpuError>;
}

impl PrepareEfficientNet for EfficientNet {
    fn prepare(&self) -> Result<PreparedEfficientNet, CpuError> {
        Ok(PreparedEfficientNet {
            stem: PreparedConvNorm::new(&self.stem)?,
            blocks: self
                .blocks
                .iter()
                .map(PreparedMbConv::new)
                .collect::<Result<_, _>>()?,
            head: PreparedConvNorm::new(&self.head)?,
            device: self.stem.conv.weight.val().device(),
            scratch: Scratch::default(),
        })
    }
}

impl PreparedEfficientNet {
    /// As [`EfficientNet::forward`]: `[frames, 3, H, W]` → `[frames, head_channels]`.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<2> {
        self.forward_profiled(images).0
    }

    /// [`PreparedEfficientNet::forward`], and where its time went.
    pub fn forward_profiled(&self, images: Tensor<4>) -> (Tensor<2>, StageTimes) {
        let [frames, channels, h, w] = images.dims();
        assert_eq!(
            channels, 3,
            "EfficientNet takes RGB images, got {channels} channels"
        );
        let pixels = images.into_data();
        let pixels = values(&pixels);
        rayon::scope(|_| {
            let mut pass = Pass::new(&self.scratch);
            let stem = self.stem.forward_channel_major(
                pixels,
                [h, w],
                frames,
                Activation::Swish,
                &mut pass,
            );
            let (x, _) = self.blocks.iter().fold(stem, |(x, hw), block| {
                block.forward(x, hw, frames, &mut pass)
            });
            let (x, _) = self
                .head
                .forward_1x1(x, frames, Activation::Swish, &mut pass);
            let x = values(&x);
            let per_frame = x.len() / frames.max(1);
            let c = self.head.norm.channels();
            let pooled: Vec<f32> = x
                .chunks(per_frame)
                .flat_map(|frame| channel_means(frame, c))
                .collect();
            pass.fused();
            let features = Tensor::from_data(TensorData::new(pooled, [frames, c]), &self.device);
            (features, pass.times())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::prepared::film::tests::randomise_affine;
    use burn::tensor::Distribution;
    use lelan_model::vision::EfficientNetConfig;

    #[test]
    fn fast_exp_is_within_two_ulp_of_libm() {
        let mut worst = 0u32;
        for i in 0..=1_750_000 {
            let x = -87.0 + i as f32 * 1e-4;
            let (ours, libm) = (exp(x), x.exp());
            worst = worst.max(ours.to_bits().abs_diff(libm.to_bits()));
        }
        assert!(worst <= 2, "worst difference {worst} ulp");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-200.0) > 0.0 && exp(200.0).is_finite());
        assert!(exp(f32::NAN).is_nan() && swish(f32::NAN).is_nan() && sigmoid(f32::NAN).is_nan());
    }

    #[test]
    fn simd_dispatched_swish_normalise_gives_the_bits_of_the_plain_loop() {
        let (c, n) = (40, 70);
        let x: Vec<f32> = (0..n * c).map(|i| (i as f32 * 0.37).sin() * 9.0).collect();
        let [mean, scale, beta]: [Vec<f32>; 3] =
            [0.7f32, 1.3, 2.9].map(|f| (0..c).map(|ch| (ch as f32 * f).sin()).collect());
        let mut ours = x.clone();
        vectorised(AffineSwish {
            rows: &mut ours,
            mean: &mean,
            scale: &scale,
            beta: &beta,
        });
        for (i, v) in x.iter().enumerate() {
            let ch = i % c;
            let want = swish((v - mean[ch]) * scale[ch] + beta[ch]);
            assert_eq!(ours[i].to_bits(), want.to_bits(), "value {i}");
        }
    }

    #[test]
    fn depthwise_position_sums_each_channel_over_its_taps_in_order() {
        // 101 channels: a register block of 64, two of 16 and a remainder of 5.
        let c = 101;
        let x: Vec<f32> = (0..4 * c).map(|i| (i as f32 * 0.37).sin()).collect();
        let weight: Vec<f32> = (0..3 * c).map(|i| (i as f32 * 0.11).cos()).collect();
        let taps = [(2 * c, 0), (0, 2 * c), (3 * c, c)];
        let mut out = vec![f32::NAN; c];
        depthwise_position(&x, &weight, &taps, &mut out);
        for (ch, o) in out.iter().enumerate() {
            // The taps in their order from zero, as the module's convolution sums them here.
            let mut want = 0.0f32;
            for &(src, tap) in &taps {
                want += x[src + ch] * weight[tap + ch];
            }
            assert_eq!(o.to_bits(), want.to_bits(), "channel {ch}");
        }
    }

    #[test]
    fn prepared_efficientnet_equals_the_module_for_several_frames() {
        let device = Device::flex();
        let mut network = EfficientNetConfig::tiny().init(&device);
        // Non-trivial GroupNorm affines everywhere, so the fused passes' γ and β are checked.
        randomise_affine(&mut network.stem.norm);
        randomise_affine(&mut network.head.norm);
        for block in &mut network.blocks {
            if let Some(e) = &mut block.expand {
                randomise_affine(&mut e.norm);
            }
            randomise_affine(&mut block.depthwise.norm);
            randomise_affine(&mut block.project.norm);
        }
        let prepared = network.prepare().expect("prepares");
        // 3 frames at 64×64 (the nominal side), then 2 at 40×40 (padding computed for 64).
        for [frames, side] in [[3, 64], [2, 40]] {
            let images = Tensor::<4>::random(
                [frames, 3, side, side],
                Distribution::Normal(0.0, 1.0),
                &device,
            );
            let stock = host(network.forward(images.clone()).flatten::<1>(0, 1)).expect("f32");
            let ours = prepared.forward(images);
            assert_eq!(ours.dims(), [frames, 128]);
            let ours = host(ours.flatten::<1>(0, 1)).expect("f32");
            let (mut d, mut t) = (0.0f64, 0.0f64);
            for (a, b) in ours.iter().zip(&stock) {
                d += (*a as f64 - *b as f64).powi(2);
                t += (*b as f64).powi(2);
            }
            let e = (d / t).sqrt();
            assert!(e < 1e-5, "{frames} frames at {side}²: relative error {e:e}");
        }
    }
}
