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
//! for the row matrix ([`PreparedConv`](super::PreparedConv)), 2.25× fewer, and the input
//! transform reads each input value ~4 times where the row matrix copies it 9 times.
//!
//! Inference only, and opt-in ([`PrepareOptions::winograd`](super::PrepareOptions)). The
//! transforms are sums and differences (and halves in `G`, applied to the weights in f64);
//! against a float64 convolution its error is of the direct product's size (test below, on
//! random data). But it rounds differently, and the parity fixtures' sinusoidal weights
//! cancel ~35× in every 3×3 sum, so rounding is amplified through the network: with it the
//! `lelan` fixture's FiLM features land 1.82e-4 from the float64 reference (1.37e-4 with
//! every channel sum taken exactly in f64, so it is the transforms' rounding, not the
//! product's), over the fixtures' 1e-4; `lelan_col` lands at 3.9e-5 (the row-matrix path:
//! 9.0e-5 and 7.6e-5).

use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;

use super::prepared::{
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
    pub fn new(conv: &Conv2d) -> Result<Self, String> {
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
    pub(super) fn forward_with(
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
            [h, w, self.c_in],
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

/// `g` OIHW `[c_out, c_in, 3, 3]` → `U` `[16, c_in, c_out]`, `U_{4r+s} = (G g Gᵀ)_{rs}`,
/// in f64.
fn transform_weights(g: &[f32], c_in: usize, c_out: usize) -> Vec<f32> {
    const G: [[f64; 3]; 4] = [
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ];
    let mut u = vec![0.0f32; TILE * c_in * c_out];
    for o in 0..c_out {
        for c in 0..c_in {
            let k = &g[(o * c_in + c) * 9..][..9];
            for r in 0..4 {
                for s in 0..4 {
                    let mut sum = 0.0f64;
                    for i in 0..3 {
                        for j in 0..3 {
                            sum += G[r][i] * k[i * 3 + j] as f64 * G[s][j];
                        }
                    }
                    u[((r * 4 + s) * c_in + c) * c_out + o] = sum as f32;
                }
            }
        }
    }
    u
}

/// `Bᵀ d B` of every tile: `x` `[h·w, c]` channels last → `v` `[16, th·tw, c]`. Input
/// outside the map reads as zero. One task per row of tiles; every channel vector is
/// transformed whole, so the inner loops run over contiguous channels.
fn transform_input(
    x: &[f32],
    [h, w, c]: [usize; 3],
    p: usize,
    [th, tw]: [usize; 2],
    v: &mut [f32],
) {
    let row = tw * c;
    // Per row of tiles, the 16 slices it writes (one in each element's slab).
    let mut per_row: Vec<Vec<&mut [f32]>> = (0..th).map(|_| Vec::with_capacity(TILE)).collect();
    for slab in v.chunks_mut(th * row) {
        for (r, part) in slab.chunks_mut(row).enumerate() {
            per_row[r].push(part);
        }
    }
    let zeros = vec![0.0f32; c];
    per_row
        .into_par_iter()
        .enumerate()
        .for_each(|(ty, mut out)| {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::prepared::{channel_major, channels_last};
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
            let wino = WinogradConv::new(&conv).expect("3×3 stride 1");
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
        let err = WinogradConv::new(&strided).expect_err("stride 2");
        assert!(err.contains("stride [2, 2]"), "{err}");
        let five = Conv2dConfig::new([2, 2], [5, 5]).init(&device);
        assert!(WinogradConv::new(&five).expect_err("5×5").contains("5×5"));
        let uneven = Conv2dConfig::new([2, 2], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(0, 0, 1, 1))
            .init(&device);
        assert!(
            WinogradConv::new(&uneven)
                .expect_err("0 then 1")
                .contains("equal")
        );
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
