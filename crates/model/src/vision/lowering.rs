//! Convolutions lowered to matrix products with tensor ops only, and the per-shape choice
//! between them and burn's own conv2d.
//!
//! burn 0.22's flex conv re-lays out the whole weight and copies the input to NHWC on every
//! call, on one thread (`../shared/reference/burn-cpu-speed.md` §4), while flex's matmul hands
//! strided views to `gemm` without copying them. Two lowerings win for some of the FiLM
//! network's shapes (`lelan bench --layers`):
//!
//! * [`conv2d_taps`], for few input channels (the RGB stem): the padded input is split once
//!   into its `s²` polyphase components (`X_ab[u, v] = X[s·u + a, s·v + b]`), so tap `(i, j)`
//!   reads component `(i mod s, j mod s)` at offset `(i div s, j div s)` with stride 1; on the
//!   flattened component that is a *contiguous window* `[off, off + H_o·W_h)` (with
//!   `W_h = W_o + (k−1)/s`, one or two columns past the image edge, computed and dropped). The
//!   `k²` windows are concatenated into one `[k²·C_in, N]` matrix and multiplied once.
//! * [`conv_as_matmul`], for small maps with large weights: `unfold` + one matmul with the OIHW
//!   weight read as `[C_out, C_in·k²]`.
//!
//! Measured and not kept: one matmul per tap over those windows, summed (0.4–0.7× stock for
//! 128 channels), and NHWC row views through `Tensor::unfold` (0.15–1.2×).

use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;

use burn::tensor::{Tensor, s};

/// Below this many input channels [`route`] takes [`conv2d_taps`]: copying so few channels
/// into the `k²·C_in` rows is cheap (the stem's 3→128 5×5: 4.9 vs 7.1 ms stock).
pub const CONCAT_TAPS_BELOW_CHANNELS: usize = 32;

/// A 2-D convolution with a square kernel, equal stride and symmetric zero padding on both
/// axes, as one matrix product over the concatenated polyphase windows of the input (module
/// docs). Meant for few input channels ([`CONCAT_TAPS_BELOW_CHANNELS`]); it is exact for any.
///
/// `x`: `[batch, c_in, h, w]`; `weight`: `[c_out, c_in, k, k]` (OIHW, PyTorch's layout);
/// `bias`: `[c_out]`. Returns `[batch, c_out, h_o, w_o]` with
/// `h_o = (h + 2·padding − k) / stride + 1`. The result is a strided view (its rows are
/// `W_h ≥ w_o` apart); every op downstream accepts it.
pub fn conv2d_taps(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Option<Tensor<1>>,
    stride: usize,
    padding: usize,
) -> Tensor<4> {
    let [batch, c_in, h, w] = x.dims();
    let [c_out, c_in_w, kh, kw] = weight.dims();
    assert_eq!(
        c_in, c_in_w,
        "conv over {c_in_w} input channels got {c_in} channels"
    );
    assert!(stride > 0, "conv stride must be at least 1");
    let s_ = stride;
    let (hp, wp) = (h + 2 * padding, w + 2 * padding);
    assert!(
        hp >= kh && wp >= kw,
        "conv kernel {kh}×{kw} larger than the padded {hp}×{wp} input"
    );
    let (ho, wo) = ((hp - kh) / s_ + 1, (wp - kw) / s_ + 1);
    // Each polyphase component: ho + (kh−1)/s rows read by the taps, plus one spare row so the
    // last tap's window (which runs (kw−1)/s past the last row) stays inside.
    let (hh, wh) = (ho + (kh - 1) / s_ + 1, wo + (kw - 1) / s_);
    let (rows, cols) = (s_ * hh, s_ * wh);
    let bottom = rows.saturating_sub(h + padding);
    let right = cols.saturating_sub(w + padding);
    let xp = x
        .pad(
            [(0, 0), (0, 0), (padding, bottom), (padding, right)],
            burn::tensor::ops::PadMode::Constant(0.0),
        )
        .slice(s![.., .., 0..rows, 0..cols]);
    let len = hh * wh;
    // Component (a, b) flattened to [batch, 1, c_in, hh·wh] (the 1 lets the tap weights stay
    // 4-D views of the OIHW weight).
    let components: Vec<Tensor<4>> = if s_ == 1 {
        vec![xp.reshape([batch, 1, c_in, len])]
    } else {
        (0..s_ * s_)
            .map(|ab| {
                let (a, b) = (ab / s_, ab % s_);
                xp.clone()
                    .slice(s![.., .., a..;s_, b..;s_])
                    .reshape([batch, 1, c_in, len])
            })
            .collect()
    };
    let n = ho * wh;
    let window = |i: usize, j: usize| -> Tensor<4> {
        let comp = &components[(i % s_) * s_ + j % s_];
        let off = (i / s_) * wh + j / s_;
        comp.clone().slice(s![.., .., .., off..off + n])
    };
    // One product with rows ordered (i, j, c): the windows are concatenated (an im2col of
    // k²·c_in rows, cheap for few channels) and the weight re-laid out to match.
    let cols = Tensor::cat(
        (0..kh)
            .flat_map(|i| (0..kw).map(move |j| (i, j)))
            .map(|(i, j)| window(i, j))
            .collect(),
        2,
    );
    let y = weight
        .permute([0, 2, 3, 1])
        .reshape([1, 1, c_out, kh * kw * c_in])
        .matmul(cols);
    let mut y = y.reshape([batch, c_out, ho, wh]);
    if let Some(bias) = bias {
        y = y + bias.reshape([1, c_out, 1, 1]);
    }
    if wh == wo {
        y
    } else {
        y.slice(s![.., .., .., 0..wo])
    }
}

/// Input maps at most this many pixels on a side go through [`conv_as_matmul`]: burn 0.22's
/// flex conv re-lays the whole weight out on every call, which dominates when the map is small
/// and the weight large (the FiLM net's 28×28 … 2×2 layers). Measured with
/// `lelan bench --layers`, docs/speed.md: 1.7 vs 2.0 ms for the residual 3×3 at 28², 3.0–3.8 vs
/// 20 ms for the 1024→1024 conv at 4² → 2²; from 56² inputs up stock conv2d wins (2.4 vs 4.1 ms for the stem's
/// 56² → 28² conv).
pub const MATMUL_CONV_MAX_SIDE: usize = 28;

/// How [`conv2d_lowered`] computes a convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Route {
    /// [`conv2d_taps`]: the taps' windows concatenated, one matmul (few input channels).
    Taps,
    /// [`conv_as_matmul`]: `unfold` + one matmul (small maps, large weights).
    Unfold,
    /// burn's own conv2d (large maps; 1×1, grouped, dilated or non-square convolutions, where
    /// flex has its own fast paths).
    Stock,
}

/// The route [`conv2d_lowered`] takes for `conv` on an input shaped like `x` (measured per
/// layer with `lelan bench --layers`; docs/speed.md): [`Route::Taps`] below
/// [`CONCAT_TAPS_BELOW_CHANNELS`] input channels, [`Route::Unfold`] for inputs at most
/// [`MATMUL_CONV_MAX_SIDE`] on a side, [`Route::Stock`] otherwise — and always
/// [`Route::Stock`] when a gradient is wanted (the input or the weight requires one): the
/// backward of `unfold` + matmul is slower than burn's conv backward (`lelan bench --train`:
/// official() at batch 16 trained at 2.1 samples/s with the routes, 3.7 with stock conv).
/// The trainer's default on a CPU device does not run these convolutions at all: it trains
/// through the host path of `lelan_cpu::TapedFilm::forward_taped` (8.8 samples/s).
pub fn route(conv: &Conv2d, x: &Tensor<4>) -> Route {
    if x.is_require_grad() || conv.weight.val().is_require_grad() {
        return Route::Stock;
    }
    let [_, c_in, h, w] = x.dims();
    let [_, _, kh, kw] = conv.weight.val().dims();
    let PaddingConfig2d::Explicit(top, left, bottom, right) = conv.padding else {
        return Route::Stock;
    };
    let square = kh == kw
        && conv.stride[0] == conv.stride[1]
        && top == left
        && top == bottom
        && top == right
        && conv.dilation == [1, 1];
    if conv.groups != 1 || kh == 1 || !square {
        Route::Stock
    } else if c_in < CONCAT_TAPS_BELOW_CHANNELS {
        Route::Taps
    } else if h.max(w) <= MATMUL_CONV_MAX_SIDE {
        Route::Unfold
    } else {
        Route::Stock
    }
}

/// `conv.forward(x)` by the route measured fastest for its shape ([`route`]). Same result
/// (relative error < 1e-5, gradients included; tested per route).
pub fn conv2d_lowered(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    match (route(conv, &x), conv.padding.clone()) {
        (Route::Taps, PaddingConfig2d::Explicit(padding, ..)) => conv2d_taps(
            x,
            conv.weight.val(),
            conv.bias.as_ref().map(|b| b.val()),
            conv.stride[0],
            padding,
        ),
        (Route::Unfold, _) => conv_as_matmul(conv, x),
        _ => conv.forward(x),
    }
}

/// A dense convolution as `unfold` + one matrix product with the OIHW weight read as
/// `[C_out, C_in·k·k]` (a free reshape), plus bias. Same result as `conv.forward` (checked in
/// the tests), gradients included.
pub fn conv_as_matmul(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let [batch, c_in, h, w] = x.dims();
    let [c_out, _, kh, kw] = conv.weight.val().dims();
    let PaddingConfig2d::Explicit(top, left, bottom, right) = conv.padding else {
        return conv.forward(x);
    };
    let x = x.pad(
        [(0, 0), (0, 0), (top, bottom), (left, right)],
        burn::tensor::ops::PadMode::Constant(0.0),
    );
    let ho = (h + top + bottom - kh) / conv.stride[0] + 1;
    let wo = (w + left + right - kw) / conv.stride[1] + 1;
    let cols = burn::tensor::module::unfold4d(
        x,
        [kh, kw],
        burn::tensor::ops::UnfoldOptions::new(conv.stride, [0, 0], [1, 1]),
    );
    let weight = conv.weight.val().reshape([1, c_out, c_in * kh * kw]);
    let mut y = weight.matmul(cols);
    if let Some(bias) = &conv.bias {
        y = y + bias.val().reshape([1, c_out, 1]);
    }
    y.reshape([batch, c_out, ho, wo])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::{Device, Distribution};

    fn rel(a: Tensor<4>, b: Tensor<4>) -> f32 {
        let d = (a - b.clone()).square().sum().into_scalar::<f32>().sqrt();
        d / b.square().sum().into_scalar::<f32>().sqrt()
    }

    /// Forward, input gradient and weight gradient of `lowered` against burn's conv2d.
    fn check(
        (c_in, c_out, k, stride, pad): (usize, usize, usize, usize, usize),
        [batch, h, w]: [usize; 3],
        lowered: impl Fn(&Conv2d, Tensor<4>) -> Tensor<4>,
    ) {
        let device = Device::flex().autodiff();
        let conv = Conv2dConfig::new([c_in, c_out], [k, k])
            .with_stride([stride, stride])
            .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
            .init(&device);
        let x = Tensor::<4>::random([batch, c_in, h, w], Distribution::Normal(0.0, 1.0), &device)
            .require_grad();
        let stock = conv.forward(x.clone());
        let ours = lowered(&conv, x.clone());
        let case = format!("{c_in}→{c_out} k{k} s{stride} p{pad} on {batch}×{h}×{w}");
        assert_eq!(stock.dims(), ours.dims(), "{case}");
        let e = rel(ours.clone(), stock.clone());
        assert!(e < 1e-5, "{case}: forward relative error {e:e}");
        // A weighted sum, so every output position carries a different gradient.
        let weights = Tensor::<4>::random(stock.dims(), Distribution::Normal(0.0, 1.0), &device);
        let g_stock = (stock * weights.clone()).sum().backward();
        let g_ours = (ours * weights).sum().backward();
        let e = rel(
            x.grad(&g_ours).expect("grad"),
            x.grad(&g_stock).expect("grad"),
        );
        assert!(e < 1e-5, "{case}: input gradient relative error {e:e}");
        let e = rel(
            conv.weight.grad(&g_ours).expect("grad"),
            conv.weight.grad(&g_stock).expect("grad"),
        );
        assert!(e < 1e-5, "{case}: weight gradient relative error {e:e}");
    }

    #[test]
    fn taps_equal_burn_conv_with_gradients_for_odd_sizes() {
        let taps = |conv: &Conv2d, x: Tensor<4>| {
            conv2d_taps(
                x,
                conv.weight.val(),
                conv.bias.as_ref().map(|b| b.val()),
                conv.stride[0],
                match conv.padding {
                    PaddingConfig2d::Explicit(p, ..) => p,
                    _ => unreachable!("explicit padding above"),
                },
            )
        };
        // The RGB stem (5×5 s2 p2) and wider inputs (exact for any channel count), odd and
        // non-square maps, batch 3, stride 1 and 2, odd input sides with stride 2.
        check((3, 8, 5, 2, 2), [3, 17, 12], taps);
        check((3, 8, 5, 2, 2), [1, 16, 16], taps);
        check((40, 16, 3, 2, 1), [3, 9, 14], taps);
        check((40, 16, 3, 1, 1), [2, 7, 5], taps);
        check((33, 12, 3, 2, 0), [1, 8, 11], taps);
    }

    #[test]
    fn lowered_equals_burn_conv_on_every_route() {
        // Inference (no gradient wanted), route by route: concatenated taps (3 channels),
        // unfold + matmul (≤ 28 px), stock conv (56 px), stock 1×1.
        let device = Device::flex();
        for ((c_in, c_out, k, stride, pad), [batch, h, w], expected) in [
            ((3, 16, 5, 2, 2), [3, 30, 26], Route::Taps),
            ((32, 16, 3, 1, 1), [3, 28, 19], Route::Unfold),
            ((32, 16, 3, 2, 1), [1, 14, 14], Route::Unfold),
            ((32, 8, 3, 2, 1), [1, 56, 40], Route::Stock),
            ((34, 32, 1, 1, 0), [2, 28, 28], Route::Stock),
        ] {
            let conv = Conv2dConfig::new([c_in, c_out], [k, k])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
                .init(&device);
            let x =
                Tensor::<4>::random([batch, c_in, h, w], Distribution::Normal(0.0, 1.0), &device);
            assert_eq!(route(&conv, &x), expected, "{c_in}→{c_out} k{k} on {h}×{w}");
            let e = rel(conv2d_lowered(&conv, x.clone()), conv.forward(x));
            assert!(e < 1e-5, "{expected:?}: forward relative error {e:e}");
        }
        // Training: burn's conv, whose backward is the fastest.
        let device = Device::flex().autodiff();
        let conv = Conv2dConfig::new([3, 8], [5, 5])
            .with_stride([2, 2])
            .with_padding(PaddingConfig2d::Explicit(2, 2, 2, 2))
            .init(&device);
        let x = Tensor::<4>::random([1, 3, 20, 20], Distribution::Normal(0.0, 1.0), &device);
        assert_eq!(route(&conv, &x), Route::Stock);
    }
}
