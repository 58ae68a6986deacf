//! The FiLM network's forward and backward on the host, for training on a CPU device.
//!
//! burn 0.22's autodiff runs a convolution's backward as flex's conv and transposed conv,
//! which re-lay out the weight, run one small product per sample and scatter the result: for
//! `official()` at batch 16 its convolutions took 3.3 s of a 4.9-s step, 40 GFLOP/s where the
//! gemm underneath reaches 200 (`lelan bench --train`; docs/speed.md). Here the network's
//! forward keeps, channels last on the host (`[batch·h·w, C]`), what its backward needs, and
//! every convolution is three products over the whole batch through burn's matmul (the
//! residual 3×3 convolutions' two gradients excepted, below):
//!
//! * forward `Y = rows · Wᵀ`, `rows` `[n, c_in·k²]` built as in [`crate::prepared::film::im2row`] (taps in
//!   PyTorch's `(c, i, j)` order, so `W` is the OIHW weight read as `[c_out, c_in·k²]`, a view);
//! * weight gradient `dW = dYᵀ · rows`, `[c_out, c_in·k²]`, which is OIHW again;
//! * input gradient: `d_rows = dY · W` in chunks of samples (W's columns taps first where
//!   `d_rows` is the larger, so each tap's channels are contiguous), folded back
//!   onto the input by the adjoint of the row building ([`row2im_into`]: each input position
//!   gathers the taps that read it, so the parallel tasks write disjoint rows).
//!
//! The residual blocks' 3×3 convolutions, whose input (the identity map) the tape keeps
//! anyway, drop their row matrix after the forward product and run both gradients by
//! Winograd's F(2×2, 3×3) algebra backwards ([`winograd::conv3x3_backward`]): 2.25× fewer
//! multiply-adds than the two row-matrix products, and no row matrix held from the forward
//! to the backward. For `official()` at batch 16 that is 8 × 58 MB less kept; on a Zen 4
//! EPYC, in four pairs of old and new binary run in turn, the step went 1826 → 1710,
//! 1820 → 1588, 1870 → 1685 and 1793 → 1629 ms (1.07–1.15×; docs/speed.md). The forward
//! keeps its row-matrix product, so the parity fixtures see the same forward as before.
//!
//! Bias, ReLU, GroupNorm, the FiLM scale and shift and the residual add run as host loops,
//! forward and backward, their sums in f32 within a row and f64 across rows; the forward
//! rounds as the prepared inference path does, so it meets the official parity fixtures as
//! that path does. GroupNorm's backward, which a profile showed as the largest of those loops
//! and scalar, runs under `vectorised` (AVX-512 or AVX2 chosen at run time) with the same
//! operations in the same order per value. The generator stays outside: its output (the FiLM parameters) comes in as
//! values and its gradient goes out as a tensor, which the caller back-propagates through the
//! generator and the text tower ([`crate::CpuPolicy::forward_taped`]). The gradients equal
//! the modules' autodiff within 1e-5 (tests, including batch 3 and odd non-square maps) where
//! both forwards take the same side of every ReLU; an input within their rounding of 0 (about
//! one draw in 40 of the test's) may not, and moves that input's gradient to the other branch.
//! The modules are unchanged; a GPU device trains through them.

use std::sync::Arc;

use burn::module::{Param, ParamId};
use burn::nn::conv::Conv2d;
use burn::tensor::{DType, Device, Tensor, TensorData};
use pulp::{Simd, WithSimd};
use rayon::prelude::*;

use crate::CpuError;
use crate::kernels::winograd;
use crate::prepared::film::{
    ROWS_PER_TASK, Scratch, add_bias_and_group_sums, add_group_squared_deviations, bias_or_zeros,
    channels_last, host, im2row_into, padding, vectorised,
};
use lelan_model::vision::ConvReluNorm;
use lelan_model::vision::GroupNorm;
use lelan_model::vision::{FilmNetwork, FilmResidualBlock, coordinate_maps};

/// f32 values on the host held in a `TensorData`, so they move to and from flex tensors without
/// a copy (`TensorData::into_vec` copies: flex's allocations are more aligned than a `Vec`'s).
#[derive(Debug)]
struct Buf(TensorData);

impl From<Vec<f32>> for Buf {
    fn from(v: Vec<f32>) -> Self {
        let n = v.len();
        Self(TensorData::new(v, [n]))
    }
}

impl Buf {
    fn of<const D: usize>(t: Tensor<D>) -> Result<Self, String> {
        let data = t.into_data();
        if data.dtype() != DType::F32 {
            return Err(format!("the host path runs in f32, got {:?}", data.dtype()));
        }
        Ok(Self(data))
    }

    fn zeros(n: usize) -> Self {
        vec![0.0f32; n].into()
    }
}

impl std::ops::Deref for Buf {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        self.0.as_slice::<f32>().expect("host buffers are f32")
    }
}

impl std::ops::DerefMut for Buf {
    fn deref_mut(&mut self) -> &mut [f32] {
        self.0.as_mut_slice::<f32>().expect("host buffers are f32")
    }
}

/// A batch of maps, channels last: `data` is `[batch·h·w, c]`.
#[derive(Debug)]
struct Maps {
    data: Buf,
    batch: usize,
    h: usize,
    w: usize,
    c: usize,
}

/// A convolution on one input size.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    c_in: usize,
    c_out: usize,
    k: usize,
    s: usize,
    p: [usize; 2],
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
}

impl Geometry {
    fn of(conv: &Conv2d, x: &Maps) -> Result<Self, String> {
        let [c_out, c_in, kh, kw] = conv.weight.val().dims();
        let p = padding(conv)?;
        if kh != kw
            || conv.stride[0] != conv.stride[1]
            || conv.dilation != [1, 1]
            || conv.groups != 1
        {
            return Err(format!(
                "conv {kh}×{kw}, stride {:?}, dilation {:?}, groups {}: the host path takes square dense undilated convolutions",
                conv.stride, conv.dilation, conv.groups
            ));
        }
        if c_in != x.c {
            return Err(format!("conv over {c_in} channels got {} channels", x.c));
        }
        let (k, s) = (kh, conv.stride[0]);
        let side = |d: usize| -> Result<usize, String> {
            if d + p[0] + p[1] < k {
                return Err(format!(
                    "{}×{} map smaller than the {k}×{k} kernel",
                    x.h, x.w
                ));
            }
            Ok((d + p[0] + p[1] - k) / s + 1)
        };
        Ok(Self {
            c_in,
            c_out,
            k,
            s,
            p,
            h: x.h,
            w: x.w,
            ho: side(x.h)?,
            wo: side(x.w)?,
        })
    }

    fn width(&self) -> usize {
        self.c_in * self.k * self.k
    }

    /// Whether the backward may run by F(2×2, 3×3): 3×3, stride 1, the same padding on every
    /// side.
    fn winograd(&self) -> bool {
        self.k == 3 && self.s == 1 && self.p[0] == self.p[1]
    }
}

/// What a convolution's backward needs: its geometry and row matrix, or for a 3×3 stride-1
/// convolution whose caller keeps its input, nothing more (its backward runs by Winograd's
/// algebra from that input, [`winograd::conv3x3_backward`]).
#[derive(Debug)]
struct ConvTape {
    geometry: Geometry,
    batch: usize,
    /// The row matrix and its key in `cache`.
    rows: Option<(Tensor<2>, [usize; 8])>,
    /// Where the row matrix goes back after the backward.
    cache: Arc<Scratch>,
}

/// Per (sample, group) mean and `1/σ` of a GroupNorm's input.
#[derive(Debug)]
struct NormTape {
    mean: Vec<f32>,
    rstd: Vec<f32>,
    groups: usize,
}

#[derive(Debug)]
struct BlockTape {
    conv: ConvTape,
    /// The GroupNorm's input: the conv output after bias and ReLU.
    relu: Buf,
    norm: NormTape,
}

#[derive(Debug)]
struct ResidualTape {
    /// The block's input features `[n, C]` (without the coordinate maps).
    x: Tensor<2>,
    /// `relu(conv1(·))`, the identity branch.
    identity: Buf,
    conv2: ConvTape,
    /// conv2's output with bias: the GroupNorm's input.
    y2: Buf,
    norm: NormTape,
    /// The FiLM output before its ReLU.
    pre: Buf,
    /// FiLM scale and shift `[batch, C]`.
    film: [Vec<f32>; 2],
}

/// What [`FilmNetwork::forward_taped`] kept for [`FilmTape::backward`].
#[derive(Debug)]
pub struct FilmTape {
    batch: usize,
    device: Device,
    stem: Vec<BlockTape>,
    residual: Vec<ResidualTape>,
    /// `coord_x`, `coord_y` per position of the residual blocks' maps.
    coords: [Vec<f32>; 2],
    deep: Vec<BlockTape>,
    /// The last residual block's output (the map the deep layers start from), until
    /// [`FilmTape::take_map`] takes it.
    map: Option<Maps>,
    /// The last map's `[h, w, c]`.
    out: [usize; 3],
    film_dims: [usize; 4],
    /// Floats per product output of a strided convolution's input gradient.
    chunk_floats: usize,
}

/// The FiLM network's gradients from [`FilmTape::backward`].
#[derive(Debug)]
pub struct FilmGradients {
    /// Gradient of the FiLM parameters `[batch, blocks, 2, C]` (the generator's output).
    pub film: Tensor<4>,
    /// Gradients of the convolution weights (OIHW), by parameter; on the device without
    /// autodiff, as `GradientsParams` holds them.
    pub weights: Vec<(ParamId, Tensor<4>)>,
    /// Gradients of the biases and the GroupNorm scales and shifts.
    pub vectors: Vec<(ParamId, Tensor<1>)>,
}

impl FilmGradients {
    fn weight(&mut self, param: &Param<Tensor<4>>, grad: Tensor<4>) {
        if param.val().is_require_grad() {
            self.weights.push((param.id, grad));
        }
    }

    fn vector(&mut self, param: &Param<Tensor<1>>, grad: Vec<f32>, device: &Device) {
        if param.val().is_require_grad() {
            let n = grad.len();
            let grad = Tensor::<1>::from_data(TensorData::new(grad, [n]), device);
            self.vectors.push((param.id, grad));
        }
    }
}

/// Element-wise sums of per-task partial sums, added in task order (the same on every run).
fn task_totals(partial: &[Vec<f64>]) -> Vec<f32> {
    let n = partial.first().map_or(0, Vec::len);
    (0..n)
        .map(|j| partial.iter().map(|p| p[j]).sum::<f64>() as f32)
        .collect()
}

/// Column sums of `[n, c]`, in f32 within fixed tasks and f64 across them.
fn column_sums(v: &[f32], c: usize) -> Vec<f32> {
    let partial: Vec<Vec<f64>> = v
        .par_chunks(ROWS_PER_TASK * c)
        .map(|rows| {
            let mut acc = vec![0.0f32; c];
            for row in rows.chunks(c) {
                for (a, x) in acc.iter_mut().zip(row) {
                    *a += x;
                }
            }
            acc.into_iter().map(f64::from).collect()
        })
        .collect();
    task_totals(&partial)
}

fn matrix(data: impl Into<Buf>, rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    let (bytes, _, dtype) = data.into().0.into_parts();
    Tensor::from_data(TensorData::from_bytes(bytes, [rows, cols], dtype), device)
}

/// Floats per product output of a strided convolution's input gradient, by default (16 MB;
/// [`FilmTape::with_chunk_floats`]).
pub const CHUNK_FLOATS: usize = 1 << 22;

/// The row matrix `[batch·h_o·w_o, c·k²]` of `x` `[batch·h·w, c]` for a `k × k` kernel,
/// stride `s`, padding `[p, q]`, in a buffer from `cache`; and its key there.
fn rows_of(
    x: &[f32],
    [batch, h, w, c]: [usize; 4],
    (k, s): (usize, usize),
    [p, q]: [usize; 2],
    cache: &Scratch,
    device: &Device,
) -> (Tensor<2>, [usize; 8]) {
    let (ho, wo) = ((h + p + q - k) / s + 1, (w + p + q - k) / s + 1);
    let (n, width) = (batch * ho * wo, c * k * k);
    let key = [c, h, w, k, s, p, q, batch];
    let mut rows = cache
        .take(key)
        .unwrap_or_else(|| TensorData::new(vec![0.0f32; n * width], [n * width]));
    let input = h * w * c;
    let out = rows.as_mut_slice::<f32>().expect("row buffers are f32");
    for (sample, out) in out.chunks_mut(ho * wo * width).enumerate() {
        im2row_into(&x[sample * input..][..input], [h, w, c], k, s, [p, q], out);
    }
    let (bytes, _, dtype) = rows.into_parts();
    let rows = Tensor::from_data(TensorData::from_bytes(bytes, [n, width], dtype), device);
    (rows, key)
}

/// Gives a row matrix back to `cache` (when nothing else holds it).
fn recycle(rows: Tensor<2>, key: [usize; 8], cache: &Scratch) {
    let data = rows.into_data();
    let n = data.num_elements();
    let (bytes, _, dtype) = data.into_parts();
    cache.put(key, TensorData::from_bytes(bytes, [n], dtype));
}

/// `x` → `(rows · Wᵀ` without the bias, the tape`)`. `keeps_input`: the caller keeps `x` and
/// hands it to [`conv_backward`], so a 3×3 stride-1 convolution gives its row matrix back at
/// once (its backward needs only `x`).
fn conv_forward(
    conv: &Conv2d,
    x: &Maps,
    keeps_input: bool,
    cache: &Arc<Scratch>,
    device: &Device,
) -> Result<(Buf, ConvTape), String> {
    let g = Geometry::of(conv, x)?;
    let dims = [x.batch, x.h, x.w, x.c];
    let (rows, key) = rows_of(&x.data, dims, (g.k, g.s), g.p, cache, device);
    let weight = conv.weight.val().inner().reshape([g.c_out, g.width()]);
    let y = Buf::of(rows.clone().matmul(weight.transpose()))?;
    let rows = if keeps_input && g.winograd() {
        recycle(rows, key, cache);
        None
    } else {
        Some((rows, key))
    };
    Ok((
        y,
        ConvTape {
            geometry: g,
            batch: x.batch,
            rows,
            cache: cache.clone(),
        },
    ))
}

/// The weight and bias gradients of `conv` from `d_y` `[n, c_out]` (into `grads`), and the
/// input gradient `[batch·h·w, c_in]` when `input_grad` is `Some(chunk_floats)`, in chunks of
/// samples whose product output holds at most that many floats. A tape without its row matrix (3×3
/// stride 1, [`conv_forward`] with `keeps_input`) takes its forward's `input` and runs both
/// by F(2×2, 3×3) ([`winograd::conv3x3_backward`]): 2.25× fewer multiply-adds than the two
/// row-matrix products. Otherwise `d_rows = d_y · W`, folded back by [`row2im_into`]. (Before
/// Winograd, the residual convolutions took their input gradient as the convolution of `d_y`
/// with the flipped kernel, which spared their 58-MB `d_rows` at batch 16; no other
/// convolution of the network has stride 1 and more than one tap, so that route went.)
fn conv_backward(
    conv: &Conv2d,
    tape: ConvTape,
    input: Option<&[f32]>,
    d_y: Buf,
    input_grad: Option<usize>,
    grads: &mut FilmGradients,
    device: &Device,
) -> Result<Option<Buf>, String> {
    let g = tape.geometry;
    let n = tape.batch * g.ho * g.wo;
    if let Some(bias) = &conv.bias {
        grads.vector(bias, column_sums(&d_y, g.c_out), device);
    }
    let cache = &*tape.cache;
    let Some((rows, key)) = tape.rows else {
        let x = input.ok_or("a convolution's tape kept neither its rows nor its input")?;
        let weight = host(conv.weight.val().inner())?;
        let dims = [tape.batch, g.h, g.w, g.c_in];
        let (d_w, d_x) =
            winograd::conv3x3_backward(&weight, x, dims, g.c_out, g.p[0], &d_y, cache, device);
        let d_w = TensorData::new(d_w, [g.c_out, g.c_in, 3, 3]);
        grads.weight(&conv.weight, Tensor::<4>::from_data(d_w, device));
        return Ok(input_grad.map(|_| d_x.into()));
    };
    let d_y = matrix(d_y, n, g.c_out, device);
    // Oriented so the gemm's output is the wider side: for the RGB stem (75 columns against
    // 128 channels) `(rowsᵀ·dY)ᵀ` takes 57 ms at batch 16 where `dYᵀ·rows` takes 88.
    let d_w = if g.width() < g.c_out {
        rows.clone().transpose().matmul(d_y.clone()).transpose()
    } else {
        d_y.clone().transpose().matmul(rows.clone())
    };
    recycle(rows, key, cache);
    grads.weight(&conv.weight, d_w.reshape([g.c_out, g.c_in, g.k, g.k]));
    let Some(chunk_floats) = input_grad else {
        return Ok(None);
    };
    // In chunks of samples, so the product's output (14 MB per 112² sample of the official
    // stem) is a buffer the allocator hands out again for the next chunk, not fresh pages
    // (freshly mapped memory costs ~1.6 ms/MB on the 2-core machines).
    //
    // Where `d_rows` outweighs the weight (more rows than output channels), the weight's
    // columns go taps first, `(i, j, c)`, so that each tap's channels lie side by side in
    // `d_rows` and the fold back adds contiguous vectors instead of gathering every k²-th
    // value. Each value of `d_rows` is the same dot product either way.
    let order = if n > g.c_out && g.k > 1 {
        TapOrder::TapsFirst
    } else {
        TapOrder::ChannelsFirst
    };
    let weight = conv.weight.val().inner();
    let weight = match order {
        TapOrder::ChannelsFirst => weight.reshape([g.c_out, g.width()]),
        TapOrder::TapsFirst => weight.permute([0, 2, 3, 1]).reshape([g.c_out, g.width()]),
    };
    let (input, per_sample) = (g.h * g.w * g.c_in, g.ho * g.wo * g.width());
    let chunk = (chunk_floats / per_sample).clamp(1, tape.batch);
    let mut d_x = Buf::zeros(tape.batch * input);
    let positions = g.ho * g.wo;
    for (i, d_x) in d_x.chunks_mut(chunk * input).enumerate() {
        let samples = d_x.len() / input;
        let rows = d_y.clone().slice([
            i * chunk * positions..(i * chunk + samples) * positions,
            0..g.c_out,
        ]);
        let d_rows = rows.matmul(weight.clone()).into_data();
        let d_rows = d_rows.as_slice::<f32>().expect("f32 products");
        for (d_x, d_rows) in d_x.chunks_mut(input).zip(d_rows.chunks(per_sample)) {
            row2im_into(d_rows, &g, order, d_x);
        }
    }
    Ok(Some(d_x))
}

/// How a row of `d_rows` orders its `c·k²` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TapOrder {
    /// `(c, i, j)`, PyTorch's order, the row building's.
    ChannelsFirst,
    /// `(i, j, c)`: each tap's channels contiguous.
    TapsFirst,
}

/// The adjoint of the row building (`im2row_into`) for one sample: `d_x[(y, x), c]` is the sum
/// of `d_rows[(oy, ox), (c, i, j)]` (or `(i, j, c)`, by `order`) over the taps with
/// `s·oy + i − p = y`, `s·ox + j − p = x`, added in the same order either way. One task per
/// input row, so the tasks write disjoint memory.
fn row2im_into(d_rows: &[f32], g: &Geometry, order: TapOrder, d_x: &mut [f32]) {
    let (k, s, p, c) = (g.k, g.s, g.p[0], g.c_in);
    let (kk, width) = (k * k, g.width());
    // The (tap, output index) pairs reading input index `y` along one axis.
    let taps = |y: usize, outputs: usize| -> Vec<(usize, usize)> {
        (0..k)
            .filter_map(|i| {
                let t = (y + p).checked_sub(i)?;
                (t % s == 0 && t / s < outputs).then_some((i, t / s))
            })
            .collect()
    };
    let columns: Vec<Vec<(usize, usize)>> = (0..g.w).map(|x| taps(x, g.wo)).collect();
    d_x.par_chunks_mut(g.w * c)
        .enumerate()
        .for_each(|(y, d_row)| {
            for (i, oy) in taps(y, g.ho) {
                for (x, d) in d_row.chunks_mut(c).enumerate() {
                    for &(j, ox) in &columns[x] {
                        let row = &d_rows[(oy * g.wo + ox) * width..][..width];
                        let tap = i * k + j;
                        match order {
                            TapOrder::ChannelsFirst => {
                                for (ch, v) in d.iter_mut().enumerate() {
                                    *v += row[ch * kk + tap];
                                }
                            }
                            TapOrder::TapsFirst => {
                                for (v, r) in d.iter_mut().zip(&row[tap * c..][..c]) {
                                    *v += r;
                                }
                            }
                        }
                    }
                }
            }
        });
}

/// In place on `x` `[batch·hw, c]`: `v ← v + bias[c]` (then ReLU when `relu`); and the (mean,
/// 1/σ) of every (sample, group) of the result, in two passes (the first fused with the bias),
/// f32 within a row's group, f64 across rows.
fn bias_and_group_stats(
    x: &mut [f32],
    bias: &[f32],
    relu: bool,
    batch: usize,
    norm: &GroupNorm,
) -> NormTape {
    let c = bias.len();
    let groups = norm.num_groups;
    let per_group = c / groups;
    let per_sample = x.len() / batch;
    let m = (per_sample / c * per_group) as f64;
    let stats: Vec<(f32, f32)> = x
        .par_chunks_mut(per_sample)
        .flat_map_iter(|sample| {
            let mut sum = vec![0.0f64; groups];
            for row in sample.chunks_mut(c) {
                add_bias_and_group_sums(row, bias, relu, &mut sum);
            }
            let mean: Vec<f32> = sum.iter().map(|s| (s / m) as f32).collect();
            let mut var = vec![0.0f64; groups];
            for row in sample.chunks(c) {
                add_group_squared_deviations(row, &mean, &mut var);
            }
            mean.into_iter()
                .zip(var)
                .map(|(mu, v)| (mu, (1.0 / (v / m + norm.epsilon).sqrt()) as f32))
                .collect::<Vec<_>>()
        })
        .collect();
    NormTape {
        mean: stats.iter().map(|s| s.0).collect(),
        rstd: stats.iter().map(|s| s.1).collect(),
        groups,
    }
}

impl NormTape {
    /// Sample `n`'s mean and 1/σ per channel (`c` channels).
    fn per_channel(&self, n: usize, c: usize) -> (Vec<f32>, Vec<f32>) {
        let per_group = c / self.groups;
        let g = |ch: usize| n * self.groups + ch / per_group;
        (
            (0..c).map(|ch| self.mean[g(ch)]).collect(),
            (0..c).map(|ch| self.rstd[g(ch)]).collect(),
        )
    }
}

/// GroupNorm's output `γ·x̂ + β` of `x` `[batch·hw, c]`.
fn group_norm(
    x: &[f32],
    batch: usize,
    c: usize,
    tape: &NormTape,
    gamma: &[f32],
    beta: &[f32],
) -> Buf {
    let per_sample = x.len() / batch;
    let mut out = vec![0.0f32; x.len()];
    out.par_chunks_mut(per_sample)
        .zip(x.par_chunks(per_sample))
        .enumerate()
        .for_each(|(n, (out, x))| {
            let (mean, rstd) = tape.per_channel(n, c);
            let a: Vec<f32> = rstd.iter().zip(gamma).map(|(r, g)| r * g).collect();
            for (o, x) in out.chunks_mut(c).zip(x.chunks(c)) {
                for ((((o, x), m), a), b) in o.iter_mut().zip(x).zip(&mean).zip(&a).zip(beta) {
                    *o = (x - m) * a + b;
                }
            }
        });
    out.into()
}

/// Adds `f32` partial sums, accumulated over at most [`ROWS_PER_TASK`] rows, into f64 totals.
#[inline(always)]
fn flush(total: &mut [f64], partial: &mut [f32]) {
    for (t, p) in total.iter_mut().zip(partial.iter_mut()) {
        *t += *p as f64;
        *p = 0.0;
    }
}

/// GroupNorm's backward: from `d_out` and its input `x` (`[batch·hw, c]`), the input gradient
/// `dx = (1/σ)·(g − mean(g) − x̂·mean(g·x̂))` per group, with `g = d_out·γ`, and the
/// per-channel gradients of γ and β. With `relu_input`, `x` is a ReLU's output and the
/// gradient goes on through that ReLU (0 where `x` is 0). The input gradient is written over
/// `d_out`, in place (each value is read before it is overwritten).
fn group_norm_backward(
    mut d_out: Buf,
    x: &[f32],
    batch: usize,
    c: usize,
    tape: &NormTape,
    gamma: &[f32],
    relu_input: bool,
) -> (Buf, Vec<f32>, Vec<f32>) {
    let per_sample = x.len() / batch;
    let groups = tape.groups;
    let partial: Vec<(Vec<f64>, Vec<f64>)> = d_out
        .par_chunks_mut(per_sample)
        .zip(x.par_chunks(per_sample))
        .enumerate()
        .map(|(n, (d_out, x))| {
            let (mean, rstd) = tape.per_channel(n, c);
            vectorised(NormBackwardSample {
                d_out,
                x,
                mean: &mean,
                rstd: &rstd,
                gamma,
                groups,
                relu_input,
            })
        })
        .collect();
    let (d_gamma, d_beta): (Vec<_>, Vec<_>) = partial.into_iter().unzip();
    (d_out, task_totals(&d_gamma), task_totals(&d_beta))
}

/// [`group_norm_backward`] on one sample: `d_out` and `x` `[hw, c]`, the sample's mean and
/// 1/σ per channel; returns the f64 sums of `d·x̂` and `d` per channel and writes the input
/// gradient over `d_out`. Index loops over equal-length slices, so that they vectorise.
struct NormBackwardSample<'a> {
    d_out: &'a mut [f32],
    x: &'a [f32],
    mean: &'a [f32],
    rstd: &'a [f32],
    gamma: &'a [f32],
    groups: usize,
    relu_input: bool,
}

impl WithSimd for NormBackwardSample<'_> {
    type Output = (Vec<f64>, Vec<f64>);

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> (Vec<f64>, Vec<f64>) {
        let Self {
            d_out,
            x,
            mean,
            rstd,
            gamma,
            groups,
            relu_input,
        } = self;
        let c = mean.len();
        let per_group = c / groups;
        let m = (x.len() / c * per_group) as f64;
        // Per channel: Σ d·x̂ and Σ d (γ's and β's gradients), in f32 over blocks of rows.
        let (mut d_gamma, mut d_beta) = (vec![0.0f64; c], vec![0.0f64; c]);
        let (mut p_gamma, mut p_beta) = (vec![0.0f32; c], vec![0.0f32; c]);
        for (block_d, block_x) in d_out
            .chunks(ROWS_PER_TASK * c)
            .zip(x.chunks(ROWS_PER_TASK * c))
        {
            for (d, x) in block_d.chunks_exact(c).zip(block_x.chunks_exact(c)) {
                let (pg, pb) = (&mut p_gamma[..c], &mut p_beta[..c]);
                let (mean, rstd) = (&mean[..c], &rstd[..c]);
                for ch in 0..c {
                    pg[ch] += d[ch] * (x[ch] - mean[ch]) * rstd[ch];
                    pb[ch] += d[ch];
                }
            }
            flush(&mut d_gamma, &mut p_gamma);
            flush(&mut d_beta, &mut p_beta);
        }
        // With g = d·γ: Σ g = γ·Σ d and Σ g·x̂ = γ·Σ d·x̂, per group.
        let mut mean_g = vec![0.0f64; groups];
        let mut mean_gx = vec![0.0f64; groups];
        for ch in 0..c {
            mean_g[ch / per_group] += gamma[ch] as f64 * d_beta[ch] / m;
            mean_gx[ch / per_group] += gamma[ch] as f64 * d_gamma[ch] / m;
        }
        let mg: Vec<f32> = (0..c).map(|ch| mean_g[ch / per_group] as f32).collect();
        let mgx: Vec<f32> = (0..c).map(|ch| mean_gx[ch / per_group] as f32).collect();
        let (gamma, mg, mgx) = (&gamma[..c], &mg[..c], &mgx[..c]);
        let (mean, rstd) = (&mean[..c], &rstd[..c]);
        for (o, x) in d_out.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            for ch in 0..c {
                let (d, x, r) = (o[ch], x[ch], rstd[ch]);
                let grad = r * (d * gamma[ch] - mg[ch] - (x - mean[ch]) * r * mgx[ch]);
                o[ch] = if relu_input && x <= 0.0 { 0.0 } else { grad };
            }
        }
        (d_gamma, d_beta)
    }
}

fn block_forward(
    block: &ConvReluNorm,
    x: &Maps,
    cache: &Arc<Scratch>,
    device: &Device,
) -> Result<(Maps, BlockTape), String> {
    let (mut y, conv) = conv_forward(&block.conv, x, false, cache, device)?;
    let g = conv.geometry;
    let bias = bias_or_zeros(&block.conv)?;
    let norm = bias_and_group_stats(&mut y, &bias, true, x.batch, &block.norm);
    let gamma = host(block.norm.gamma.val().inner())?;
    let beta = host(block.norm.beta.val().inner())?;
    let out = group_norm(&y, x.batch, g.c_out, &norm, &gamma, &beta);
    Ok((
        Maps {
            data: out,
            batch: x.batch,
            h: g.ho,
            w: g.wo,
            c: g.c_out,
        },
        BlockTape {
            conv,
            relu: y,
            norm,
        },
    ))
}

fn block_backward(
    block: &ConvReluNorm,
    tape: BlockTape,
    d_out: Buf,
    input_grad: Option<usize>,
    grads: &mut FilmGradients,
    device: &Device,
) -> Result<Option<Buf>, String> {
    let c = tape.conv.geometry.c_out;
    let gamma = host(block.norm.gamma.val().inner())?;
    let (d_y, d_gamma, d_beta) = group_norm_backward(
        d_out,
        &tape.relu,
        tape.conv.batch,
        c,
        &tape.norm,
        &gamma,
        true,
    );
    grads.vector(&block.norm.gamma, d_gamma, device);
    grads.vector(&block.norm.beta, d_beta, device);
    conv_backward(&block.conv, tape.conv, None, d_y, input_grad, grads, device)
}

/// `coord_x`, `coord_y` of every position of an `h × w` map ([`coordinate_maps`]).
fn coordinates(h: usize, w: usize, device: &Device) -> Result<[Vec<f32>; 2], String> {
    let (x, y) = coordinate_maps(1, h, w, device, DType::F32);
    Ok([host(x.flatten::<1>(0, 3))?, host(y.flatten::<1>(0, 3))?])
}

/// `coords`: [`coordinates`] of the block's map size.
fn residual_forward(
    block: &FilmResidualBlock,
    x: Maps,
    film: [Vec<f32>; 2],
    coords: &[Vec<f32>; 2],
    cache: &Arc<Scratch>,
    device: &Device,
) -> Result<(Maps, ResidualTape), String> {
    let (c, hw) = (x.c, x.h * x.w);
    let [c1, c2, _, _] = block.conv1.weight.val().dims();
    if c1 != c || c2 != c + 2 {
        return Err(format!(
            "residual 1×1 conv maps {c2} → {c1} channels, expected {} + 2 → {c}",
            c
        ));
    }
    let w1 = block.conv1.weight.val().inner().reshape([c, c + 2]);
    let w1_host = host(w1.clone())?;
    let b1 = bias_or_zeros(&block.conv1)?;
    let x_t = matrix(x.data, x.batch * hw, c, device);
    let mut identity = Buf::of(x_t.clone().matmul(w1.slice([0..c, 0..c]).transpose()))?;
    identity
        .par_chunks_mut(c)
        .enumerate()
        .for_each(|(pos, row)| {
            let (cx, cy) = (coords[0][pos % hw], coords[1][pos % hw]);
            for (o, v) in row.iter_mut().enumerate() {
                let w = &w1_host[o * (c + 2)..];
                // The bias and coordinate terms first, as the prepared path's bias map.
                *v = (*v + (b1[o] + w[c] * cx + w[c + 1] * cy)).max(0.0);
            }
        });
    let ids = Maps {
        data: identity,
        batch: x.batch,
        h: x.h,
        w: x.w,
        c,
    };
    // The identity map stays on the tape, so conv2's backward runs from it.
    let (mut y2, conv2) = conv_forward(&block.conv2, &ids, true, cache, device)?;
    let b2 = bias_or_zeros(&block.conv2)?;
    let norm = bias_and_group_stats(&mut y2, &b2, false, x.batch, &block.norm2);
    let gamma = host(block.norm2.gamma.val().inner())?;
    let beta = host(block.norm2.beta.val().inner())?;
    // pre = (γ·x̂ + β)·scale + shift as one map per channel, a·(y − μ) + b, rounded as the
    // prepared path rounds it. The `lelan` parity fixture is that sensitive: with this and the
    // bias-map order above the host forward gives the prepared path's 9.0e-5; normalising
    // first and adding the coordinate terms one by one gave 1.9e-4.
    let mut pre = vec![0.0f32; y2.len()];
    let mut out = vec![0.0f32; y2.len()];
    let [scale, shift] = &film;
    out.par_chunks_mut(hw * c)
        .zip(pre.par_chunks_mut(hw * c))
        .zip(y2.par_chunks(hw * c).zip(ids.data.par_chunks(hw * c)))
        .enumerate()
        .for_each(|(n, ((out, pre), (y2, ids)))| {
            let (mean, rstd) = norm.per_channel(n, c);
            let (scale, shift) = (&scale[n * c..][..c], &shift[n * c..][..c]);
            let a: Vec<f32> = (0..c).map(|ch| rstd[ch] * gamma[ch] * scale[ch]).collect();
            let b: Vec<f32> = (0..c).map(|ch| beta[ch] * scale[ch] + shift[ch]).collect();
            for (((o, p), y), id) in out
                .chunks_mut(c)
                .zip(pre.chunks_mut(c))
                .zip(y2.chunks(c))
                .zip(ids.chunks(c))
            {
                for (((((o, p), y), id), m), (a, b)) in o
                    .iter_mut()
                    .zip(p.iter_mut())
                    .zip(y)
                    .zip(id)
                    .zip(&mean)
                    .zip(a.iter().zip(&b))
                {
                    *p = (y - m) * a + b;
                    *o = p.max(0.0) + id;
                }
            }
        });
    let pre: Buf = pre.into();
    Ok((
        Maps {
            data: out.into(),
            batch: x.batch,
            h: x.h,
            w: x.w,
            c,
        },
        ResidualTape {
            x: x_t,
            identity: ids.data,
            conv2,
            y2,
            norm,
            pre,
            film,
        },
    ))
}

/// The residual block's backward: its parameters' gradients into `grads`, the FiLM scale and
/// shift gradients `[batch, C]` each, and the input gradient `[n, C]`.
fn residual_backward(
    block: &FilmResidualBlock,
    tape: ResidualTape,
    coords: &[Vec<f32>; 2],
    d_out: Buf,
    chunk_floats: usize,
    grads: &mut FilmGradients,
    device: &Device,
) -> Result<([Vec<f32>; 2], Buf), String> {
    let [n_pos, c] = tape.x.dims();
    let batch = tape.conv2.batch;
    let hw = n_pos / batch;
    let gamma = host(block.norm2.gamma.val().inner())?;
    let beta = host(block.norm2.beta.val().inner())?;
    let [scale, _] = &tape.film;
    // Through relu(pre): d_pre, then the FiLM map pre = gn·scale + shift, per sample.
    let mut d_gn = vec![0.0f32; d_out.len()];
    let film_grads: Vec<(Vec<f64>, Vec<f64>)> = d_gn
        .par_chunks_mut(hw * c)
        .zip(d_out.par_chunks(hw * c))
        .zip(tape.pre.par_chunks(hw * c).zip(tape.y2.par_chunks(hw * c)))
        .enumerate()
        .map(|(n, ((d_gn, d_out), (pre, y2)))| {
            let (mean, rstd) = tape.norm.per_channel(n, c);
            let a: Vec<f32> = rstd.iter().zip(&gamma).map(|(r, g)| r * g).collect();
            let scale = &scale[n * c..][..c];
            let (mut d_scale, mut d_shift) = (vec![0.0f64; c], vec![0.0f64; c]);
            let (mut p_scale, mut p_shift) = (vec![0.0f32; c], vec![0.0f32; c]);
            let rows = ROWS_PER_TASK * c;
            for (((g, d), p), y) in d_gn
                .chunks_mut(rows)
                .zip(d_out.chunks(rows))
                .zip(pre.chunks(rows))
                .zip(y2.chunks(rows))
            {
                for (((g, d), p), y) in g
                    .chunks_mut(c)
                    .zip(d.chunks(c))
                    .zip(p.chunks(c))
                    .zip(y.chunks(c))
                {
                    for (((((((g, d), p), y), (m, a)), b), s), (ps, pt)) in g
                        .iter_mut()
                        .zip(d)
                        .zip(p)
                        .zip(y)
                        .zip(mean.iter().zip(&a))
                        .zip(&beta)
                        .zip(scale)
                        .zip(p_scale.iter_mut().zip(p_shift.iter_mut()))
                    {
                        let d = if *p > 0.0 { *d } else { 0.0 };
                        *ps += d * ((y - m) * a + b);
                        *pt += d;
                        *g = d * s;
                    }
                }
                flush(&mut d_scale, &mut p_scale);
                flush(&mut d_shift, &mut p_shift);
            }
            (d_scale, d_shift)
        })
        .collect();
    let d_film = [
        film_grads
            .iter()
            .flat_map(|f| f.0.iter().map(|v| *v as f32))
            .collect(),
        film_grads
            .iter()
            .flat_map(|f| f.1.iter().map(|v| *v as f32))
            .collect(),
    ];
    let (d_y2, d_gamma, d_beta) =
        group_norm_backward(d_gn.into(), &tape.y2, batch, c, &tape.norm, &gamma, false);
    grads.vector(&block.norm2.gamma, d_gamma, device);
    grads.vector(&block.norm2.beta, d_beta, device);
    let conv2_input = Some(&*tape.identity);
    let mut d_identity = conv_backward(
        &block.conv2,
        tape.conv2,
        conv2_input,
        d_y2,
        Some(chunk_floats),
        grads,
        device,
    )?
    .expect("input gradient asked for");
    // identity = relu(a) feeds conv2 and the residual add.
    d_identity
        .par_iter_mut()
        .zip(d_out.par_iter().zip(tape.identity.par_iter()))
        .for_each(|(d, (d_out, id))| {
            *d = if *id > 0.0 { *d + d_out } else { 0.0 };
        });
    let d_a = d_identity;
    if let Some(bias) = &block.conv1.bias {
        grads.vector(bias, column_sums(&d_a, c), device);
    }
    // The coordinate columns: Σ_p d_a[p, o]·coord[p].
    let partial: Vec<[Vec<f64>; 2]> = d_a
        .par_chunks(ROWS_PER_TASK * c)
        .enumerate()
        .map(|(task, rows)| {
            let mut acc = [vec![0.0f32; c], vec![0.0f32; c]];
            for (r, row) in rows.chunks(c).enumerate() {
                let pos = (task * ROWS_PER_TASK + r) % hw;
                let (cx, cy) = (coords[0][pos], coords[1][pos]);
                let [ax, ay] = &mut acc;
                for ((ax, ay), d) in ax.iter_mut().zip(ay.iter_mut()).zip(row) {
                    *ax += d * cx;
                    *ay += d * cy;
                }
            }
            acc.map(|a| a.into_iter().map(f64::from).collect())
        })
        .collect();
    let (cx, cy): (Vec<_>, Vec<_>) = partial.into_iter().map(|[x, y]| (x, y)).unzip();
    let coord_grads = [task_totals(&cx), task_totals(&cy)];
    let d_a_t = matrix(d_a, n_pos, c, device);
    let d_w1x = host(d_a_t.clone().transpose().matmul(tape.x))?;
    let mut d_w1 = Vec::with_capacity(c * (c + 2));
    for o in 0..c {
        d_w1.extend_from_slice(&d_w1x[o * c..][..c]);
        d_w1.push(coord_grads[0][o]);
        d_w1.push(coord_grads[1][o]);
    }
    grads.weight(
        &block.conv1.weight,
        Tensor::<4>::from_data(TensorData::new(d_w1, [c, c + 2, 1, 1]), device),
    );
    let w1x = block
        .conv1
        .weight
        .val()
        .inner()
        .reshape([c, c + 2])
        .slice([0..c, 0..c]);
    let d_x = Buf::of(d_a_t.matmul(w1x))?;
    Ok((d_film, d_x))
}

/// The host forward of a [`FilmNetwork`] that keeps what its backward needs (module docs).
pub trait TapedFilm {
    /// [`FilmNetwork::forward`] after the generator, on the host, keeping what
    /// [`FilmTape::backward`] needs (module docs). `image`: `[batch, 3, H, W]`; `film`: the
    /// generator's output `[batch, blocks, 2, C]` ([`FilmNetwork::film_parameters`]), read as
    /// values. Returns the features `[batch, C_deep·h'·w']` on the device without autodiff.
    /// The row matrices come from `cache` and go back there after the backward: a caller that
    /// trains keeps one cache for every step, so each step finds the buffers (and their
    /// zeroed padding) of the one before. Errors name a layer the host path cannot run or a
    /// shape that does not fit.
    fn forward_taped(
        &self,
        image: Tensor<4>,
        film: Tensor<4>,
        cache: &Arc<Scratch>,
    ) -> Result<(Tensor<2>, FilmTape), CpuError>;
}

impl TapedFilm for FilmNetwork {
    fn forward_taped(
        &self,
        image: Tensor<4>,
        film: Tensor<4>,
        cache: &Arc<Scratch>,
    ) -> Result<(Tensor<2>, FilmTape), CpuError> {
        (|| -> Result<(Tensor<2>, FilmTape), String> {
            let [batch, channels, h, w] = image.dims();
            if channels != 3 {
                return Err(format!(
                    "FiLM network takes RGB images, got {channels} channels"
                ));
            }
            let film_dims = film.dims();
            let expected = [batch, self.residual.len(), 2, self.channels];
            if film_dims != expected {
                return Err(format!(
                    "FiLM parameters are {film_dims:?}, expected {expected:?}"
                ));
            }
            let image = image.inner();
            let device = image.device();
            let pixels = host(image)?;
            let data = pixels
                .chunks(3 * h * w)
                .flat_map(|sample| channels_last(sample, 3))
                .collect::<Vec<f32>>()
                .into();
            let mut x = Maps {
                data,
                batch,
                h,
                w,
                c: 3,
            };
            let mut stem = Vec::with_capacity(self.stem.len());
            for block in &self.stem {
                let (y, tape) = block_forward(block, &x, cache, &device)?;
                stem.push(tape);
                x = y;
            }
            let film = host(film.inner())?;
            let (blocks, c) = (self.residual.len(), self.channels);
            let mut residual = Vec::with_capacity(blocks);
            let coords = coordinates(x.h, x.w, &device)?;
            for (i, block) in self.residual.iter().enumerate() {
                let part = |k: usize| -> Vec<f32> {
                    (0..batch)
                        .flat_map(|n| film[((n * blocks + i) * 2 + k) * c..][..c].iter().copied())
                        .collect()
                };
                let (y, tape) =
                    residual_forward(block, x, [part(0), part(1)], &coords, cache, &device)?;
                residual.push(tape);
                x = y;
            }
            let mut deep = Vec::with_capacity(self.deep.len());
            let mut map = None;
            for block in &self.deep {
                let (y, tape) = block_forward(block, &x, cache, &device)?;
                deep.push(tape);
                let before = std::mem::replace(&mut x, y);
                map.get_or_insert(before);
            }
            let map = map.unwrap_or_else(|| Maps {
                data: x.data.to_vec().into(),
                ..x
            });
            let (hw, c_out) = (x.h * x.w, x.c);
            let features: Vec<f32> = x
                .data
                .chunks(hw * c_out)
                .flat_map(|sample| crate::prepared::film::channel_major(sample, c_out))
                .collect();
            let features = matrix(features, batch, hw * c_out, &device);
            Ok((
                features,
                FilmTape {
                    batch,
                    device,
                    stem,
                    residual,
                    coords,
                    deep,
                    map: Some(map),
                    out: [x.h, x.w, c_out],
                    film_dims,
                    chunk_floats: CHUNK_FLOATS,
                },
            ))
        })()
        .map_err(CpuError::Layer)
    }
}

impl FilmTape {
    /// Runs the input gradients of the strided convolutions in chunks of samples whose
    /// product output holds at most `floats` values (at least one sample a chunk; default
    /// [`CHUNK_FLOATS`]). Smaller chunks use less memory; the gradients agree up to how the products round.
    pub fn with_chunk_floats(mut self, floats: usize) -> Self {
        self.chunk_floats = floats.max(1);
        self
    }

    /// The gradients of `net`'s convolutions and GroupNorms and of the FiLM parameters, from
    /// the gradient of the features `[batch, C_deep·h'·w']`. `net` must be the network
    /// [`FilmNetwork::forward_taped`] ran, with the same weights.
    pub fn backward(
        self,
        net: &FilmNetwork,
        d_features: Tensor<2>,
    ) -> Result<FilmGradients, CpuError> {
        self.backward_with_map(net, d_features, None)
    }

    /// The last residual block's map `[batch, h·w, C]`, channels last (position `y·w + x`,
    /// as [`lelan_model::grounding::channels_last`]), on the device without autodiff; `None`
    /// once taken. What a grounding head reads; its gradient goes to
    /// [`FilmTape::backward_with_map`].
    pub fn take_map(&mut self) -> Option<Tensor<3>> {
        let map = self.map.take()?;
        let (batch, positions, c) = (map.batch, map.h * map.w, map.c);
        Some(matrix(map.data, batch * positions, c, &self.device).reshape([batch, positions, c]))
    }

    /// [`FilmTape::backward`] with also the gradient `d_map` `[batch, h·w, C]` of the map
    /// [`FilmTape::take_map`] gave (a grounding head's), added where the deep layers' input
    /// gradient arrives.
    pub fn backward_with_map(
        self,
        net: &FilmNetwork,
        d_features: Tensor<2>,
        d_map: Option<Tensor<3>>,
    ) -> Result<FilmGradients, CpuError> {
        (|| -> Result<FilmGradients, String> {
            let [h, w, c] = self.out;
            let dims = d_features.dims();
            if dims != [self.batch, h * w * c] {
                return Err(format!(
                    "feature gradient is {dims:?}, the features were [{}, {}]",
                    self.batch,
                    h * w * c
                ));
            }
            let device = self.device;
            let chunks = self.chunk_floats;
            let d_features = host(d_features.inner())?;
            let mut d: Buf = d_features
                .chunks(h * w * c)
                .flat_map(|sample| channels_last(sample, c))
                .collect::<Vec<f32>>()
                .into();
            let mut grads = FilmGradients {
                film: Tensor::zeros([1, 1, 1, 1], &device),
                weights: Vec::new(),
                vectors: Vec::new(),
            };
            for (block, tape) in net.deep.iter().zip(self.deep).rev() {
                d = block_backward(block, tape, d, Some(chunks), &mut grads, &device)?
                    .expect("input gradient asked for");
            }
            if let Some(d_map) = d_map {
                let d_map = host(d_map.inner())?;
                if d_map.len() != d.len() {
                    return Err(format!(
                        "map gradient has {} values, the map {}",
                        d_map.len(),
                        d.len()
                    ));
                }
                for (a, b) in d.iter_mut().zip(&d_map) {
                    *a += b;
                }
            }
            let [batch, blocks, _, channels] = self.film_dims;
            let mut d_film = vec![0.0f32; batch * blocks * 2 * channels];
            for (i, (block, tape)) in net.residual.iter().zip(self.residual).enumerate().rev() {
                let (parts, d_x) =
                    residual_backward(block, tape, &self.coords, d, chunks, &mut grads, &device)?;
                for (k, part) in parts.iter().enumerate() {
                    for n in 0..batch {
                        d_film[((n * blocks + i) * 2 + k) * channels..][..channels]
                            .copy_from_slice(&part[n * channels..][..channels]);
                    }
                }
                d = d_x;
            }
            let stages = net.stem.len();
            for (index, (block, tape)) in net.stem.iter().zip(self.stem).enumerate().rev() {
                // The image needs no gradient.
                let wanted = (index > 0).then_some(chunks);
                match block_backward(block, tape, d, wanted, &mut grads, &device)? {
                    Some(d_x) => d = d_x,
                    None => {
                        debug_assert_eq!(index, 0, "only the first of {stages} stem convs");
                        d = Buf::zeros(0);
                    }
                }
            }
            grads.film = Tensor::from_data(TensorData::new(d_film, self.film_dims), &device);
            Ok(grads)
        })()
        .map_err(CpuError::Layer)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;
    use lelan_model::vision::FilmNetworkConfig;

    fn relative<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        let d = (a - b.clone()).square().sum().into_scalar::<f32>().sqrt();
        d / b.square().sum().into_scalar::<f32>().sqrt().max(1e-30)
    }

    /// `param`'s gradient in `ours` against autodiff's in `reference`, within 1e-5.
    fn check<const D: usize>(
        ours: &[(ParamId, Tensor<D>)],
        param: &Param<Tensor<D>>,
        reference: &burn::tensor::Gradients,
        what: &str,
    ) {
        let (_, grad) = ours.iter().find(|(id, _)| *id == param.id).expect(what);
        let e = relative(grad.clone(), param.grad(reference).expect(what));
        assert!(e < 1e-5, "{what}: relative error {e:e}");
    }

    /// How many ReLU inputs the modules' forward and the taped forward put on different sides
    /// of the kink. Both round differently (their features agree within 1e-5), so an input
    /// within that rounding of 0 may take the other branch in one of them, and the gradients
    /// then differ by that value's whole contribution (5e-5 to 2e-2 of a gradient's norm in
    /// the 5 of 200 unseeded runs here that drew one), which is no error of the backward.
    fn branch_disagreements(
        net: &FilmNetwork,
        image: Tensor<4>,
        film: Tensor<4>,
        tape: &FilmTape,
    ) -> usize {
        use burn::tensor::activation::relu;
        use lelan_model::vision::conv2d_lowered;
        // The modules' ReLU inputs, in the order of the tape's buffers below.
        let mut module: Vec<Tensor<4>> = Vec::new();
        let mut x = image;
        for block in &net.stem {
            let pre = conv2d_lowered(&block.conv, x);
            module.push(pre.clone());
            x = block.norm.forward(relu(pre));
        }
        let [batch, c, h, w] = x.dims();
        let (coord_x, coord_y) = coordinate_maps(batch, h, w, &x.device(), x.dtype());
        for (i, block) in net.residual.iter().enumerate() {
            let params = film.clone().narrow(1, i, 1);
            let scale = params.clone().narrow(2, 0, 1).reshape([batch, c, 1, 1]);
            let shift = params.narrow(2, 1, 1).reshape([batch, c, 1, 1]);
            let input = Tensor::cat(vec![x, coord_x.clone(), coord_y.clone()], 1);
            let pre1 = block.conv1.forward(input);
            module.push(pre1.clone());
            let identity = relu(pre1);
            let y = block
                .norm2
                .forward(conv2d_lowered(&block.conv2, identity.clone()));
            let pre2 = y * scale + shift;
            module.push(pre2.clone());
            x = relu(pre2) + identity;
        }
        for block in &net.deep {
            let pre = conv2d_lowered(&block.conv, x);
            module.push(pre.clone());
            x = block.norm.forward(relu(pre));
        }
        // The tape's: ReLU outputs (positive where the input was) and the FiLM pre-activation.
        let mut taped: Vec<&[f32]> = tape.stem.iter().map(|b| &*b.relu).collect();
        for r in &tape.residual {
            taped.push(&r.identity);
            taped.push(&r.pre);
        }
        taped.extend(tape.deep.iter().map(|b| &*b.relu));
        assert_eq!(module.len(), taped.len());
        module
            .into_iter()
            .zip(taped)
            .map(|(pre, taped)| {
                // NCHW → channels last, as the tape holds its maps.
                let pre = pre.permute([0, 2, 3, 1]).into_data();
                let pre = pre.as_slice::<f32>().expect("f32");
                assert_eq!(pre.len(), taped.len());
                pre.iter()
                    .zip(taped)
                    .filter(|(m, t)| (**m > 0.0) != (**t > 0.0))
                    .count()
            })
            .sum()
    }

    /// Every gradient of the host path against burn's autodiff through the modules, on a
    /// network with several groups per norm, random affine maps and biases, batch 3 and an odd
    /// non-square image.
    #[test]
    fn taped_backward_equals_autodiff_of_the_modules() {
        let device = Device::flex().autodiff();
        // 80 channels: more than the RGB stem's 75 row columns, so its weight gradient takes
        // the other orientation; 5, 3 and 2 groups per norm.
        let config = FilmNetworkConfig::new(6, 80, vec![5, 3, 3], 2, vec![48, 32]);
        let mut net = config.init(&device);
        for block in net.stem.iter_mut().chain(net.deep.iter_mut()) {
            crate::prepared::film::tests::randomise_affine(&mut block.norm);
        }
        for block in &mut net.residual {
            crate::prepared::film::tests::randomise_affine(&mut block.norm2);
        }
        let [batch, h, w] = [3, 45, 38];
        // Inputs on which both forwards take the same branch at every ReLU: 195 draws in 200
        // here (`branch_disagreements`; each of the other 5 had one such input and failed).
        let cache = Arc::new(Scratch::default());
        let (image, film, features, taped_features, tape) =
            (0..8)
                .find_map(|_| {
                    let normal = Distribution::Normal(0.0, 1.0);
                    let image = Tensor::<4>::random([batch, 3, h, w], normal, &device);
                    let text = Tensor::<2>::random([batch, 6], normal, &device);
                    let features = net.forward(image.clone(), text.clone());
                    let film = net.film_parameters(text);
                    let (taped_features, tape) = net
                        .forward_taped(image.clone(), film.clone(), &cache)
                        .expect("host forward");
                    (branch_disagreements(&net, image.clone(), film.clone(), &tape) == 0)
                        .then_some((image, film, features, taped_features, tape))
                })
                .expect("8 draws in a row each put a ReLU input on both sides of its kink");
        let e = relative(taped_features, features.clone().inner());
        assert!(e < 1e-5, "features: relative error {e:e}");
        // The reference: autodiff through the modules of a weighted sum of the features.
        let weights = Tensor::<2>::random(features.dims(), Distribution::Normal(0.0, 1.0), &device);
        let reference = (features * weights.clone()).sum().backward();
        let (image_again, film_again) = (image, film.clone());
        // Small chunks, so the strided input gradients run several of them.
        let grads = tape
            .with_chunk_floats(1 << 12)
            .backward(&net, weights.clone().inner())
            .expect("host backward");
        // The generator's gradient through the FiLM parameters' gradient.
        let generator = (film * Tensor::from_inner(grads.film.clone()))
            .sum()
            .backward();
        let generator_grad = |g| net.generator.weight.grad(g).expect("generator grad");
        let e = relative(generator_grad(&generator), generator_grad(&reference));
        assert!(e < 1e-5, "generator weight: relative error {e:e}");

        let mut checked = 0;
        for (i, b) in net.stem.iter().chain(&net.deep).enumerate() {
            check(
                &grads.weights,
                &b.conv.weight,
                &reference,
                &format!("block {i} conv weight"),
            );
            checked += 1;
        }
        for (i, b) in net.residual.iter().enumerate() {
            check(
                &grads.weights,
                &b.conv1.weight,
                &reference,
                &format!("residual {i} conv1"),
            );
            check(
                &grads.weights,
                &b.conv2.weight,
                &reference,
                &format!("residual {i} conv2"),
            );
            checked += 2;
        }
        assert_eq!(checked, 3 + 2 + 2 * 2);
        let mut vectors = 0;
        for (i, b) in net.stem.iter().chain(&net.deep).enumerate() {
            let bias = b.conv.bias.as_ref().expect("bias");
            check(&grads.vectors, bias, &reference, &format!("block {i} bias"));
            check(
                &grads.vectors,
                &b.norm.gamma,
                &reference,
                &format!("block {i} γ"),
            );
            check(
                &grads.vectors,
                &b.norm.beta,
                &reference,
                &format!("block {i} β"),
            );
            vectors += 3;
        }
        for (i, b) in net.residual.iter().enumerate() {
            for (p, what) in [
                (b.conv1.bias.as_ref().expect("bias"), "conv1 bias"),
                (b.conv2.bias.as_ref().expect("bias"), "conv2 bias"),
                (&b.norm2.gamma, "γ"),
                (&b.norm2.beta, "β"),
            ] {
                check(
                    &grads.vectors,
                    p,
                    &reference,
                    &format!("residual {i} {what}"),
                );
                vectors += 1;
            }
        }
        assert_eq!(vectors, 5 * 3 + 2 * 4);
        assert_eq!(grads.weights.len() + grads.vectors.len(), 9 + 23);

        // Again, now on the row buffers the first pass left (kept, not zeroed): the same bits.
        let (_, tape) = net
            .forward_taped(image_again, film_again, &cache)
            .expect("host forward");
        let again = tape
            .with_chunk_floats(1 << 12)
            .backward(&net, weights.clone().inner())
            .expect("host backward");
        let bits = |t: &Tensor<1>| t.clone().into_data().try_to_vec::<f32>().expect("f32");
        for ((id, a), (id2, b)) in grads.vectors.iter().zip(&again.vectors) {
            assert_eq!(id, id2);
            assert_eq!(bits(a), bits(b), "second pass differs");
        }
        for ((_, a), (_, b)) in grads.weights.iter().zip(&again.weights) {
            assert_eq!(
                bits(&a.clone().flatten(0, 3)),
                bits(&b.clone().flatten(0, 3))
            );
        }
    }

    #[test]
    fn row2im_is_the_adjoint_of_im2row() {
        // ⟨im2row(x), r⟩ = ⟨x, row2im(r)⟩ for random x and r, odd sizes, strides 1 and 2,
        // kernels 1, 3 and 5, asymmetric padding.
        let mut seed = 7u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        for (c, h, w, k, s, p) in [
            (3, 11, 8, 5, 2, [2, 2]),
            (4, 7, 9, 3, 1, [1, 1]),
            (5, 9, 6, 3, 2, [0, 1]),
            (2, 5, 5, 1, 1, [0, 0]),
        ] {
            let g = Geometry {
                c_in: c,
                c_out: 1,
                k,
                s,
                p,
                h,
                w,
                ho: (h + p[0] + p[1] - k) / s + 1,
                wo: (w + p[0] + p[1] - k) / s + 1,
            };
            let x: Vec<f32> = (0..h * w * c).map(|_| next()).collect();
            let r: Vec<f32> = (0..g.ho * g.wo * g.width()).map(|_| next()).collect();
            let mut rows = vec![0.0f32; r.len()];
            im2row_into(&x, [h, w, c], k, s, p, &mut rows);
            let mut back = vec![0.0f32; x.len()];
            row2im_into(&r, &g, TapOrder::ChannelsFirst, &mut back);
            let lhs: f64 = rows.iter().zip(&r).map(|(a, b)| (a * b) as f64).sum();
            let rhs: f64 = x.iter().zip(&back).map(|(a, b)| (a * b) as f64).sum();
            assert!(
                (lhs - rhs).abs() < 1e-5 * lhs.abs().max(1.0),
                "c{c} {h}×{w} k{k} s{s} p{p:?}: ⟨im2row x, r⟩ = {lhs}, ⟨x, row2im r⟩ = {rhs}"
            );
            // The same rows with their taps first fold back to the same bits.
            let kk = k * k;
            let taps_first: Vec<f32> = (0..r.len())
                .map(|at| {
                    let (row, rest) = (at / g.width(), at % g.width());
                    let (tap, ch) = (rest / c, rest % c);
                    r[row * g.width() + ch * kk + tap]
                })
                .collect();
            let mut again = vec![0.0f32; x.len()];
            row2im_into(&taps_first, &g, TapOrder::TapsFirst, &mut again);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&again),
                bits(&back),
                "c{c} {h}×{w} k{k} s{s}: taps first"
            );
        }
    }
}
