//! Matrix products with few rows and a large weight: `x[m, k] × W[k, n]` for the last three
//! stride-2 convolutions of the official FiLM network, whose outputs at 224×224 hold 49, 16
//! and 4 positions (`m`) while their weights hold 1.2 M, 4.7 M and 9.4 M values (61 MB).
//!
//! At such `m` the work is streaming the weight once, and the general product (gemm through
//! burn) runs them at 55–100 GFLOP/s, below the rate at which these two cores read memory
//! (`lelan bench --layers`). Here the weight is laid out once, at load, in column tiles of
//! four SIMD vectors (`[⌈n / tile⌉, k, tile]`, the last one padded with zero columns), so
//! each tile is one contiguous stream, and the
//! product runs one task per tile: per block of [`ThinProduct::BLOCK_K`] values of `k`, an
//! `m`-by-tile register block accumulates in f32 by fused multiply-adds, and each block's sums
//! are added in f64. That is more accurate than the general product's f32 sums over whole
//! cache blocks (a few hundred values of `k`, then f32 between blocks), not the same bits; the
//! tests bound it against a float64 product. Every task sums in the same order, so the result
//! does not depend on the threads.
//!
//! SIMD through `pulp` (AVX-512 or AVX2 + FMA, chosen at run time; scalar elsewhere): safe
//! code, as the workspace forbids `unsafe`.

use pulp::{Arch, Simd, WithSimd};
use rayon::prelude::*;

/// `W[k, n]` laid out for [`ThinProduct::multiply`].
#[derive(Debug, Clone)]
pub struct ThinProduct {
    /// `[⌈n / tile⌉, k, tile]`, the last tile's columns past `n` zero.
    packed: Vec<f32>,
    k: usize,
    n: usize,
    tile: usize,
}

/// Vectors per register block row (the tile width is this many SIMD vectors).
const VECTORS: usize = 4;
/// Rows per register block.
const ROWS: usize = 4;

/// The SIMD width `pulp` picks on this machine, in f32 lanes.
fn lanes() -> usize {
    struct Lanes;
    impl WithSimd for Lanes {
        type Output = usize;
        #[inline(always)]
        fn with_simd<S: Simd>(self, _: S) -> usize {
            S::F32_LANES
        }
    }
    Arch::new().dispatch(Lanes)
}

impl ThinProduct {
    /// Values of `k` summed in f32 before their sum is added in f64.
    pub const BLOCK_K: usize = 64;

    /// `w`: `[k, n]` row-major. When `n` is not a multiple of the tile width (64 with
    /// AVX-512, 32 with AVX2), the last tile is padded with zero columns, whose products are
    /// computed and dropped. An error when the sizes disagree or one is zero.
    pub fn new(w: &[f32], dims: [usize; 2]) -> Result<Self, crate::CpuError> {
        Self::build(w, dims).map_err(crate::CpuError::Layer)
    }

    /// [`ThinProduct::new`] with the error as text, for the callers inside this crate.
    pub(crate) fn build(w: &[f32], [k, n]: [usize; 2]) -> Result<Self, String> {
        let tile = VECTORS * lanes();
        if w.len() != k * n {
            return Err(format!("weight holds {} values, not {k}·{n}", w.len()));
        }
        if k == 0 || n == 0 {
            return Err(format!("[{k}, {n}]: an empty weight"));
        }
        let tiles = n.div_ceil(tile);
        let mut packed = Vec::with_capacity(tiles * k * tile);
        for t in 0..tiles {
            let columns = tile.min(n - t * tile);
            for row in w.chunks_exact(n) {
                packed.extend_from_slice(&row[t * tile..][..columns]);
                packed.resize(packed.len() + tile - columns, 0.0);
            }
        }
        Ok(Self { packed, k, n, tile })
    }

    /// `[k, n]`.
    pub fn dims(&self) -> [usize; 2] {
        [self.k, self.n]
    }

    /// `x` `[m, k]` row-major → `x × W` `[m, n]`.
    pub fn multiply(&self, x: &[f32], m: usize) -> Vec<f32> {
        assert_eq!(x.len(), m * self.k, "rows are not [{m}, {}]", self.k);
        let (k, tile) = (self.k, self.tile);
        let tiles: Vec<Vec<f32>> = self
            .packed
            .par_chunks_exact(k * tile)
            .map(|w| Arch::new().dispatch(Tile { x, m, k, w, tile }))
            .collect();
        let mut y = vec![0.0f32; m * self.n];
        for (t, out) in tiles.iter().enumerate() {
            let columns = tile.min(self.n - t * tile);
            for (row, src) in y.chunks_exact_mut(self.n).zip(out.chunks_exact(tile)) {
                row[t * tile..][..columns].copy_from_slice(&src[..columns]);
            }
        }
        y
    }
}

/// One column tile: `x` `[m, k]` × `w` `[k, tile]` → `[m, tile]`.
struct Tile<'a> {
    x: &'a [f32],
    m: usize,
    k: usize,
    w: &'a [f32],
    tile: usize,
}

impl WithSimd for Tile<'_> {
    type Output = Vec<f32>;

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> Vec<f32> {
        let Self { x, m, k, w, tile } = self;
        debug_assert_eq!(tile, VECTORS * S::F32_LANES);
        let mut sums = vec![0.0f64; m * tile];
        let mut block = vec![0.0f32; ROWS * tile];
        for k0 in (0..k).step_by(ThinProduct::BLOCK_K) {
            let k1 = (k0 + ThinProduct::BLOCK_K).min(k);
            let w = &w[k0 * tile..k1 * tile];
            for m0 in (0..m).step_by(ROWS) {
                let rows = (m - m0).min(ROWS);
                let x = &x[m0 * k..(m0 + rows) * k];
                match rows {
                    4 => register_block::<S, 4>(simd, x, k, k0..k1, w, &mut block),
                    3 => register_block::<S, 3>(simd, x, k, k0..k1, w, &mut block),
                    2 => register_block::<S, 2>(simd, x, k, k0..k1, w, &mut block),
                    _ => register_block::<S, 1>(simd, x, k, k0..k1, w, &mut block),
                }
                let sums = &mut sums[m0 * tile..(m0 + rows) * tile];
                for (s, b) in sums.iter_mut().zip(&block) {
                    *s += f64::from(*b);
                }
            }
        }
        sums.into_iter().map(|s| s as f32).collect()
    }
}

/// `R` rows of `x` (`[R, k]`) over `ks` × `w` (`[ks.len(), tile]`) → `out` `[R, tile]`, each
/// sum in f32 from zero by fused multiply-adds in order of `k`.
#[inline(always)]
fn register_block<S: Simd, const R: usize>(
    simd: S,
    x: &[f32],
    k: usize,
    ks: std::ops::Range<usize>,
    w: &[f32],
    out: &mut [f32],
) {
    let tile = VECTORS * S::F32_LANES;
    let mut acc = [[simd.splat_f32s(0.0); VECTORS]; R];
    let x_rows: [&[f32]; R] = std::array::from_fn(|r| &x[r * k + ks.start..r * k + ks.end]);
    for (i, w_row) in w.chunks_exact(tile).enumerate() {
        let (v, _) = S::as_simd_f32s(w_row);
        for (acc_r, x_r) in acc.iter_mut().zip(&x_rows) {
            let a = simd.splat_f32s(x_r[i]);
            for (acc_v, v) in acc_r.iter_mut().zip(v) {
                *acc_v = simd.mul_add_f32s(a, *v, *acc_v);
            }
        }
    }
    for (acc_r, out_r) in acc.iter().zip(out.chunks_exact_mut(tile)) {
        let (dst, _) = S::as_mut_simd_f32s(out_r);
        dst.copy_from_slice(acc_r);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..len)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect()
    }

    /// Against a float64 product: within a few f32 roundings of each output's scale
    /// (`Σ |x||w|`), for `m` from 1 to 17 (whole and partial register blocks) and `k` not a
    /// multiple of the block.
    #[test]
    fn thin_product_is_the_float64_product() {
        let tile = VECTORS * lanes();
        for &(m, k, n) in &[
            (4, 9 * 1024, 2 * tile),
            (17, 300, tile),
            (1, 5, 3 * tile),
            (6, 64, tile),
            // Ragged: a last tile of 1 and of tile − 1 columns, and a single partial tile.
            (5, 130, 2 * tile + 1),
            (3, 70, tile - 1),
            (2, 9, 3),
        ] {
            let x = values(m * k, m as u64);
            let w = values(k * n, k as u64);
            let p = ThinProduct::build(&w, [k, n]).expect("prepares");
            let y = p.multiply(&x, m);
            for i in 0..m {
                for j in 0..n {
                    let (exact, scale) = (0..k).fold((0.0f64, 0.0f64), |(s, a), kk| {
                        let t = f64::from(x[i * k + kk]) * f64::from(w[kk * n + j]);
                        (s + t, a + t.abs())
                    });
                    let err = (f64::from(y[i * n + j]) - exact).abs();
                    // One f32 rounding per block sum (at most 64 terms) plus the final one.
                    let bound = scale * f64::from(f32::EPSILON) * 70.0;
                    assert!(err <= bound, "({m},{k},{n}) [{i},{j}]: {err:e} > {bound:e}");
                }
            }
            assert_eq!(y, p.multiply(&x, m), "a second call gives the same bits");
        }
    }

    /// The order the module docs state, reproduced one output at a time: each block of
    /// `BLOCK_K` values of `k` by fused multiply-adds in f32 from zero, the blocks added in
    /// f64. The same bits, so a product that summed otherwise (one f32 chain, the blocks in
    /// f32, another block length) would fail here even where it meets the float64 bound.
    #[test]
    fn thin_product_sums_in_the_documented_order() {
        let tile = VECTORS * lanes();
        for &(m, k, n) in &[
            (5, 150, 2 * tile),
            (16, 4608, tile),
            (1, 64, tile),
            (4, 100, tile + 7),
        ] {
            let x = values(m * k, 7 + m as u64);
            let w = values(k * n, 11 + k as u64);
            let y = ThinProduct::build(&w, [k, n])
                .expect("prepares")
                .multiply(&x, m);
            for i in 0..m {
                for j in 0..n {
                    let mut total = 0.0f64;
                    for k0 in (0..k).step_by(ThinProduct::BLOCK_K) {
                        let block = (k0..(k0 + ThinProduct::BLOCK_K).min(k))
                            .fold(0.0f32, |acc, kk| x[i * k + kk].mul_add(w[kk * n + j], acc));
                        total += f64::from(block);
                    }
                    assert_eq!(
                        y[i * n + j].to_bits(),
                        (total as f32).to_bits(),
                        "({m},{k},{n}) [{i},{j}]"
                    );
                }
            }
        }
    }

    #[test]
    fn refuses_a_weight_of_the_wrong_size() {
        let tile = VECTORS * lanes();
        let e = ThinProduct::build(&[0.0; 5], [2, tile]).expect_err("too short");
        assert!(e.contains("holds 5 values"), "{e}");
        let e = ThinProduct::build(&[], [0, 4]).expect_err("empty");
        assert!(e.contains("[0, 4]"), "{e}");
    }
}
