//! The FiLM network for inference on a CPU device, with its weights prepared once.
//!
//! burn 0.22's flex conv re-lays out the whole weight, copies the input to NHWC and scatters
//! the output on every call, on one thread; its `GroupNorm` is about eight separate passes
//! (`../shared/reference/burn-cpu-speed.md` §3–4). Composing tensor ops could not get under
//! that (`lowering.rs`). Here activations stay on the host between layers, channels last
//! (`[h·w, C]`), and every convolution is one matrix product on the device,
//! `rows[h_o·w_o, c_in·k²] × W[c_in·k², c_out]`, with the OIHW weight permuted to that matrix
//! once, at [`FilmNetwork::prepare`]. The row matrix is built on the host in parallel (each
//! position gathers its taps with contiguous copies, then writes its row in PyTorch's
//! `(c, i, j)` order; [`PreparedConv::new`] says why that order) into a buffer kept for the
//! next call. The whole forward runs on a rayon pool thread, so the many short parallel loops
//! start where they are called. The cheap passes after each product are fused into host loops
//! that read and write each activation as few times as they can:
//!
//! * stem and deep blocks: bias + ReLU + GroupNorm sums, the variance, then the normalisation;
//! * residual blocks: the 1×1 conv over `[x, coord_x, coord_y]` is `x × W_x` plus a bias map
//!   holding the coordinate terms (built once per map size), + ReLU; after the 3×3 conv,
//!   bias + GroupNorm + FiLM scale/shift + ReLU + residual add in one normalising pass.
//!
//! GroupNorm statistics are summed in f32 over one group's channels of one position (16
//! values in the official shapes) and in f64 over positions, the variance around the mean in a
//! second pass (per-channel sums over positions, even in f64, moved the `lelan` parity fixture
//! from 9.0e-5 to 1.7e-4: its error is dominated by the f32 conv sums, and this order happens
//! to sit lower). EfficientNet sums per channel instead
//! ([`PreparedNorm::add_bias_and_stats_by_channel`], which vectorises). The statistics and
//! normalising passes run under [`vectorised`], compiled for AVX-512 or AVX2 at run time (the
//! row building keeps its own 4-lane transposes). Inference only: nothing here records a
//! gradient (training on a CPU takes `film_tape.rs`, on a GPU the modules).
//! It needs the matrix product on a CPU device (flex, ndarray). Batch samples run one after
//! another.

use burn::nn::conv::Conv2d;
use burn::nn::{Linear, PaddingConfig2d};
use burn::tensor::{Device, Tensor, TensorData};
use pulp::{Simd, WithSimd};
use rayon::prelude::*;
use std::sync::Mutex;
use std::time::Instant;
use wide::f32x4;

use lelan_model::vision::ConvReluNorm;
use lelan_model::vision::FilmNetwork;
use lelan_model::vision::GroupNorm;

use crate::CpuError;
use crate::kernels::thin_product::ThinProduct;
use crate::kernels::winograd::WinogradConv;

/// A convolution with its OIHW weight held as the `[c_in·k², c_out]` matrix (rows ordered
/// `(c, i, j)`, PyTorch's) on the device.
#[derive(Debug, Clone)]
pub struct PreparedConv {
    weight: Tensor<2>,
    /// The same matrix tiled for [`ThinProduct`], for weights of at least
    /// [`PreparedConv::THIN_MIN_WEIGHTS`] values whose output channels fill its column tiles
    /// (else `None`, and the general product runs): used when a call has at most
    /// [`PreparedConv::THIN_MAX_ROWS`] output positions.
    thin: Option<ThinProduct>,
    bias: Vec<f32>,
    c_in: usize,
    c_out: usize,
    kernel: usize,
    stride: usize,
    /// Zero padding before and after, both axes (EfficientNet's "same" padding is asymmetric).
    padding: [usize; 2],
}

/// How a convolution's input is laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// `[h·w, c]`, between the layers here.
    ChannelsLast,
    /// `[c, h, w]`, PyTorch's, as images arrive.
    ChannelMajor,
}

/// A GroupNorm's per-channel affine map and grouping, on the host.
#[derive(Debug, Clone)]
pub struct PreparedNorm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
    groups: usize,
    epsilon: f64,
}

#[derive(Debug, Clone)]
struct PreparedBlock {
    conv: PreparedConv,
    norm: PreparedNorm,
}

/// How [`FilmNetwork::prepare_with`] computes the convolutions.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PrepareOptions {
    /// The residual blocks' 3×3 stride-1 convolutions by Winograd F(2×2, 3×3)
    /// ([`WinogradConv`]): 2.25× fewer multiply-adds, `official()` about 3 ms faster per
    /// frame (docs/speed.md). Off by default: it rounds differently, and on the `lelan`
    /// parity fixture the FiLM features land 1.8e-4 from the float64 reference, over the
    /// fixtures' 1e-4 (the row-matrix path: 9.0e-5).
    pub winograd: bool,
}

/// The residual block's 3×3 convolution: through the row matrix, or by Winograd when asked
/// for and the convolution is 3×3 stride 1 with even padding (the official network's).
#[derive(Debug)]
enum SpatialConv {
    Rows(PreparedConv),
    Winograd(WinogradConv),
}

impl SpatialConv {
    fn new(conv: &Conv2d, options: PrepareOptions) -> Result<Self, String> {
        if options.winograd
            && let Ok(w) = WinogradConv::build(conv)
        {
            return Ok(Self::Winograd(w));
        }
        PreparedConv::build(conv).map(Self::Rows)
    }

    fn bias(&self) -> &[f32] {
        match self {
            Self::Rows(r) => r.bias(),
            Self::Winograd(w) => w.bias(),
        }
    }

    fn forward_with(&self, x: &[f32], hw: [usize; 2], pass: &mut Pass) -> (TensorData, [usize; 2]) {
        match self {
            Self::Rows(r) => r.forward_with(x, hw, 1, pass),
            Self::Winograd(w) => w.forward_with(x, hw, pass),
        }
    }
}

#[derive(Debug)]
struct PreparedResidual {
    /// The 1×1 conv's weight rows for the features only (`[C, C]`).
    conv1: PreparedConv,
    /// Its weights of `coord_x` and `coord_y`, per output channel.
    conv1_coords: [Vec<f32>; 2],
    conv2: SpatialConv,
    norm2: PreparedNorm,
    /// The 1×1 conv's bias plus its coordinate terms `[h·w, C]`, for the last map size.
    bias_map: Mutex<Option<([usize; 2], Vec<f32>)>>,
    device: Device,
}

/// Row matrices kept between calls, by geometry `(c_in, h, w, k, s, padding, frames)`. A
/// matrix is only ever refilled by the same geometry, so the zeros of its padding stay zero
/// and are written once; reusing them saves a zero-fill and fresh pages of up to 14 MB per
/// convolution.
/// At most [`Scratch::MAX_BYTES`] are kept; past that the buffers given back longest ago go
/// first (a geometry that is no longer used is not held for ever).
#[derive(Debug)]
pub struct Scratch {
    kept: Mutex<Vec<([usize; 8], TensorData)>>,
    max_bytes: usize,
}

impl Default for Scratch {
    fn default() -> Self {
        Self::new()
    }
}

impl Scratch {
    /// What a [`Scratch`] keeps at most: 4 GiB (an `official()` training step at batch 16
    /// keeps about 0.85 GB of row matrices, inference at batch 1 about 30 MB).
    pub const MAX_BYTES: usize = 4 << 30;

    /// No buffers yet.
    pub const fn new() -> Self {
        Self::with_max_bytes(Self::MAX_BYTES)
    }

    /// No buffers yet; at most `max_bytes` kept.
    pub const fn with_max_bytes(max_bytes: usize) -> Self {
        Self {
            kept: Mutex::new(Vec::new()),
            max_bytes,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<([usize; 8], TensorData)>> {
        self.kept.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub(crate) fn take(&self, key: [usize; 8]) -> Option<TensorData> {
        let mut kept = self.lock();
        let i = kept.iter().position(|(k, _)| *k == key)?;
        Some(kept.remove(i).1)
    }

    pub(crate) fn put(&self, key: [usize; 8], data: TensorData) {
        let mut kept = self.lock();
        kept.push((key, data));
        let bytes = |kept: &[([usize; 8], TensorData)]| -> usize {
            kept.iter().map(|(_, d)| d.as_bytes().len()).sum()
        };
        while bytes(&kept) > self.max_bytes {
            kept.remove(0);
        }
    }

    /// Bytes kept now.
    pub fn bytes(&self) -> usize {
        self.lock().iter().map(|(_, d)| d.as_bytes().len()).sum()
    }
}

/// Seconds of one stage of [`PreparedFilm::forward_profiled`], by kind of work.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    /// Building row matrices (and the layout changes at the ends), on the host.
    pub rows_s: f64,
    /// The matrix products on the device.
    pub matmul_s: f64,
    /// The fused bias / ReLU / GroupNorm / FiLM / residual passes, on the host.
    pub fused_s: f64,
}

impl StageTimes {
    /// All of it.
    pub fn total_s(&self) -> f64 {
        self.rows_s + self.matmul_s + self.fused_s
    }
}

/// Where [`PreparedFilm::forward_profiled`] spent its time, by stage.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FilmProfile {
    /// The stride-2 stem (and the image's layout change).
    pub stem: StageTimes,
    /// The FiLM residual blocks (and the generator).
    pub residual: StageTimes,
    /// The stride-2 deep convs (and the channel-major flatten).
    pub deep: StageTimes,
}

/// What a forward pass threads through its layers: the kept buffers and a stopwatch.
pub(crate) struct Pass<'a> {
    scratch: &'a Scratch,
    times: StageTimes,
    lap: Instant,
}

impl Pass<'_> {
    /// Seconds since the last lap.
    fn lap(&mut self) -> f64 {
        let now = Instant::now();
        let s = now.duration_since(self.lap).as_secs_f64();
        self.lap = now;
        s
    }
    pub(crate) fn rows(&mut self) {
        self.times.rows_s += self.lap();
    }
    pub(crate) fn matmul(&mut self) {
        self.times.matmul_s += self.lap();
    }

    /// The buffers kept between calls.
    pub(crate) fn scratch(&self) -> &Scratch {
        self.scratch
    }

    /// The times so far.
    pub(crate) fn times(&self) -> StageTimes {
        self.times
    }

    pub(crate) fn fused(&mut self) {
        self.times.fused_s += self.lap();
    }
}

/// [`FilmNetwork`] with its weights prepared for [`PreparedFilm::forward`].
#[derive(Debug)]
pub struct PreparedFilm {
    generator: Linear,
    channels: usize,
    stem: Vec<PreparedBlock>,
    residual: Vec<PreparedResidual>,
    deep: Vec<PreparedBlock>,
    device: Device,
    scratch: Scratch,
}

pub(crate) fn host<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, String> {
    t.into_data()
        .try_into_vec_as::<f32>()
        .map_err(|e| format!("reading weights to the host: {e:?}"))
}

/// The f32 values of host data (all data here is f32 by construction).
pub(crate) fn values(data: &TensorData) -> &[f32] {
    data.as_slice::<f32>().expect("host activations are f32")
}

pub(crate) fn values_mut(data: &mut TensorData) -> &mut [f32] {
    data.as_mut_slice::<f32>()
        .expect("host activations are f32")
}

/// Positions per parallel task of the per-position passes: fixed, so sums are taken in the
/// same order on every run whatever the threads do.
pub(crate) const ROWS_PER_TASK: usize = 64;

/// `Ok` for a dense (one group), undilated convolution, else an error naming what it is.
pub(crate) fn dense_undilated(conv: &Conv2d) -> Result<(), String> {
    if conv.dilation != [1, 1] || conv.groups != 1 {
        return Err(format!(
            "dilation {:?}, groups {}: only dense undilated convolutions",
            conv.dilation, conv.groups
        ));
    }
    Ok(())
}

/// A convolution's bias on the host, zeros when it has none.
pub(crate) fn bias_or_zeros(conv: &Conv2d) -> Result<Vec<f32>, String> {
    match &conv.bias {
        Some(b) => host(b.val()),
        None => Ok(vec![0.0; conv.weight.val().dims()[0]]),
    }
}

/// A convolution's zero padding `[before, after]`, equal on both axes.
pub(crate) fn padding(conv: &Conv2d) -> Result<[usize; 2], String> {
    match conv.padding {
        PaddingConfig2d::Explicit(t, l, b, r) if t == l && b == r => Ok([t, b]),
        PaddingConfig2d::Valid => Ok([0, 0]),
        ref p => Err(format!("padding {p:?} differs between the axes")),
    }
}

/// Maps `[C, n]` (channel-major, PyTorch's) → `[n, C]` (channels last), for `c` channels.
pub fn channels_last(chw: &[f32], c: usize) -> Vec<f32> {
    let n = chw.len() / c.max(1);
    (0..n * c).map(|i| chw[(i % c) * n + i / c]).collect()
}

/// Maps `[n, C]` (channels last) → `[C, n]` (channel-major), for `c` channels.
pub fn channel_major(hwc: &[f32], c: usize) -> Vec<f32> {
    let n = hwc.len() / c.max(1);
    (0..n * c).map(|i| hwc[(i % n) * c + i / n]).collect()
}

impl PreparedConv {
    /// Weights from which a convolution also keeps its matrix for [`ThinProduct`] (4 MiB):
    /// in `official()` the last three stride-2 convs (1.2 M, 4.7 M and 9.4 M values, 61 MB
    /// kept twice), in `tiny()` none.
    pub const THIN_MIN_WEIGHTS: usize = 1 << 20;

    /// Output positions up to which such a convolution takes [`ThinProduct`] instead of the
    /// general product: at 224×224 `official()`'s last three convs have 49, 16 and 4. In the
    /// whole forward the four deep convs took 7.1–7.4 ms with the general product, 5.1–5.4
    /// with the last two thin, 4.8–5.3 with the last three (docs/speed.md).
    pub const THIN_MAX_ROWS: usize = 64;

    /// Prepares `conv`: square kernel, equal strides, explicit padding equal on both axes
    /// (before may differ from after), no dilation or groups (every dense convolution of the
    /// FiLM network and of EfficientNet), else an error naming what differs.
    pub fn new(conv: &Conv2d) -> Result<Self, crate::CpuError> {
        Self::build(conv).map_err(crate::CpuError::Layer)
    }

    /// [`PreparedConv::new`] with the error as text, for the callers inside this crate.
    pub(crate) fn build(conv: &Conv2d) -> Result<Self, String> {
        let [c_out, c_in, kh, kw] = conv.weight.val().dims();
        let padding = padding(conv)?;
        if kh != kw || conv.stride[0] != conv.stride[1] || conv.stride[0] == 0 {
            return Err(format!(
                "kernel {kh}×{kw} with stride {:?}: only square kernels and equal strides",
                conv.stride
            ));
        }
        dense_undilated(conv)?;
        let bias = bias_or_zeros(conv)?;
        // OIHW → (c, i, j) × O, materialised once. The reduction keeps PyTorch's order over
        // (c, i, j): with taps first, (i, j, c), the official fixture's features drift 2.5e-4
        // from the float64 reference instead of 9e-5 (its 3×3 sums cancel ~35×).
        let ihwo = host(conv.weight.val().permute([1, 2, 3, 0]))?;
        Ok(Self::from_matrix(
            ihwo,
            bias,
            [c_in, c_out, kh, conv.stride[0]],
            padding,
            &conv.weight.val().device(),
        ))
    }

    /// From the `[c_in·k², c_out]` matrix (rows `(c, i, j)`) on the host.
    pub(crate) fn from_matrix(
        matrix: Vec<f32>,
        bias: Vec<f32>,
        [c_in, c_out, kernel, stride]: [usize; 4],
        padding: [usize; 2],
        device: &Device,
    ) -> Self {
        let k = kernel * kernel * c_in;
        let thin = (matrix.len() >= Self::THIN_MIN_WEIGHTS)
            .then(|| ThinProduct::build(&matrix, [k, c_out]).ok())
            .flatten();
        let weight = Tensor::<2>::from_data(TensorData::new(matrix, [k, c_out]), device);
        Self {
            weight,
            thin,
            bias,
            c_in,
            c_out,
            kernel,
            stride,
            padding,
        }
    }

    /// This convolution keeping its matrix for [`ThinProduct`] whatever its size (taken for
    /// at most [`PreparedConv::THIN_MAX_ROWS`] positions per frame): for EfficientNet's 1×1
    /// convs, whose maps shrink to 6² and 3² positions per frame at 96² (a robot's tick
    /// encodes one frame). There the general product's fixed costs outweigh the arithmetic; the thin
    /// product made the prepared encoder 1.11–1.21× faster for one frame and 1.02–1.05× for
    /// two, in the same runs (docs/speed.md), for 12.6 MB more memory in `official_col()`.
    pub(crate) fn with_thin_product(mut self) -> Result<Self, String> {
        if self.thin.is_none() {
            let matrix = host(self.weight.clone())?;
            let [k, n] = self.weight.dims();
            self.thin = Some(ThinProduct::build(&matrix, [k, n])?);
        }
        Ok(self)
    }

    /// Output side for an input side.
    pub fn output_side(&self, side: usize) -> usize {
        (side + self.padding[0] + self.padding[1] - self.kernel) / self.stride + 1
    }

    /// `x`: `[h·w, c_in]` (channels last) → `[h_o·w_o, c_out]` without the bias (host
    /// data), with `(h_o, w_o)`; `buffers` keeps the row matrix for the next call.
    pub fn forward(
        &self,
        x: &[f32],
        [h, w]: [usize; 2],
        buffers: &Scratch,
    ) -> (TensorData, [usize; 2]) {
        self.forward_with(x, [h, w], 1, &mut Pass::new(buffers))
    }

    /// The bias, per output channel.
    pub fn bias(&self) -> &[f32] {
        &self.bias
    }

    /// Input channels.
    pub fn c_in(&self) -> usize {
        self.c_in
    }

    /// `x`: `frames` maps `[frames·h·w, c_in]` → `[frames·h_o·w_o, c_out]`, one product.
    pub(crate) fn forward_with(
        &self,
        x: &[f32],
        hw: [usize; 2],
        frames: usize,
        pass: &mut Pass,
    ) -> (TensorData, [usize; 2]) {
        self.forward_from(x, hw, frames, Layout::ChannelsLast, pass)
    }

    /// [`PreparedConv::forward_with`] for `frames` channel-major images `[frames, c_in, h,
    /// w]` (PyTorch's layout, as images arrive): the same rows, built without first moving
    /// the image channels last.
    pub(crate) fn forward_channel_major(
        &self,
        x: &[f32],
        hw: [usize; 2],
        frames: usize,
        pass: &mut Pass,
    ) -> (TensorData, [usize; 2]) {
        self.forward_from(x, hw, frames, Layout::ChannelMajor, pass)
    }

    fn forward_from(
        &self,
        x: &[f32],
        [h, w]: [usize; 2],
        frames: usize,
        layout: Layout,
        pass: &mut Pass,
    ) -> (TensorData, [usize; 2]) {
        let (k, s, [p, q]) = (self.kernel, self.stride, self.padding);
        let (ho, wo) = (self.output_side(h), self.output_side(w));
        let n = frames * ho * wo;
        if k == 1 && s == 1 && p == 0 && q == 0 && layout == Layout::ChannelsLast {
            // The input is its own row matrix.
            let (y, _) = self.multiply(TensorData::new(x.to_vec(), [x.len()]), n);
            pass.matmul();
            return (y, [ho, wo]);
        }
        let key = [self.c_in, h, w, k, s, p, q, frames];
        let len = n * k * k * self.c_in;
        let mut rows = pass
            .scratch
            .take(key)
            .unwrap_or_else(|| TensorData::new(vec![0.0f32; len], [len]));
        let frame_rows = values_mut(&mut rows).chunks_mut(len / frames);
        for (f, out) in frame_rows.enumerate() {
            let x = &x[f * h * w * self.c_in..][..h * w * self.c_in];
            match layout {
                Layout::ChannelsLast => im2row_into(x, [h, w, self.c_in], k, s, [p, q], out),
                Layout::ChannelMajor => {
                    im2row_channel_major_into(x, [self.c_in, h, w], k, s, [p, q], out)
                }
            }
        }
        pass.rows();
        let (y, rows) = self.multiply(rows, n);
        pass.matmul();
        pass.scratch.put(key, rows);
        (y, [ho, wo])
    }

    /// `rows × weight` for `rows` `[n, c_in·k²]` (any shape of that length): the product
    /// `[n, c_out]`, and `rows` back for reuse.
    pub(crate) fn multiply(&self, rows: TensorData, n: usize) -> (TensorData, TensorData) {
        self.multiply_frames(rows, n, 1)
    }

    /// [`PreparedConv::multiply`] for `frames` maps stacked in `rows`, the thin product
    /// chosen by the positions of one map: each row's sums run in the same order whatever
    /// the number of rows in either product, so a frame's output then does not depend on
    /// how many frames share the call (a kept history token equals a recomputed one).
    pub(crate) fn multiply_frames(
        &self,
        rows: TensorData,
        n: usize,
        frames: usize,
    ) -> (TensorData, TensorData) {
        let per_frame = n / frames.max(1);
        if let Some(thin) = self
            .thin
            .as_ref()
            .filter(|_| per_frame <= Self::THIN_MAX_ROWS)
        {
            let y = thin.multiply(&values(&rows)[..n * thin.dims()[0]], n);
            return (TensorData::new(y, [n, self.c_out]), rows);
        }
        let (bytes, _, dtype) = rows.into_parts();
        let rows = TensorData::from_bytes(bytes, [n, self.kernel.pow(2) * self.c_in], dtype);
        let rows = Tensor::<2>::from_data(rows, &self.weight.device());
        let y = rows.clone().matmul(self.weight.clone()).into_data();
        (y, rows.into_data())
    }
}

impl PreparedNorm {
    /// The per-channel shift.
    pub(crate) fn beta(&self) -> &[f32] {
        &self.beta
    }

    /// Channels it normalises.
    pub(crate) fn channels(&self) -> usize {
        self.gamma.len()
    }

    pub(crate) fn new(norm: &GroupNorm) -> Result<Self, String> {
        Ok(Self {
            gamma: host(norm.gamma.val())?,
            beta: host(norm.beta.val())?,
            groups: norm.num_groups,
            epsilon: norm.epsilon,
        })
    }

    /// In place on `y` `[n, C]` (channels last), `v ← v + bias[c]` (then ReLU when `relu`),
    /// and per channel the `(mean, γ/σ)` of the result's group.
    pub(crate) fn add_bias_and_stats(
        &self,
        y: &mut [f32],
        bias: &[f32],
        relu: bool,
    ) -> (Vec<f32>, Vec<f32>) {
        let c = self.gamma.len();
        let per_group = c / self.groups;
        // Values per group.
        let n = (y.len() / c * per_group) as f64;
        let sums = per_task_sums(y.par_chunks_mut(ROWS_PER_TASK * c).map(|rows| {
            vectorised(GroupSums {
                rows,
                shift: bias,
                relu,
                groups: self.groups,
            })
        }));
        let mean: Vec<f32> = sums.into_iter().map(|s| (s / n) as f32).collect();
        let var = per_task_sums(y.par_chunks(ROWS_PER_TASK * c).map(|rows| {
            vectorised(GroupSquares {
                rows,
                mean: &mean,
                channels: c,
            })
        }));
        let mean_c = (0..c).map(|ch| mean[ch / per_group]).collect();
        let scale_c = (0..c)
            .map(|ch| {
                let inv_std = 1.0 / (var[ch / per_group] / n + self.epsilon).sqrt();
                self.gamma[ch] * inv_std as f32
            })
            .collect();
        (mean_c, scale_c)
    }

    /// [`PreparedNorm::add_bias_and_stats`] without ReLU, summed in another order so that
    /// every pass vectorises across the channels: per channel in f32 over one task's
    /// [`ROWS_PER_TASK`] positions, then in f64 over tasks and over a group's channels. The
    /// FiLM network keeps the order of `add_bias_and_stats` (module docs: the `lelan` parity
    /// fixture sits lower with it); EfficientNet's share of the `lelan_col` outputs is at the
    /// 1e-6 level either way.
    pub(crate) fn add_bias_and_stats_by_channel(
        &self,
        y: &mut [f32],
        bias: &[f32],
    ) -> (Vec<f32>, Vec<f32>) {
        let c = self.gamma.len();
        let per_group = c / self.groups;
        let n = (y.len() / c * per_group) as f64;
        let by_group = |per_channel: Vec<f64>| -> Vec<f64> {
            per_channel
                .chunks(per_group)
                .map(|g| g.iter().sum())
                .collect()
        };
        let sums = per_task_sums(y.par_chunks_mut(ROWS_PER_TASK * c).map(|rows| {
            vectorised(ChannelSums {
                rows,
                shift: bias,
                square: false,
            })
        }));
        let mean_c: Vec<f32> = by_group(sums)
            .into_iter()
            .flat_map(|s| std::iter::repeat_n((s / n) as f32, per_group))
            .collect();
        let squares = per_task_sums(y.par_chunks_mut(ROWS_PER_TASK * c).map(|rows| {
            vectorised(ChannelSums {
                rows,
                shift: &mean_c,
                square: true,
            })
        }));
        let inv_std: Vec<f64> = by_group(squares)
            .into_iter()
            .map(|v| 1.0 / (v / n + self.epsilon).sqrt())
            .collect();
        let scale_c = (0..c)
            .map(|ch| self.gamma[ch] * inv_std[ch / per_group] as f32)
            .collect();
        (mean_c, scale_c)
    }
}

/// Per channel over rows `[r, C]`: with `square` false, `v ← v + shift[c]` in place and the
/// sum of the results; with `square` true, `Σ (v − shift[c])²` (rows unchanged). Summed in f32
/// in row order, returned in f64.
struct ChannelSums<'a> {
    rows: &'a mut [f32],
    shift: &'a [f32],
    square: bool,
}

impl WithSimd for ChannelSums<'_> {
    type Output = Vec<f64>;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> Vec<f64> {
        let mut acc = vec![0.0f32; self.shift.len()];
        for row in self.rows.chunks_mut(self.shift.len()) {
            if self.square {
                for ((a, v), m) in acc.iter_mut().zip(row.iter()).zip(self.shift) {
                    *a += (v - m) * (v - m);
                }
            } else {
                for ((a, v), b) in acc.iter_mut().zip(row.iter_mut()).zip(self.shift) {
                    *v += b;
                    *a += *v;
                }
            }
        }
        acc.into_iter().map(f64::from).collect()
    }
}

/// [`add_bias_and_group_sums`] over the rows `[r, C]` of one task, into fresh sums.
struct GroupSums<'a> {
    rows: &'a mut [f32],
    shift: &'a [f32],
    relu: bool,
    groups: usize,
}

impl WithSimd for GroupSums<'_> {
    type Output = Vec<f64>;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> Vec<f64> {
        let mut acc = vec![0.0f64; self.groups];
        for row in self.rows.chunks_mut(self.shift.len()) {
            add_bias_and_group_sums(row, self.shift, self.relu, &mut acc);
        }
        acc
    }
}

/// [`add_group_squared_deviations`] over the rows `[r, C]` of one task, into fresh sums.
struct GroupSquares<'a> {
    rows: &'a [f32],
    mean: &'a [f32],
    channels: usize,
}

impl WithSimd for GroupSquares<'_> {
    type Output = Vec<f64>;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> Vec<f64> {
        let mut acc = vec![0.0f64; self.mean.len()];
        for row in self.rows.chunks(self.channels) {
            add_group_squared_deviations(row, self.mean, &mut acc);
        }
        acc
    }
}

/// On one channels-last row: `v ← v + bias[c]` (then ReLU when `relu`), and each group's sum
/// of the result (f32 within the group, in channel order) added to `sums` (one per group).
/// The bias pass and the sum are two loops over the group's channels, so that the first
/// vectorises (the sum, one chain of adds in a fixed order, cannot); the same bits as one.
#[inline(always)]
pub(crate) fn add_bias_and_group_sums(row: &mut [f32], bias: &[f32], relu: bool, sums: &mut [f64]) {
    let per_group = row.len() / sums.len();
    for ((s, vs), bs) in sums
        .iter_mut()
        .zip(row.chunks_mut(per_group))
        .zip(bias.chunks(per_group))
    {
        if relu {
            for (v, b) in vs.iter_mut().zip(bs) {
                *v = (*v + b).max(0.0);
            }
        } else {
            for (v, b) in vs.iter_mut().zip(bs) {
                *v += b;
            }
        }
        let mut sum = 0.0f32;
        for v in vs.iter() {
            sum += *v;
        }
        *s += sum as f64;
    }
}

/// Each group's `Σ (v − mean)²` over one channels-last row (f32 within the group) added to
/// `sums`.
#[inline(always)]
pub(crate) fn add_group_squared_deviations(row: &[f32], mean: &[f32], sums: &mut [f64]) {
    let per_group = row.len() / sums.len();
    for ((s, vs), m) in sums.iter_mut().zip(row.chunks(per_group)).zip(mean) {
        *s += vs.iter().map(|v| (v - m) * (v - m)).sum::<f32>() as f64;
    }
}

/// Runs `op` with the widest SIMD instructions of this CPU enabled (AVX-512, else AVX2 + FMA;
/// plain code elsewhere), so that its loops vectorise at that width: our own code is built for
/// baseline x86-64 (SSE2, 4 lanes), and the workspace forbids the `unsafe` of
/// `#[target_feature]`, so `pulp` chooses at run time. `op`'s `with_simd` and every function its
/// loop calls must be `#[inline(always)]`: what is not inlined into pulp's target-feature
/// function is built for SSE2 (a closure is not, measured). Nothing is fused or reordered by
/// this (Rust contracts no `a·b + c` into an FMA), so the results are the same bits on every
/// machine. Call it inside each parallel task: a rayon task is a function of its own.
#[inline(always)]
pub(crate) fn vectorised<Op: WithSimd>(op: Op) -> Op::Output {
    pulp::Arch::new().dispatch(op)
}

/// The sums of fixed tasks, added in task order (so every run sums alike).
pub(crate) fn per_task_sums(tasks: impl IndexedParallelIterator<Item = Vec<f64>>) -> Vec<f64> {
    let partial: Vec<Vec<f64>> = tasks.collect();
    let groups = partial.first().map_or(0, Vec::len);
    (0..groups)
        .map(|g| partial.iter().map(|p| p[g]).sum())
        .collect()
}

/// The row matrix of a convolution over a channels-last input `x` `[h·w, c]`: row
/// `(oy, ox)` holds at `(c, i, j)` the input at `(s·oy + i − p, s·ox + j − p)` of channel `c`
/// (0 outside). `[h_o·w_o, c·k²]`.
#[cfg(test)]
pub(crate) fn im2row(x: &[f32], [h, w, c]: [usize; 3], k: usize, s: usize, p: usize) -> Vec<f32> {
    let (ho, wo) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
    let mut rows = vec![0.0f32; ho * wo * k * k * c];
    im2row_into(x, [h, w, c], k, s, [p, p], &mut rows);
    rows
}

/// `[h_o, w_o, row width]` of a row matrix over an `h × w × c` input; panics when `rows_len`
/// is not that matrix's size.
fn row_geometry(
    [h, w, c]: [usize; 3],
    k: usize,
    s: usize,
    [p, q]: [usize; 2],
    rows_len: usize,
) -> [usize; 3] {
    let (ho, wo) = ((h + p + q - k) / s + 1, (w + p + q - k) / s + 1);
    let width = k * k * c;
    assert_eq!(rows_len, ho * wo * width, "row matrix of the wrong size");
    [ho, wo, width]
}

/// [`im2row`] into `rows`, writing only the taps inside the input: those outside must
/// already hold zeros.
/// `[p, q]`: zero padding before and after.
pub(crate) fn im2row_into(
    x: &[f32],
    [h, w, c]: [usize; 3],
    k: usize,
    s: usize,
    [p, q]: [usize; 2],
    rows: &mut [f32],
) {
    assert_eq!(x.len(), h * w * c, "input is not [{h}·{w}, {c}]");
    let [_, wo, width] = row_geometry([h, w, c], k, s, [p, q], rows.len());
    if k == 1 && s == 1 && p == 0 && q == 0 {
        rows.copy_from_slice(x);
        return;
    }
    // One task per output image row. Each position gathers its taps channels-last with
    // contiguous copies into `taps` [k², c] (zeros outside the input), then writes its row
    // transposed to (c, i, j) — contiguous writes, strided reads from an L1-sized buffer; the
    // other way round (strided writes into the row) cost 1.5–2× more.
    let kk = k * k;
    rows.par_chunks_mut(wo * width).enumerate().for_each_init(
        || vec![0.0f32; width],
        |taps, (oy, out_rows)| {
            for (ox, row) in out_rows.chunks_mut(width).enumerate() {
                for i in 0..k {
                    let y = oy * s + i;
                    for j in 0..k {
                        let xx = ox * s + j;
                        let dst = &mut taps[(i * k + j) * c..][..c];
                        if y < p || y - p >= h || xx < p || xx - p >= w {
                            dst.fill(0.0);
                        } else {
                            dst.copy_from_slice(&x[((y - p) * w + xx - p) * c..][..c]);
                        }
                    }
                }
                match kk {
                    9 => transpose_taps::<9>(taps, row, c),
                    25 => transpose_taps::<25>(taps, row, c),
                    _ => {
                        for (ch, out) in row.chunks_exact_mut(kk).enumerate() {
                            for (t, o) in out.iter_mut().enumerate() {
                                *o = taps[t * c + ch];
                            }
                        }
                    }
                }
            }
        },
    );
}

/// `taps` `[KK, c]` → `row` `[c, KK]`, with the tap count known to the compiler: four
/// channels at a time as 4×4 register transposes (`wide`, SSE on x86-64; 292 → 212 ns per
/// position for 128 channels and 9 taps), the channels and taps left over one by one. Only
/// moves values, so the rows are bit for bit those of a plain loop.
fn transpose_taps<const KK: usize>(taps: &[f32], row: &mut [f32], c: usize) {
    let blocks = c / 4;
    let (head, tail) = row.split_at_mut(blocks * 4 * KK);
    for (b, out) in head.chunks_exact_mut(4 * KK).enumerate() {
        let ch = 4 * b;
        let lanes =
            |t: usize| -> [f32; 4] { taps[t * c + ch..][..4].try_into().expect("four channels") };
        let full = KK / 4 * 4;
        for t0 in (0..full).step_by(4) {
            let columns = f32x4::transpose([
                f32x4::from(lanes(t0)),
                f32x4::from(lanes(t0 + 1)),
                f32x4::from(lanes(t0 + 2)),
                f32x4::from(lanes(t0 + 3)),
            ]);
            for (q, column) in columns.iter().enumerate() {
                out[q * KK + t0..][..4].copy_from_slice(&column.to_array());
            }
        }
        for t in full..KK {
            for (q, v) in lanes(t).into_iter().enumerate() {
                out[q * KK + t] = v;
            }
        }
    }
    for (i, out) in tail.chunks_exact_mut(KK).enumerate() {
        let ch = blocks * 4 + i;
        for (t, o) in out.iter_mut().enumerate() {
            *o = taps[t * c + ch];
        }
    }
}

/// [`im2row_into`] from a channel-major input `x` `[c, h, w]`: the same rows. For one channel
/// and kernel row the taps `j` are adjacent in `x`, so each row is `c·k` copies of `k` values
/// (`official()`'s 5×5 stem conv over the image: 15 copies per position instead of 25 gathers
/// of 3 values and a transpose).
pub(crate) fn im2row_channel_major_into(
    x: &[f32],
    [c, h, w]: [usize; 3],
    k: usize,
    s: usize,
    [p, q]: [usize; 2],
    rows: &mut [f32],
) {
    assert_eq!(x.len(), c * h * w, "input is not [{c}, {h}, {w}]");
    let [_, wo, width] = row_geometry([h, w, c], k, s, [p, q], rows.len());
    rows.par_chunks_mut(wo * width)
        .enumerate()
        .for_each(|(oy, out_rows)| {
            for (ox, row) in out_rows.chunks_mut(width).enumerate() {
                // Input columns x0 .. x0 + k, shifted by the padding; those outside are zero.
                let x0 = ox * s;
                let inside = x0 >= p && x0 + k <= w + p;
                for (ch, taps) in row.chunks_exact_mut(k * k).enumerate() {
                    for (i, out) in taps.chunks_exact_mut(k).enumerate() {
                        let y = oy * s + i;
                        if y < p || y - p >= h {
                            out.fill(0.0);
                            continue;
                        }
                        let line = &x[(ch * h + y - p) * w..][..w];
                        if inside {
                            out.copy_from_slice(&line[x0 - p..][..k]);
                        } else {
                            for (j, o) in out.iter_mut().enumerate() {
                                let xx = x0 + j;
                                *o = if xx < p || xx - p >= w {
                                    0.0
                                } else {
                                    line[xx - p]
                                };
                            }
                        }
                    }
                }
            }
        });
}

/// In place on `[n, C]`: `+ bias`, ReLU, GroupNorm.
fn bias_relu_group_norm(y: &mut [f32], bias: &[f32], norm: &PreparedNorm) {
    let c = bias.len();
    let (mean, scale) = norm.add_bias_and_stats(y, bias, true);
    y.par_chunks_mut(ROWS_PER_TASK * c).for_each(|rows| {
        vectorised(Affine {
            rows,
            mean: &mean,
            scale: &scale,
            beta: &norm.beta,
        })
    });
}

/// On rows `[r, C]` in place: `(v − mean)·scale + beta` per channel.
pub(crate) struct Affine<'a> {
    pub(crate) rows: &'a mut [f32],
    pub(crate) mean: &'a [f32],
    pub(crate) scale: &'a [f32],
    pub(crate) beta: &'a [f32],
}

impl WithSimd for Affine<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        for row in self.rows.chunks_mut(self.mean.len()) {
            for (((v, m), a), b) in row.iter_mut().zip(self.mean).zip(self.scale).zip(self.beta) {
                *v = (*v - m) * a + b;
            }
        }
    }
}

/// `relu(v + b)` in place, per value of two equal slices.
struct AddRelu<'a> {
    v: &'a mut [f32],
    b: &'a [f32],
}

impl WithSimd for AddRelu<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        for (v, b) in self.v.iter_mut().zip(self.b) {
            *v = (*v + b).max(0.0);
        }
    }
}

/// A residual block's closing pass on rows `[r, C]`: `relu(a·(v − mean) + b) + identity`.
struct FilmClose<'a> {
    rows: &'a mut [f32],
    identity: &'a [f32],
    mean: &'a [f32],
    a: &'a [f32],
    b: &'a [f32],
}

impl WithSimd for FilmClose<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let c = self.mean.len();
        for (row, id) in self.rows.chunks_mut(c).zip(self.identity.chunks(c)) {
            for ((((v, i), m), a), b) in row
                .iter_mut()
                .zip(id)
                .zip(self.mean)
                .zip(self.a)
                .zip(self.b)
            {
                *v = ((*v - m) * a + b).max(0.0) + i;
            }
        }
    }
}

impl PreparedBlock {
    fn new(block: &ConvReluNorm) -> Result<Self, String> {
        Ok(Self {
            conv: PreparedConv::build(&block.conv)?,
            norm: PreparedNorm::new(&block.norm)?,
        })
    }

    fn forward(&self, x: &[f32], hw: [usize; 2], pass: &mut Pass) -> (TensorData, [usize; 2]) {
        let (y, hw) = self.conv.forward_with(x, hw, 1, pass);
        (self.norm(y, pass), hw)
    }

    /// [`PreparedBlock::forward`] on a channel-major image `[c_in, h, w]`.
    fn forward_channel_major(
        &self,
        x: &[f32],
        hw: [usize; 2],
        pass: &mut Pass,
    ) -> (TensorData, [usize; 2]) {
        let (y, hw) = self.conv.forward_channel_major(x, hw, 1, pass);
        (self.norm(y, pass), hw)
    }

    fn norm(&self, mut y: TensorData, pass: &mut Pass) -> TensorData {
        bias_relu_group_norm(values_mut(&mut y), &self.conv.bias, &self.norm);
        pass.fused();
        y
    }
}

impl PreparedResidual {
    fn new(
        block: &lelan_model::vision::FilmResidualBlock,
        options: PrepareOptions,
    ) -> Result<Self, String> {
        let [c, c2, _, _] = block.conv1.weight.val().dims();
        if c2 != c + 2 {
            return Err(format!(
                "residual 1×1 conv takes {c2} channels, expected {c} + 2 coordinates"
            ));
        }
        let w = host(block.conv1.weight.val().reshape([c, c + 2]))?;
        let coords = |k: usize| (0..c).map(|o| w[o * (c + 2) + k]).collect();
        let features = (0..c * c).map(|i| w[(i % c) * (c + 2) + i / c]).collect();
        let bias = bias_or_zeros(&block.conv1)?;
        let device = block.conv1.weight.val().device();
        Ok(Self {
            conv1: PreparedConv::from_matrix(features, bias, [c, c, 1, 1], [0, 0], &device),
            conv1_coords: [coords(c), coords(c + 1)],
            conv2: SpatialConv::new(&block.conv2, options)?,
            norm2: PreparedNorm::new(&block.norm2)?,
            bias_map: Mutex::new(None),
            device,
        })
    }

    /// `b1[o] + W1[o, coord_x]·coord_x[p] + W1[o, coord_y]·coord_y[p]`, `[h·w, C]`.
    fn coordinate_bias(&self, [h, w]: [usize; 2]) -> Vec<f32> {
        let c = self.conv1.c_out;
        let maps =
            lelan_model::vision::coordinate_maps(1, h, w, &self.device, burn::tensor::DType::F32);
        let cx = host(maps.0.flatten::<1>(0, 3)).expect("coordinates are f32");
        let cy = host(maps.1.flatten::<1>(0, 3)).expect("coordinates are f32");
        let mut map = Vec::with_capacity(h * w * c);
        for (x, y) in cx.iter().zip(cy) {
            for o in 0..c {
                map.push(
                    self.conv1.bias[o] + self.conv1_coords[0][o] * x + self.conv1_coords[1][o] * y,
                );
            }
        }
        map
    }

    /// `x`: `[h·w, C]` → same; `film`: scale and shift `[C]` each.
    fn forward(
        &self,
        x: TensorData,
        hw: [usize; 2],
        film: [&[f32]; 2],
        pass: &mut Pass,
    ) -> TensorData {
        let c = self.conv1.c_out;
        let n = hw[0] * hw[1];
        let mut cached = self.bias_map.lock().unwrap_or_else(|e| e.into_inner());
        if cached.as_ref().is_none_or(|(size, _)| *size != hw) {
            *cached = Some((hw, self.coordinate_bias(hw)));
        }
        let bias_map = &cached.as_ref().expect("just filled").1;
        pass.fused();
        let (mut identity, _) = self.conv1.multiply(x, n);
        pass.matmul();
        values_mut(&mut identity)
            .par_chunks_mut(ROWS_PER_TASK * c)
            .zip(bias_map.par_chunks(ROWS_PER_TASK * c))
            .for_each(|(v, b)| vectorised(AddRelu { v, b }));
        drop(cached);
        let identity = values(&identity);
        pass.fused();
        let (mut y, _) = self.conv2.forward_with(identity, hw, pass);
        let y_values = values_mut(&mut y);
        let (mean, scale) = self
            .norm2
            .add_bias_and_stats(y_values, self.conv2.bias(), false);
        // relu(((y − μ)·γ/σ + β)·scale + shift) + identity, per channel a·(y − μ) + b.
        let [film_scale, film_shift] = film;
        let a: Vec<f32> = (0..c).map(|o| scale[o] * film_scale[o]).collect();
        let b: Vec<f32> = (0..c)
            .map(|o| self.norm2.beta[o] * film_scale[o] + film_shift[o])
            .collect();
        y_values
            .par_chunks_mut(ROWS_PER_TASK * c)
            .zip(identity.par_chunks(ROWS_PER_TASK * c))
            .for_each(|(rows, identity)| {
                vectorised(FilmClose {
                    rows,
                    identity,
                    mean: &mean,
                    a: &a,
                    b: &b,
                })
            });
        pass.fused();
        y
    }
}

/// Prepares a [`FilmNetwork`] for inference on a CPU device (module docs).
pub trait PrepareFilm {
    /// This network with its weights prepared for fast inference on a CPU device; errors name
    /// a layer that cannot be prepared.
    fn prepare(&self) -> Result<PreparedFilm, CpuError> {
        self.prepare_with(PrepareOptions::default())
    }

    /// [`PrepareFilm::prepare`] with `options`.
    fn prepare_with(&self, options: PrepareOptions) -> Result<PreparedFilm, CpuError>;
}

impl PrepareFilm for FilmNetwork {
    fn prepare_with(&self, options: PrepareOptions) -> Result<PreparedFilm, CpuError> {
        if self.stem.is_empty() {
            return Err(CpuError::layer(
                "a FiLM network without stem convs: nothing takes the image",
            ));
        }
        let blocks = |bs: &[ConvReluNorm]| -> Result<Vec<PreparedBlock>, String> {
            bs.iter().map(PreparedBlock::new).collect()
        };
        Ok(PreparedFilm {
            generator: self.generator.clone(),
            channels: self.channels,
            stem: blocks(&self.stem)?,
            residual: self
                .residual
                .iter()
                .map(|b| PreparedResidual::new(b, options))
                .collect::<Result<_, _>>()?,
            deep: blocks(&self.deep)?,
            device: self.generator.weight.val().device(),
            scratch: Scratch::default(),
        })
    }
}

impl PreparedFilm {
    /// As [`FilmNetwork::forward`]: `image` `[batch, 3, H, W]`, `text` `[batch, text_dim]` →
    /// `[batch, feature_dim]` (channel-major, as the module flattens), on the network's device.
    pub fn forward(&self, image: Tensor<4>, text: Tensor<2>) -> Tensor<2> {
        self.forward_profiled(image, text).0
    }

    /// [`PreparedFilm::forward`], and where its time went (summed over the batch).
    pub fn forward_profiled(&self, image: Tensor<4>, text: Tensor<2>) -> (Tensor<2>, FilmProfile) {
        let [_, channels, _, _] = image.dims();
        assert_eq!(
            channels, 3,
            "FiLM network takes RGB images, got {channels} channels"
        );
        // On a pool thread, so that the many short parallel loops below run where they are
        // called instead of each being handed over from outside the pool.
        rayon::scope(|_| self.forward_in_pool(image, text))
    }

    fn forward_in_pool(&self, image: Tensor<4>, text: Tensor<2>) -> (Tensor<2>, FilmProfile) {
        let [batch, _, h, w] = image.dims();
        let mut profile = FilmProfile::default();
        let mut pass = Pass::new(&self.scratch);
        // [batch, blocks·2·C]: per block, C scales then C shifts (FilmNetwork::film_parameters).
        let film = self.generator.forward(text).into_data();
        pass.matmul();
        profile.residual = std::mem::take(&mut pass.times);
        let pixels = image.into_data();
        let (film, pixels) = (values(&film), values(&pixels));
        let per_sample = self.residual.len() * 2 * self.channels;
        let mut features = Vec::new();
        for b in 0..batch {
            let x = &pixels[b * 3 * h * w..][..3 * h * w];
            let film = &film[b * per_sample..][..per_sample];
            features.extend(self.sample(x, [h, w], film, &mut pass, &mut profile));
        }
        let dim = features.len() / batch.max(1);
        let features = Tensor::from_data(TensorData::new(features, [batch, dim]), &self.device);
        (features, profile)
    }

    /// One sample: `[3, h, w]` and its FiLM parameters `[blocks, 2, C]` → channel-major
    /// features.
    fn sample(
        &self,
        image: &[f32],
        [h, w]: [usize; 2],
        film: &[f32],
        pass: &mut Pass,
        profile: &mut FilmProfile,
    ) -> Vec<f32> {
        let add = |stage: &mut StageTimes, pass: &mut Pass| {
            let t = std::mem::take(&mut pass.times);
            stage.rows_s += t.rows_s;
            stage.matmul_s += t.matmul_s;
            stage.fused_s += t.fused_s;
        };
        let (first, rest) = self
            .stem
            .split_first()
            .expect("prepare_with refuses an empty stem");
        let (mut x, mut hw) = first.forward_channel_major(image, [h, w], pass);
        for block in rest {
            (x, hw) = block.forward(values(&x), hw, pass);
        }
        add(&mut profile.stem, pass);
        let c = self.channels;
        for (i, block) in self.residual.iter().enumerate() {
            let p = &film[i * 2 * c..][..2 * c];
            x = block.forward(x, hw, [&p[..c], &p[c..]], pass);
        }
        add(&mut profile.residual, pass);
        for block in &self.deep {
            (x, hw) = block.forward(values(&x), hw, pass);
        }
        let f = values(&x);
        let features = channel_major(f, f.len() / (hw[0] * hw[1]).max(1));
        pass.rows();
        add(&mut profile.deep, pass);
        features
    }
}

impl<'a> Pass<'a> {
    pub(crate) fn new(scratch: &'a Scratch) -> Self {
        Self {
            scratch,
            times: StageTimes::default(),
            lap: Instant::now(),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use burn::tensor::Distribution;
    use lelan_model::vision::FilmNetworkConfig;

    fn relative(a: &[f32], b: &[f32]) -> f64 {
        let (mut d, mut t) = (0.0f64, 0.0f64);
        for (x, y) in a.iter().zip(b) {
            d += (*x as f64 - *y as f64).powi(2);
            t += (*y as f64).powi(2);
        }
        (d / t).sqrt()
    }

    /// Gives a GroupNorm a non-trivial affine map, so that the fused passes' γ and β terms
    /// are checked.
    #[test]
    fn scratch_keeps_at_most_its_bytes_and_drops_the_oldest_first() {
        let buffer = |v: f32| TensorData::new(vec![v; 256], [256]); // 1 KiB each
        let scratch = Scratch::with_max_bytes(2048);
        scratch.put([1; 8], buffer(1.0));
        scratch.put([2; 8], buffer(2.0));
        assert_eq!(scratch.bytes(), 2048);
        scratch.put([3; 8], buffer(3.0));
        assert_eq!(scratch.bytes(), 2048, "one buffer had to go");
        assert!(scratch.take([1; 8]).is_none(), "the oldest went");
        let two = scratch.take([2; 8]).expect("kept");
        assert_eq!(two.as_slice::<f32>().expect("f32")[0], 2.0);
        assert!(scratch.take([3; 8]).is_some());
        assert_eq!(scratch.bytes(), 0);
    }

    pub(crate) fn randomise_affine(norm: &mut GroupNorm) {
        let device = norm.gamma.val().device();
        let [ch] = norm.gamma.val().dims();
        let random = |d| burn::module::Param::from_tensor(Tensor::random([ch], d, &device));
        norm.gamma = random(Distribution::Uniform(0.5, 1.5));
        norm.beta = random(Distribution::Normal(0.0, 0.3));
    }

    #[test]
    fn both_group_norm_statistics_match_a_float64_reference() {
        // Three whole tasks and a partial one, 48 channels in 3 groups of 16, values far from
        // zero (so the variance cancels as GroupNorm's does).
        let (n, c, groups) = (ROWS_PER_TASK * 3 + 7, 48, 3);
        let norm = PreparedNorm {
            gamma: (0..c).map(|i| 0.5 + i as f32 * 0.01).collect(),
            beta: vec![0.0; c],
            groups,
            epsilon: 1e-5,
        };
        let bias: Vec<f32> = (0..c).map(|i| (i as f32 * 0.3).sin()).collect();
        let x: Vec<f32> = (0..n * c)
            .map(|i| 3.0 + 2.0 * (i as f32 * 0.737).sin())
            .collect();
        let shifted: Vec<f32> = x.iter().enumerate().map(|(i, v)| v + bias[i % c]).collect();
        let per_group = c / groups;
        for by_channel in [false, true] {
            let mut y = x.clone();
            let (mean, scale) = if by_channel {
                norm.add_bias_and_stats_by_channel(&mut y, &bias)
            } else {
                norm.add_bias_and_stats(&mut y, &bias, false)
            };
            assert!(
                y.iter()
                    .zip(&shifted)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
            for ch in 0..c {
                let g = ch / per_group;
                let values: Vec<f64> = shifted
                    .chunks(c)
                    .flat_map(|row| row[g * per_group..][..per_group].iter().map(|&v| v as f64))
                    .collect();
                let mu = values.iter().sum::<f64>() / values.len() as f64;
                let var =
                    values.iter().map(|v| (v - mu).powi(2)).sum::<f64>() / values.len() as f64;
                let want_scale = norm.gamma[ch] as f64 / (var + norm.epsilon).sqrt();
                let e_mean = (mean[ch] as f64 - mu).abs() / mu.abs();
                let e_scale = (scale[ch] as f64 - want_scale).abs() / want_scale;
                assert!(
                    e_mean < 1e-6 && e_scale < 1e-6,
                    "by channel {by_channel}, channel {ch}: mean error {e_mean:e}, scale {e_scale:e}"
                );
            }
        }
    }

    #[test]
    fn simd_dispatched_passes_give_the_bits_of_the_plain_loops() {
        // 40 channels (two AVX-512 vectors and a half), 70 rows.
        let (c, n) = (40, 70);
        let x: Vec<f32> = (0..n * c).map(|i| (i as f32 * 0.37).sin() * 3.0).collect();
        let id: Vec<f32> = (0..n * c).map(|i| (i as f32 * 0.11).cos()).collect();
        let [mean, scale, beta]: [Vec<f32>; 3] =
            [0.7f32, 1.3, 2.9].map(|f| (0..c).map(|ch| (ch as f32 * f).sin()).collect());
        let mut affine = x.clone();
        vectorised(Affine {
            rows: &mut affine,
            mean: &mean,
            scale: &scale,
            beta: &beta,
        });
        let mut close = x.clone();
        vectorised(FilmClose {
            rows: &mut close,
            identity: &id,
            mean: &mean,
            a: &scale,
            b: &beta,
        });
        for (i, v) in x.iter().enumerate() {
            let ch = i % c;
            let z = (v - mean[ch]) * scale[ch] + beta[ch];
            assert_eq!(affine[i].to_bits(), z.to_bits(), "affine, value {i}");
            assert_eq!(
                close[i].to_bits(),
                (z.max(0.0) + id[i]).to_bits(),
                "close, value {i}"
            );
        }
    }

    #[test]
    fn im2row_matches_burn_unfold_for_odd_sizes() {
        let device = Device::flex();
        for ([c, h, w], k, s, p) in [
            ([3, 17, 12], 5, 2, 2),
            ([4, 9, 14], 3, 2, 1),
            ([2, 7, 5], 3, 1, 1),
            ([3, 8, 11], 3, 2, 0),
            ([5, 6, 6], 1, 1, 0),
            ([2, 5, 4], 3, 3, 1),
            // Four-channel blocks and a left-over channel, with 9 and 25 taps.
            ([9, 7, 6], 3, 1, 1),
            ([13, 9, 8], 5, 2, 2),
        ] {
            let x = Tensor::<4>::random([1, c, h, w], Distribution::Normal(0.0, 1.0), &device);
            let host_x = x.clone().into_data().try_into_vec_as::<f32>().expect("f32");
            let stock = burn::tensor::module::unfold4d(
                x.pad(
                    [(0, 0), (0, 0), (p, p), (p, p)],
                    burn::tensor::ops::PadMode::Constant(0.0),
                ),
                [k, k],
                burn::tensor::ops::UnfoldOptions::new([s, s], [0, 0], [1, 1]),
            )
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("f32");
            // Ours is channels last in and transposed out: positions × (c, i, j).
            let ours = im2row(&channels_last(&host_x, c), [h, w, c], k, s, p);
            let (n, width) = (stock.len() / (c * k * k), c * k * k);
            for pos in 0..n {
                for ch in 0..c {
                    for tap in 0..k * k {
                        assert_eq!(
                            ours[pos * width + ch * k * k + tap],
                            stock[(ch * k * k + tap) * n + pos],
                            "[{c}, {h}, {w}] k{k} s{s} p{p}: position {pos}, channel {ch}, tap {tap}"
                        );
                    }
                }
            }
            // From the channel-major input directly: the same rows.
            let mut from_chw = vec![f32::NAN; ours.len()];
            im2row_channel_major_into(&host_x, [c, h, w], k, s, [p, p], &mut from_chw);
            assert_eq!(
                from_chw, ours,
                "[{c}, {h}, {w}] k{k} s{s} p{p} channel-major"
            );
        }
    }

    /// With padding that differs before and after (EfficientNet's "same"), the rows from a
    /// channel-major input are those from the same input channels last.
    #[test]
    fn channel_major_rows_equal_channels_last_rows_with_uneven_padding() {
        for ([c, h, w], k, s, pq) in [
            ([3, 9, 7], 3, 2, [0, 1]),
            ([2, 10, 13], 5, 2, [1, 2]),
            ([3, 4, 5], 3, 1, [2, 0]),
        ] {
            let x: Vec<f32> = (0..c * h * w).map(|i| i as f32 + 1.0).collect();
            let [p, q] = pq;
            let (ho, wo) = ((h + p + q - k) / s + 1, (w + p + q - k) / s + 1);
            let mut last = vec![0.0; ho * wo * c * k * k];
            im2row_into(&channels_last(&x, c), [h, w, c], k, s, pq, &mut last);
            let mut major = vec![f32::NAN; last.len()];
            im2row_channel_major_into(&x, [c, h, w], k, s, pq, &mut major);
            assert_eq!(major, last, "[{c}, {h}, {w}] k{k} s{s} {pq:?}");
        }
    }

    #[test]
    fn prepared_conv_equals_burn_conv() {
        use burn::nn::conv::Conv2dConfig;
        let device = Device::flex();
        // [before, after] padding: symmetric, none, and EfficientNet's asymmetric "same".
        for ((c_in, c_out, k, st, [p, q]), [h, w]) in [
            ((3, 8, 5, 2, [2, 2]), [17, 12]),
            ((6, 5, 3, 1, [1, 1]), [7, 9]),
            ((4, 7, 1, 1, [0, 0]), [5, 6]),
            ((3, 6, 3, 2, [0, 1]), [10, 9]),
            // A weight large enough to be kept for ThinProduct: 12 positions take it, 81 the
            // general product.
            ((512, 1024, 3, 2, [1, 1]), [7, 5]),
            ((512, 1024, 3, 1, [1, 1]), [9, 9]),
        ] {
            let conv = Conv2dConfig::new([c_in, c_out], [k, k])
                .with_stride([st, st])
                .with_padding(PaddingConfig2d::Explicit(p, p, q, q))
                .init(&device);
            let x = Tensor::<4>::random([1, c_in, h, w], Distribution::Normal(0.0, 1.0), &device);
            let stock = host(conv.forward(x.clone()).flatten::<1>(0, 3)).expect("f32");
            let chw = host(x.flatten::<1>(0, 3)).expect("f32");
            let prepared = PreparedConv::build(&conv).expect("prepares");
            let thin = c_in * k * k * c_out >= PreparedConv::THIN_MIN_WEIGHTS;
            assert_eq!(
                prepared.thin.is_some(),
                thin,
                "{c_in}→{c_out} k{k}: kept thin"
            );
            let (y, [ho, wo]) =
                prepared.forward(&channels_last(&chw, c_in), [h, w], &Scratch::default());
            let n = ho * wo;
            let ours: Vec<f32> = channel_major(values(&y), c_out)
                .iter()
                .enumerate()
                .map(|(i, v)| v + prepared.bias[i / n])
                .collect();
            assert_eq!(
                ours.len(),
                stock.len(),
                "{c_in}→{c_out} k{k} p{p},{q}: size"
            );
            let e = relative(&ours, &stock);
            assert!(e < 1e-5, "{c_in}→{c_out} k{k}: relative error {e:e}");
        }
    }

    #[test]
    fn prepared_film_equals_the_module_for_batch_3_and_odd_sizes() {
        let device = Device::flex();
        // Odd side (37 → 19 → 10 → 5 → 3 → 2 → 1 → 1), 16 channels (one group per norm).
        let config = FilmNetworkConfig::new(12, 32, vec![5, 3, 3], 2, vec![16, 32, 48, 32]);
        let network = config.init(&device);
        // Non-trivial norm affines and biases, so every term of the fused passes is checked.
        let mut network = network;
        let norms = network.stem.iter_mut().chain(network.deep.iter_mut());
        for norm in norms.map(|b| &mut b.norm) {
            randomise_affine(norm);
        }
        for block in &mut network.residual {
            randomise_affine(&mut block.norm2);
        }
        let image = Tensor::<4>::random([3, 3, 37, 37], Distribution::Normal(0.0, 1.0), &device);
        let text = Tensor::<2>::random([3, 12], Distribution::Normal(0.0, 1.0), &device);
        let stock = network
            .forward(image.clone(), text.clone())
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("f32");
        let prepared = network.prepare().expect("prepares");
        let ours = prepared.forward(image.clone(), text.clone());
        assert_eq!(ours.dims(), [3, 32]);
        let ours = ours.into_data().try_into_vec_as::<f32>().expect("f32");
        let e = relative(&ours, &stock);
        assert!(e < 1e-5, "relative error {e:e}");
        // Winograd residual convolutions (the residual maps are 5×5: odd, with edge tiles).
        let winograd = network
            .prepare_with(PrepareOptions { winograd: true })
            .expect("prepares");
        assert!(
            winograd
                .residual
                .iter()
                .all(|b| matches!(b.conv2, SpatialConv::Winograd(_)))
        );
        let fast = host(
            winograd
                .forward(image.clone(), text.clone())
                .flatten::<1>(0, 1),
        );
        let e = relative(&fast.expect("f32"), &stock);
        assert!(e < 1e-5, "Winograd: relative error {e:e}");
        // Kept buffers: a second call gives the same bits, another image size its own result.
        let again = prepared.forward(image.clone(), text.clone());
        assert_eq!(
            again.into_data().try_into_vec_as::<f32>().expect("f32"),
            ours
        );
        let small = Tensor::<4>::random([1, 3, 29, 26], Distribution::Normal(0.0, 1.0), &device);
        let text = text.narrow(0, 0, 1);
        let stock = host(
            network
                .forward(small.clone(), text.clone())
                .flatten::<1>(0, 1),
        );
        let ours = host(prepared.forward(small, text).flatten::<1>(0, 1));
        let e = relative(&ours.expect("f32"), &stock.expect("f32"));
        assert!(e < 1e-5, "29×26 after 37×37: relative error {e:e}");
    }
}
