//! A 3×3 stride-1 convolution by Winograd's minimal filtering F(2×2, 3×3) (Lavin & Gray,
//! "Fast Algorithms for Convolutional Neural Networks", CVPR 2016), for the prepared CPU path.
//!
//! The output is cut into 2×2 tiles; each reads a 4×4 input tile `d`. With the transforms
//!
//! ```text
//! Bᵀ = [1 0 −1 0; 0 1 1 0; 0 −1 1 0; 0 1 0 −1]   G = [1 0 0; ½ ½ ½; ½ −½ ½; 0 0 1]
//! Aᵀ = [1 1 1 0; 0 1 −1 −1]
//! ```
//!
//! a tile of output channel `o` is `Aᵀ [Σ_c (G g_oc Gᵀ) ⊙ (Bᵀ d_c B)] A`. The sum over input
//! channels of each of the 16 element-wise products is one matrix product, so the layer is
//! 16 products `V_ξ[tiles, C_in] × U_ξ[C_in, C_out]` (one batched call) with `U = G g Gᵀ`
//! prepared once: 16·C_in·C_out multiply-adds per tile of 4 outputs against 36·C_in·C_out
//! for the row matrix ([`PreparedConv`](crate::prepared::film::PreparedConv)), 2.25× fewer, and the input
//! transform reads each input value ~4 times where the row matrix copies it 9 times.
//!
//! In inference it is opt-in ([`PrepareOptions::winograd`](crate::PrepareOptions)). In
//! training the same algebra run backwards gives the residual convolutions' weight and input
//! gradients ([`conv3x3_backward`], by default on the host path): their rounding differs
//! from the row-matrix products' by the size of either's error on random data (tests below),
//! and no parity fixture reads a gradient. The transforms are sums and differences (and
//! halves in `G`, applied to the weights in f64); against a float64 convolution its error is of the direct product's size (test below, on
//! random data). But it rounds differently, and the parity fixtures' sinusoidal weights
//! cancel ~35× in every 3×3 sum, so rounding is amplified through the network: with it the
//! `lelan` fixture's FiLM features land 1.82e-4 from the float64 reference (1.37e-4 with
//! every channel sum taken exactly in f64, so it is the transforms' rounding, not the
//! product's), over the fixtures' 1e-4; `lelan_col` lands at 3.9e-5 (the row-matrix path:
//! 9.0e-5 and 7.6e-5).

use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;

use crate::prepared::film::{
    Pass, Scratch, bias_or_zeros, dense_undilated, host, padding, values, values_mut,
};

/// Elements of a transformed tile.
const TILE: usize = 16;

/// A 3×3 stride-1 convolution with its weights transformed to `U = G g Gᵀ` once.
#[derive(Debug, Clone)]
pub struct WinogradConv {
    /// `U_ξ` for the 16 elements ξ of a transformed tile: `[16, c_in, c_out]`, on the device.
    weight: Tensor<3>,
    bias: Vec<f32>,
    c_in: usize,
    c_out: usize,
    /// Zero padding on every side.
    padding: usize,
}

impl WinogradConv {
    /// Prepares `conv` when it is a dense, undilated 3×3 convolution of stride 1 with the
    /// same zero padding on every side, else an error naming what differs.
    pub fn new(conv: &Conv2d) -> Result<Self, crate::CpuError> {
        Self::build(conv).map_err(crate::CpuError::Layer)
    }

    /// [`WinogradConv::new`] with the error as text, for the callers inside this crate.
    pub(crate) fn build(conv: &Conv2d) -> Result<Self, String> {
        let [c_out, c_in, kh, kw] = conv.weight.val().dims();
        if [kh, kw] != [3, 3] || conv.stride != [1, 1] {
            return Err(format!(
                "kernel {kh}×{kw} stride {:?}: Winograd F(2×2, 3×3) needs 3×3 stride 1",
                conv.stride
            ));
        }
        dense_undilated(conv)?;
        let [before, after] = padding(conv)?;
        if before != after {
            return Err(format!(
                "padding {before} before and {after} after: Winograd needs it equal"
            ));
        }
        let g = host(conv.weight.val())?;
        let bias = bias_or_zeros(conv)?;
        Ok(Self {
            weight: Tensor::<3>::from_data(
                TensorData::new(transform_weights(&g, c_in, c_out), [TILE, c_in, c_out]),
                &conv.weight.val().device(),
            ),
            bias,
            c_in,
            c_out,
            padding: before,
        })
    }

    /// The bias, per output channel.
    pub fn bias(&self) -> &[f32] {
        &self.bias
    }

    /// Output side for an input side.
    pub fn output_side(&self, side: usize) -> usize {
        side + 2 * self.padding - 2
    }

    /// The device its weights are on.
    pub fn device(&self) -> Device {
        self.weight.device()
    }

    /// `x`: `[h·w, c_in]` (channels last) → `[h_o·w_o, c_out]` without the bias (host data),
    /// with `(h_o, w_o)`; `buffers` keeps the transformed input for the next call.
    pub fn forward(
        &self,
        x: &[f32],
        hw: [usize; 2],
        buffers: &Scratch,
    ) -> (TensorData, [usize; 2]) {
        self.forward_with(x, hw, &mut Pass::new(buffers))
    }

    /// [`WinogradConv::forward`] within a forward pass.
    pub(crate) fn forward_with(
        &self,
        x: &[f32],
        [h, w]: [usize; 2],
        pass: &mut Pass,
    ) -> (TensorData, [usize; 2]) {
        assert_eq!(
            x.len(),
            h * w * self.c_in,
            "input is not [{h}·{w}, {}]",
            self.c_in
        );
        let (ho, wo) = (self.output_side(h), self.output_side(w));
        let (th, tw) = (ho.div_ceil(2), wo.div_ceil(2));
        let tiles = th * tw;
        // Tagged so that no row matrix of the same sizes is mistaken for it.
        let key = [
            self.c_in,
            h,
            w,
            3,
            1,
            self.padding,
            self.padding,
            usize::MAX,
        ];
        let len = TILE * tiles * self.c_in;
        let mut v = pass
            .scratch()
            .take(key)
            .unwrap_or_else(|| TensorData::new(vec![0.0f32; len], [len]));
        transform_input(
            x,
            [1, h, w, self.c_in],
            self.padding,
            [th, tw],
            values_mut(&mut v),
        );
        pass.rows();
        let (bytes, _, dtype) = v.into_parts();
        let v = Tensor::<3>::from_data(
            TensorData::from_bytes(bytes, [TILE, tiles, self.c_in], dtype),
            &self.weight.device(),
        );
        let m = v.clone().matmul(self.weight.clone()).into_data();
        pass.matmul();
        pass.scratch().put(key, v.into_data());
        let mut y = TensorData::new(vec![0.0f32; ho * wo * self.c_out], [ho * wo * self.c_out]);
        transform_output(
            values(&m),
            [th, tw],
            [ho, wo],
            self.c_out,
            values_mut(&mut y),
        );
        pass.rows();
        (y, [ho, wo])
    }
}

/// The weight transform's `G` (applied in f64).
const G: [[f64; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
    [0.0, 0.0, 1.0],
];

/// The weight and input gradients of a 3×3 stride-1 convolution with zero padding `p` on
/// every side, by the same F(2×2, 3×3) algebra run backwards, for training on the host.
///
/// The forward is `Y = Aᵀ [Σ_c U ⊙ V] A` per tile with `V = Bᵀ x B` and `U = G g Gᵀ`, so with
/// `dM = A dY Aᵀ` per tile ([`transform_output_adjoint`]) the gradients are 16 products each:
/// `dU_ξ = V_ξᵀ dM_ξ` `[c_in, c_out]` and `dV_ξ = dM_ξ U_ξᵀ` `[tiles, c_in]`, then `dg =
/// Gᵀ dU G` ([`transform_weights_adjoint`]) and `dx = B dV Bᵀ` summed over the tiles that read
/// each input ([`transform_input_adjoint`]): 16·c_in·c_out multiply-adds per tile of 4 outputs
/// for each, against 36·c_in·c_out for the row-matrix products. `x` is the forward's input
/// `[batch·h·w, c_in]` and `d_y` the output gradient `[batch·ho·wo, c_out]`, channels last;
/// `weight` is OIHW. Returns `(dg` OIHW, `dx` `[batch·h·w, c_in])`. The transformed input and
/// output gradient go back to `buffers` for the next call of the same sizes.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv3x3_backward(
    weight: &[f32],
    x: &[f32],
    [batch, h, w, c_in]: [usize; 4],
    c_out: usize,
    p: usize,
    d_y: &[f32],
    buffers: &Scratch,
    device: &Device,
) -> (Vec<f32>, Vec<f32>) {
    let (ho, wo) = (h + 2 * p - 2, w + 2 * p - 2);
    let (th, tw) = (ho.div_ceil(2), wo.div_ceil(2));
    let tiles = batch * th * tw;
    // Tagged apart from the row matrices kept in the same buffers.
    let key_v = [c_in, h, w, 3, 1, p, usize::MAX, batch];
    let key_m = [c_out, h, w, 3, 1, p, usize::MAX - 1, batch];
    let buffer = |key: [usize; 8], len: usize| {
        buffers
            .take(key)
            .unwrap_or_else(|| TensorData::new(vec![0.0f32; len], [len]))
    };
    let mut v = buffer(key_v, TILE * tiles * c_in);
    transform_input(x, [batch, h, w, c_in], p, [th, tw], values_mut(&mut v));
    let mut dm = buffer(key_m, TILE * tiles * c_out);
    transform_output_adjoint(d_y, [batch, ho, wo], [th, tw], c_out, values_mut(&mut dm));
    let tensor = |data: TensorData, cols: usize| {
        let (bytes, _, dtype) = data.into_parts();
        Tensor::<3>::from_data(
            TensorData::from_bytes(bytes, [TILE, tiles, cols], dtype),
            device,
        )
    };
    let (v, dm) = (tensor(v, c_in), tensor(dm, c_out));
    // `Uᵀ` `[16, c_out, c_in]`, laid out so that the product reads it contiguously.
    let u = transform_weights(weight, c_in, c_out);
    let mut u_t = vec![0.0f32; u.len()];
    for (xi, u) in u.chunks(c_in * c_out).enumerate() {
        for (c, u) in u.chunks(c_out).enumerate() {
            for (o, u) in u.iter().enumerate() {
                u_t[(xi * c_out + o) * c_in + c] = *u;
            }
        }
    }
    let u_t = Tensor::<3>::from_data(TensorData::new(u_t, [TILE, c_out, c_in]), device);
    let du = v.clone().swap_dims(1, 2).matmul(dm.clone()).into_data();
    let d_g = transform_weights_adjoint(values(&du), c_in, c_out);
    let dv = dm.clone().matmul(u_t).into_data();
    let mut d_x = vec![0.0f32; batch * h * w * c_in];
    transform_input_adjoint(values(&dv), [batch, h, w, c_in], p, [th, tw], &mut d_x);
    // Their users read the buffers' values and give them their own shape.
    buffers.put(key_v, v.into_data());
    buffers.put(key_m, dm.into_data());
    (d_g, d_x)
}

/// `g` OIHW `[c_out, c_in, 3, 3]` → `U` `[16, c_in, c_out]`, `U_{4r+s} = (G g Gᵀ)_{rs}`,
/// in f64. One task per `(ξ, c)` row of `U`.
pub(crate) fn transform_weights(g: &[f32], c_in: usize, c_out: usize) -> Vec<f32> {
    assert_eq!(
        g.len(),
        c_out * c_in * 9,
        "weight is not [{c_out}, {c_in}, 3, 3]"
    );
    let mut u = vec![0.0f32; TILE * c_in * c_out];
    u.par_chunks_mut(c_out).enumerate().for_each(|(row, u)| {
        let (xi, c) = (row / c_in, row % c_in);
        let (r, s) = (xi / 4, xi % 4);
        for (o, u) in u.iter_mut().enumerate() {
            let k = &g[(o * c_in + c) * 9..][..9];
            let mut sum = 0.0f64;
            for i in 0..3 {
                for j in 0..3 {
                    sum += G[r][i] * k[i * 3 + j] as f64 * G[s][j];
                }
            }
            *u = sum as f32;
        }
    });
    u
}

/// The adjoint of [`transform_weights`], for the weight gradient: `dU` `[16, c_in, c_out]` →
/// `dg` OIHW `[c_out, c_in, 3, 3]`, `dg_ij = Σ_rs G_ri G_sj dU_{4r+s}`, in f64. One task per
/// output channel.
pub(crate) fn transform_weights_adjoint(du: &[f32], c_in: usize, c_out: usize) -> Vec<f32> {
    assert_eq!(
        du.len(),
        TILE * c_in * c_out,
        "dU is not [16, {c_in}, {c_out}]"
    );
    let mut dg = vec![0.0f32; c_out * c_in * 9];
    dg.par_chunks_mut(c_in * 9).enumerate().for_each(|(o, dg)| {
        for (c, k) in dg.chunks_mut(9).enumerate() {
            for i in 0..3 {
                for j in 0..3 {
                    let mut sum = 0.0f64;
                    for r in 0..4 {
                        for s in 0..4 {
                            let d = du[((r * 4 + s) * c_in + c) * c_out + o];
                            sum += G[r][i] * d as f64 * G[s][j];
                        }
                    }
                    k[i * 3 + j] = sum as f32;
                }
            }
        }
    });
    dg
}

/// `v` `[16, rows·row]` (one slab per element of a transformed tile) cut into, per row of
/// tiles, the 16 slices of `row` values it owns, one in each slab: what one task writes.
fn per_tile_row(v: &mut [f32], rows: usize, row: usize) -> Vec<Vec<&mut [f32]>> {
    let mut per_row: Vec<Vec<&mut [f32]>> = (0..rows).map(|_| Vec::with_capacity(TILE)).collect();
    for slab in v.chunks_mut(rows * row) {
        for (r, part) in slab.chunks_mut(row).enumerate() {
            per_row[r].push(part);
        }
    }
    per_row
}

/// `Bᵀ d B` of every tile: `x` `[batch·h·w, c]` channels last → `v` `[16, batch·th·tw, c]`
/// (tiles sample by sample). Input outside the map reads as zero. One task per row of tiles;
/// every channel vector is transformed whole, so the inner loops run over contiguous channels.
pub(crate) fn transform_input(
    x: &[f32],
    [batch, h, w, c]: [usize; 4],
    p: usize,
    [th, tw]: [usize; 2],
    v: &mut [f32],
) {
    assert_eq!(
        x.len(),
        batch * h * w * c,
        "input is not [{batch}·{h}·{w}, {c}]"
    );
    assert_eq!(v.len(), TILE * batch * th * tw * c);
    let zeros = vec![0.0f32; c];
    per_tile_row(v, batch * th, tw * c)
        .into_par_iter()
        .enumerate()
        .for_each(|(r, mut out)| {
            let (ty, x) = (r % th, &x[(r / th) * h * w * c..][..h * w * c]);
            let mut t = vec![0.0f32; TILE * c];
            for tx in 0..tw {
                // The 4×4 input tile's channel vectors, row i, column j.
                let d = |i: usize, j: usize| -> &[f32] {
                    let (y, xx) = ((2 * ty + i).wrapping_sub(p), (2 * tx + j).wrapping_sub(p));
                    if y < h && xx < w {
                        &x[(y * w + xx) * c..][..c]
                    } else {
                        &zeros
                    }
                };
                // t_{r,j} = (Bᵀ d)_{r,j}.
                for j in 0..4 {
                    let (d0, d1, d2, d3) = (d(0, j), d(1, j), d(2, j), d(3, j));
                    let t0 = &mut t[j * c..][..c];
                    for k in 0..c {
                        t0[k] = d0[k] - d2[k];
                    }
                    let t1 = &mut t[(4 + j) * c..][..c];
                    for k in 0..c {
                        t1[k] = d1[k] + d2[k];
                    }
                    let t2 = &mut t[(8 + j) * c..][..c];
                    for k in 0..c {
                        t2[k] = d2[k] - d1[k];
                    }
                    let t3 = &mut t[(12 + j) * c..][..c];
                    for k in 0..c {
                        t3[k] = d1[k] - d3[k];
                    }
                }
                // v_{r,s} = (t B)_{r,s}.
                for r in 0..4 {
                    let q = &t[r * 4 * c..][..4 * c];
                    let (q0, q1, q2, q3) = (&q[..c], &q[c..2 * c], &q[2 * c..3 * c], &q[3 * c..]);
                    let at = tx * c;
                    for (k, o) in out[r * 4][at..at + c].iter_mut().enumerate() {
                        *o = q0[k] - q2[k];
                    }
                    for (k, o) in out[r * 4 + 1][at..at + c].iter_mut().enumerate() {
                        *o = q1[k] + q2[k];
                    }
                    for (k, o) in out[r * 4 + 2][at..at + c].iter_mut().enumerate() {
                        *o = q2[k] - q1[k];
                    }
                    for (k, o) in out[r * 4 + 3][at..at + c].iter_mut().enumerate() {
                        *o = q1[k] - q3[k];
                    }
                }
            }
        });
}

/// `Aᵀ m A` of every tile: `m` `[16, th·tw, c]` → `y` `[ho·wo, c]` channels last, dropping
/// the outputs of edge tiles that fall outside an odd-sized map.
fn transform_output(
    m: &[f32],
    [th, tw]: [usize; 2],
    [ho, wo]: [usize; 2],
    c: usize,
    y: &mut [f32],
) {
    let slab = th * tw * c;
    y.par_chunks_mut(2 * wo * c)
        .enumerate()
        .for_each(|(ty, out)| {
            let mut t = vec![0.0f32; 8 * c];
            for tx in 0..tw {
                let at = (ty * tw + tx) * c;
                let e = |xi: usize| &m[xi * slab + at..][..c];
                // t_{a,s} = (Aᵀ m)_{a,s}.
                for s in 0..4 {
                    let (m0, m1, m2, m3) = (e(s), e(4 + s), e(8 + s), e(12 + s));
                    let (ta, tb) = t.split_at_mut(4 * c);
                    let (ta, tb) = (&mut ta[s * c..][..c], &mut tb[s * c..][..c]);
                    for k in 0..c {
                        ta[k] = m0[k] + m1[k] + m2[k];
                        tb[k] = m1[k] - m2[k] - m3[k];
                    }
                }
                // y_{a,b} = (t A)_{a,b}.
                for a in 0..2 {
                    if 2 * ty + a >= ho {
                        break;
                    }
                    let q = &t[a * 4 * c..][..4 * c];
                    let (q0, q1, q2, q3) = (&q[..c], &q[c..2 * c], &q[2 * c..3 * c], &q[3 * c..]);
                    let x0 = 2 * tx;
                    let o = &mut out[(a * wo + x0) * c..][..c];
                    for k in 0..c {
                        o[k] = q0[k] + q1[k] + q2[k];
                    }
                    if x0 + 1 < wo {
                        let o = &mut out[(a * wo + x0 + 1) * c..][..c];
                        for k in 0..c {
                            o[k] = q1[k] - q2[k] - q3[k];
                        }
                    }
                }
            }
        });
}

/// The adjoint of [`transform_output`] over a batch, for the backward: `d_y`
/// `[batch·ho·wo, c]` channels last → `dm` `[16, batch·th·tw, c]`, `dm = A dY Aᵀ` per tile,
/// with the outputs an edge tile has beyond an odd-sized map read as zero. One task per row
/// of tiles, as [`transform_input`].
pub(crate) fn transform_output_adjoint(
    d_y: &[f32],
    [batch, ho, wo]: [usize; 3],
    [th, tw]: [usize; 2],
    c: usize,
    dm: &mut [f32],
) {
    assert_eq!(
        d_y.len(),
        batch * ho * wo * c,
        "dY is not [{batch}·{ho}·{wo}, {c}]"
    );
    assert_eq!(dm.len(), TILE * batch * th * tw * c);
    let zeros = vec![0.0f32; c];
    per_tile_row(dm, batch * th, tw * c)
        .into_par_iter()
        .enumerate()
        .for_each(|(r, mut out)| {
            let (ty, d_y) = (r % th, &d_y[(r / th) * ho * wo * c..][..ho * wo * c]);
            // t_{r,b} = (A dY)_{r,b} for the tile's two output columns b.
            let mut t = vec![0.0f32; 8 * c];
            for tx in 0..tw {
                let dy = |a: usize, b: usize| -> &[f32] {
                    let (y, x) = (2 * ty + a, 2 * tx + b);
                    if y < ho && x < wo {
                        &d_y[(y * wo + x) * c..][..c]
                    } else {
                        &zeros
                    }
                };
                for b in 0..2 {
                    let (d0, d1) = (dy(0, b), dy(1, b));
                    for k in 0..c {
                        t[b * c + k] = d0[k];
                        t[(2 + b) * c + k] = d0[k] + d1[k];
                        t[(4 + b) * c + k] = d0[k] - d1[k];
                        t[(6 + b) * c + k] = -d1[k];
                    }
                }
                // dm_{r,s} = (t Aᵀ)_{r,s}.
                let at = tx * c;
                for r in 0..4 {
                    let (t0, t1) = (&t[2 * r * c..][..c], &t[(2 * r + 1) * c..][..c]);
                    for k in 0..c {
                        out[r * 4][at + k] = t0[k];
                        out[r * 4 + 1][at + k] = t0[k] + t1[k];
                        out[r * 4 + 2][at + k] = t0[k] - t1[k];
                        out[r * 4 + 3][at + k] = -t1[k];
                    }
                }
            }
        });
}

/// The adjoint of [`transform_input`], for the input gradient: `dv` `[16, batch·th·tw, c]` →
/// `d_x` `[batch·h·w, c]`, added into (the caller hands it zeroed), the addition at an input
/// position being the sum of
/// `(B dV Bᵀ)_ij` over the (up to four) tiles whose element `(i, j)` reads it. A row of tiles
/// reads four input rows and the next one starts two rows further, so the even rows of tiles
/// (one task each) add into disjoint input rows, and then the odd ones: the tasks never write
/// the same memory, and every input takes its tiles' values in the same order on every run.
pub(crate) fn transform_input_adjoint(
    dv: &[f32],
    [batch, h, w, c]: [usize; 4],
    p: usize,
    [th, tw]: [usize; 2],
    d_x: &mut [f32],
) {
    let tiles = batch * th * tw;
    assert_eq!(dv.len(), TILE * tiles * c, "dV is not [16, {tiles}, {c}]");
    assert_eq!(d_x.len(), batch * h * w * c);
    let slab = tiles * c;
    // Input rows 2·ty − p … 2·ty + 3 − p of each sample, clipped to the map.
    let reach = |ty: usize| (2 * ty).saturating_sub(p)..(2 * ty + 4).saturating_sub(p).min(h);
    for parity in 0..2 {
        // Each task: one sample's row of tiles `ty` (of this parity) and the input rows it reads.
        let mut tasks: Vec<(usize, usize, &mut [f32])> = Vec::new();
        for (b, sample) in d_x.chunks_mut(h * w * c).enumerate() {
            let mut rest = sample;
            let mut at = 0;
            for ty in (parity..th).step_by(2) {
                let rows = reach(ty);
                if rows.is_empty() {
                    continue;
                }
                let (_, tail) = rest.split_at_mut((rows.start - at) * w * c);
                let (mine, tail) = tail.split_at_mut(rows.len() * w * c);
                tasks.push((b, ty, mine));
                rest = tail;
                at = rows.end;
            }
        }
        tasks.into_par_iter().for_each(|(b, ty, out)| {
            let first = reach(ty).start;
            let mut e = vec![0.0f32; TILE * c];
            let mut dd = vec![0.0f32; TILE * c];
            for tx in 0..tw {
                let at = ((b * th + ty) * tw + tx) * c;
                let v = |xi: usize| &dv[xi * slab + at..][..c];
                // e_{i,s} = (B dV)_{i,s}.
                for s in 0..4 {
                    let (v0, v1, v2, v3) = (v(s), v(4 + s), v(8 + s), v(12 + s));
                    for k in 0..c {
                        e[s * c + k] = v0[k];
                        e[(4 + s) * c + k] = v1[k] - v2[k] + v3[k];
                        e[(8 + s) * c + k] = v1[k] + v2[k] - v0[k];
                        e[(12 + s) * c + k] = -v3[k];
                    }
                }
                // dd_{i,j} = (e Bᵀ)_{i,j}.
                for i in 0..4 {
                    let q = &e[i * 4 * c..][..4 * c];
                    let (e0, e1, e2, e3) = (&q[..c], &q[c..2 * c], &q[2 * c..3 * c], &q[3 * c..]);
                    let row = &mut dd[i * 4 * c..][..4 * c];
                    for k in 0..c {
                        row[k] = e0[k];
                        row[c + k] = e1[k] - e2[k] + e3[k];
                        row[2 * c + k] = e1[k] + e2[k] - e0[k];
                        row[3 * c + k] = -e3[k];
                    }
                }
                // Added where element (i, j) reads: input (2·ty + i − p, 2·tx + j − p).
                for i in 0..4 {
                    let y = (2 * ty + i).wrapping_sub(p);
                    if y >= h {
                        continue;
                    }
                    for j in 0..4 {
                        let x = (2 * tx + j).wrapping_sub(p);
                        if x >= w {
                            continue;
                        }
                        let to = &mut out[((y - first) * w + x) * c..][..c];
                        for (t, d) in to.iter_mut().zip(&dd[(i * 4 + j) * c..][..c]) {
                            *t += d;
                        }
                    }
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::prepared::film::{channel_major, channels_last};
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::Distribution;

    /// Against burn's conv2d in float64 (the reference), and against it in f32: Winograd's
    /// error is of the size of the direct product's.
    #[test]
    fn winograd_equals_the_convolution_for_odd_sizes() {
        let device = Device::flex();
        for (c_in, c_out, p, [h, w]) in [
            (16, 8, 1, [28, 28]),
            (5, 7, 1, [9, 6]),
            (3, 4, 0, [7, 10]),
            (6, 5, 2, [5, 5]),
            (4, 3, 1, [1, 2]),
        ] {
            let conv = Conv2dConfig::new([c_in, c_out], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
                .init(&device);
            let x = Tensor::<4>::random([1, c_in, h, w], Distribution::Normal(0.0, 1.0), &device);
            let chw = host(x.clone().flatten::<1>(0, 3)).expect("f32");
            let g = host(conv.weight.val()).expect("f32");
            let reference = direct_f64(&chw, &g, [c_in, c_out, h, w], p);
            let wino = WinogradConv::build(&conv).expect("3×3 stride 1");
            let scratch = Scratch::default();
            let (y, [ho, wo]) = wino.forward(&channels_last(&chw, c_in), [h, w], &scratch);
            assert_eq!([ho, wo], [h + 2 * p - 2, w + 2 * p - 2]);
            let ours = channel_major(values(&y), c_out);
            let e = relative(&ours, &reference);
            assert!(
                e < 1e-6,
                "{c_in}→{c_out} p{p} {h}×{w}: relative error {e:e}"
            );
            // A second call reuses the kept buffer and gives the same bits.
            let (again, _) = wino.forward(&channels_last(&chw, c_in), [h, w], &scratch);
            assert_eq!(values(&again), values(&y));
        }
    }

    #[test]
    fn refuses_what_it_cannot_compute() {
        let device = Device::flex();
        let strided = Conv2dConfig::new([2, 2], [3, 3])
            .with_stride([2, 2])
            .init(&device);
        let err = WinogradConv::build(&strided).expect_err("stride 2");
        assert!(err.contains("stride [2, 2]"), "{err}");
        let five = Conv2dConfig::new([2, 2], [5, 5]).init(&device);
        assert!(WinogradConv::build(&five).expect_err("5×5").contains("5×5"));
        let uneven = Conv2dConfig::new([2, 2], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(0, 0, 1, 1))
            .init(&device);
        assert!(
            WinogradConv::build(&uneven)
                .expect_err("0 then 1")
                .contains("equal")
        );
    }

    /// Deterministic values in [−1, 1).
    fn noise(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    fn dot(a: &[f32], b: &[f32]) -> f64 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum()
    }

    /// `⟨T a, b⟩ = ⟨a, T* b⟩` for the three transforms and their adjoints, on a batch of two
    /// odd-sized maps (edge tiles reaching past the map) and at paddings 0, 1 and 2: the
    /// backward's transforms are the adjoints of the forward's.
    #[test]
    fn backward_transforms_are_the_adjoints_of_the_forward_ones() {
        let close = |lhs: f64, rhs: f64, what: &str| {
            assert!(
                (lhs - rhs).abs() <= 1e-5 * lhs.abs().max(rhs.abs()),
                "{what}: {lhs} against {rhs}"
            );
        };
        for (batch, c, p, [h, w]) in [(2, 5, 1, [7, 6]), (1, 3, 0, [6, 9]), (3, 4, 2, [5usize, 4])]
        {
            let (ho, wo) = (h + 2 * p - 2, w + 2 * p - 2);
            let (th, tw) = (ho.div_ceil(2), wo.div_ceil(2));
            let tiles = batch * th * tw;
            let what = format!("batch {batch}, {c} channels, padding {p}, {h}×{w}");
            // Input transform.
            let x = noise(batch * h * w * c, 1);
            let dv = noise(TILE * tiles * c, 2);
            let mut v = vec![0.0f32; TILE * tiles * c];
            transform_input(&x, [batch, h, w, c], p, [th, tw], &mut v);
            let mut d_x = vec![0.0f32; x.len()];
            transform_input_adjoint(&dv, [batch, h, w, c], p, [th, tw], &mut d_x);
            close(dot(&v, &dv), dot(&x, &d_x), &format!("input, {what}"));
            // Output transform, sample by sample (the forward's is per sample).
            let m = noise(TILE * tiles * c, 3);
            let d_y = noise(batch * ho * wo * c, 4);
            let mut dm = vec![0.0f32; m.len()];
            transform_output_adjoint(&d_y, [batch, ho, wo], [th, tw], c, &mut dm);
            let per = th * tw * c;
            let mut lhs = 0.0;
            for b in 0..batch {
                // One sample's m `[16, th·tw, c]` out of the batch's `[16, batch·th·tw, c]`.
                let mut m_b = Vec::with_capacity(TILE * per);
                for xi in 0..TILE {
                    m_b.extend_from_slice(&m[(xi * batch + b) * per..][..per]);
                }
                let mut y = vec![0.0f32; ho * wo * c];
                transform_output(&m_b, [th, tw], [ho, wo], c, &mut y);
                lhs += dot(&y, &d_y[b * ho * wo * c..][..ho * wo * c]);
            }
            close(lhs, dot(&m, &dm), &format!("output, {what}"));
        }
        // Weight transform.
        let (c_in, c_out) = (6, 5);
        let g = noise(c_out * c_in * 9, 5);
        let du = noise(TILE * c_in * c_out, 6);
        let u = transform_weights(&g, c_in, c_out);
        let d_g = transform_weights_adjoint(&du, c_in, c_out);
        close(dot(&u, &du), dot(&g, &d_g), "weights");
    }

    /// [`conv3x3_backward`] against the gradients of the direct convolution taken in f64:
    /// `dg_{o,c,i,j} = Σ dY_o(y, x)·x_c(y + i − p, x + j − p)` and
    /// `dx_c(y, x) = Σ dY_o(y − i + p, x − j + p)·g_{o,c,i,j}`, batch 2 and 3, odd and
    /// non-square maps, paddings 0–2; a second call with the kept buffers gives the same bits.
    #[test]
    fn winograd_backward_equals_the_direct_gradients() {
        let device = Device::flex();
        for (batch, c_in, c_out, p, [h, w]) in [
            (2, 5, 7, 1, [7, 6]),
            (3, 16, 8, 1, [12, 12]),
            (2, 4, 3, 0, [6, 9]),
            (2, 3, 4, 2, [5, 4]),
        ] {
            let (ho, wo) = (h + 2 * p - 2, w + 2 * p - 2);
            let g = noise(c_out * c_in * 9, 7);
            let x = noise(batch * h * w * c_in, 8);
            let d_y = noise(batch * ho * wo * c_out, 9);
            let mut ref_g = vec![0.0f64; g.len()];
            let mut ref_x = vec![0.0f64; x.len()];
            for b in 0..batch {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let dy = &d_y[((b * ho + oy) * wo + ox) * c_out..][..c_out];
                        for i in 0..3 {
                            for j in 0..3 {
                                let (yy, xx) = ((oy + i).wrapping_sub(p), (ox + j).wrapping_sub(p));
                                if yy >= h || xx >= w {
                                    continue;
                                }
                                let at = ((b * h + yy) * w + xx) * c_in;
                                for (o, dy) in dy.iter().enumerate() {
                                    for c in 0..c_in {
                                        let k = ((o * c_in + c) * 3 + i) * 3 + j;
                                        ref_g[k] += *dy as f64 * x[at + c] as f64;
                                        ref_x[at + c] += *dy as f64 * g[k] as f64;
                                    }
                                }
                            }
                        }
                    }
                }
            }
            let scratch = Scratch::default();
            let dims = [batch, h, w, c_in];
            let (d_g, d_x) = conv3x3_backward(&g, &x, dims, c_out, p, &d_y, &scratch, &device);
            let what = format!("batch {batch}, {c_in}→{c_out}, padding {p}, {h}×{w}");
            let e = relative(&d_g, &ref_g);
            assert!(e < 1e-6, "weight gradient, {what}: relative error {e:e}");
            let e = relative(&d_x, &ref_x);
            assert!(e < 1e-6, "input gradient, {what}: relative error {e:e}");
            assert!(scratch.bytes() > 0, "the buffers were kept");
            let again = conv3x3_backward(&g, &x, dims, c_out, p, &d_y, &scratch, &device);
            assert_eq!((again.0, again.1), (d_g, d_x), "{what}: second call");
        }
    }

    /// Direct convolution in f64, channel-major out `[c_out, ho·wo]`, without the bias.
    fn direct_f64(x: &[f32], g: &[f32], [c_in, c_out, h, w]: [usize; 4], p: usize) -> Vec<f64> {
        let (ho, wo) = (h + 2 * p - 2, w + 2 * p - 2);
        let mut y = vec![0.0f64; c_out * ho * wo];
        for o in 0..c_out {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut s = 0.0f64;
                    for c in 0..c_in {
                        for i in 0..3 {
                            for j in 0..3 {
                                let (yy, xx) = ((oy + i).wrapping_sub(p), (ox + j).wrapping_sub(p));
                                if yy < h && xx < w {
                                    s += g[((o * c_in + c) * 3 + i) * 3 + j] as f64
                                        * x[(c * h + yy) * w + xx] as f64;
                                }
                            }
                        }
                    }
                    y[(o * ho + oy) * wo + ox] = s;
                }
            }
        }
        y
    }

    fn relative(a: &[f32], b: &[f64]) -> f64 {
        assert_eq!(a.len(), b.len());
        let (mut d, mut t) = (0.0f64, 0.0f64);
        for (x, y) in a.iter().zip(b) {
            d += (*x as f64 - y).powi(2);
            t += y.powi(2);
        }
        (d / t).sqrt()
    }
}
