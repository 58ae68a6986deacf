//! AdamW in one host pass per parameter, with burn's `AdamW` arithmetic.
//!
//! burn 0.22's `AdamW` runs its update as about a dozen tensor ops per parameter (scale and add
//! each moment, square, two bias corrections, square root, divide, decay, subtract), each a
//! pass over memory that allocates its result: for `official()` (18.6 M parameters) 110 ms of
//! a 1.7-s training step at batch 16 (`lelan bench --train`). [`FusedAdamW`] reads the
//! parameter, its gradient and both moments once and writes the three results once, in
//! parallel over fixed chunks. Every value goes through the same f32 operations in the same
//! order as burn's (no fused multiply-adds, the scalars rounded to f32 as flex rounds them), so
//! the parameters and moments are bit for bit burn's (tested over several steps), and its state
//! is burn's `AdamWState`: checkpoints written with either load into the other.
//!
//! Only the plain configuration the trainer uses: no AMSGrad, no cautious weight decay, no
//! gradient clipping. Tensors that are not f32 take burn's `AdamW` itself. On a GPU device
//! the pass would copy every parameter to the host and back; the trainer takes it only with
//! the host FiLM path (CPU devices).

use burn::optim::{AdamW, AdamWConfig, AdamWState, AdaptiveMomentumState, LearningRate, Optimizer};
use burn::tensor::{DType, Device, Tensor, TensorData};
use rayon::prelude::*;

/// AdamW (decoupled weight decay), fused on the host (module docs).
#[derive(Clone)]
pub struct FusedAdamW {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    weight_decay: f32,
    /// For what the fused pass does not take.
    fallback: AdamW,
}

impl std::fmt::Debug for FusedAdamW {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FusedAdamW")
            .field("beta_1", &self.beta_1)
            .field("beta_2", &self.beta_2)
            .field("epsilon", &self.epsilon)
            .field("weight_decay", &self.weight_decay)
            .finish()
    }
}

/// Values per parallel task.
const CHUNK: usize = 1 << 14;

/// One step's scalars, as burn computes them and flex rounds them.
#[derive(Debug, Clone, Copy)]
struct Scalars {
    factor_1: f32,
    factor_2: f32,
    beta_1: f32,
    beta_2: f32,
    correction_1: f32,
    correction_2: f32,
    epsilon: f32,
    keep: f32,
    lr: f32,
    first: bool,
}

/// The update of one chunk, under `pulp`'s run-time dispatch so that its loop vectorises at
/// the machine's width (AVX2: 8 lanes, where our baseline build has SSE2's 4). Division and
/// square root round exactly at any width and nothing is contracted into an FMA, so the bits
/// are the plain loop's.
struct Update<'a> {
    p: &'a mut [f32],
    m: &'a mut [f32],
    v: &'a mut [f32],
    g: &'a [f32],
    s: Scalars,
}

impl pulp::WithSimd for Update<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Self { p, m, v, g, s } = self;
        for (((p, m), v), g) in p.iter_mut().zip(m).zip(v).zip(g) {
            // burn: m·β1 + g·(1−β1), v·β2 + g²·(1−β2) (the first step: g·(1−β1), g²·(1−β2)).
            let (gm, gv) = (*g * s.factor_1, (*g * *g) * s.factor_2);
            if s.first {
                (*m, *v) = (gm, gv);
            } else {
                (*m, *v) = (*m * s.beta_1 + gm, *v * s.beta_2 + gv);
            }
            let delta = (*m / s.correction_1) / ((*v / s.correction_2).sqrt() + s.epsilon);
            *p = *p * s.keep - delta * s.lr;
        }
    }
}

impl FusedAdamW {
    /// PyTorch's and burn's moment decays (0.9, 0.999), `epsilon` (PyTorch's default 1e-8,
    /// burn's 1e-5) and decoupled `weight_decay`.
    pub fn new(epsilon: f32, weight_decay: f32) -> Self {
        let (beta_1, beta_2) = (0.9, 0.999);
        Self {
            beta_1,
            beta_2,
            epsilon,
            weight_decay,
            fallback: AdamWConfig::new()
                .with_beta_1(beta_1)
                .with_beta_2(beta_2)
                .with_epsilon(epsilon)
                .with_weight_decay(weight_decay)
                .build(),
        }
    }
}

/// The f32 values of host data (checked to be f32), in place.
fn values(data: &mut TensorData) -> &mut [f32] {
    data.as_mut_slice::<f32>().expect("checked to be f32")
}

impl Optimizer for FusedAdamW {
    type State<const D: usize> = AdamWState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let f32s = [tensor.dtype(), grad.dtype()]
            .iter()
            .all(|d| *d == DType::F32)
            && state.as_ref().is_none_or(|s| {
                s.momentum.max_moment_2.is_none()
                    && s.momentum.moment_1.dtype() == DType::F32
                    && s.momentum.moment_2.dtype() == DType::F32
            });
        if !f32s {
            return self.fallback.step(lr, tensor, grad, state);
        }
        let (device, shape) = (tensor.device(), tensor.shape());
        let (time, moments) = match state {
            Some(s) => (
                s.momentum.time + 1,
                Some((
                    s.momentum.moment_1.into_data(),
                    s.momentum.moment_2.into_data(),
                )),
            ),
            None => (1, None),
        };
        let t = time as i32;

        // Moved to the host without copies where the tensors are held once (flex).
        let mut p_data = tensor.into_data();
        let mut g_data = grad.into_data();
        let n = g_data.num_elements();
        let (mut m_data, mut v_data, first) = match moments {
            Some((m, v)) => (m, v, false),
            None => {
                let zeros = || TensorData::new(vec![0.0f32; n], shape.clone());
                (zeros(), zeros(), true)
            }
        };
        let (p, g) = (values(&mut p_data), &*values(&mut g_data));
        let (m, v) = (values(&mut m_data), values(&mut v_data));
        // The scalars as burn computes them and flex rounds them (`scalar as f32`).
        let scalars = Scalars {
            factor_1: 1.0 - self.beta_1,
            factor_2: 1.0 - self.beta_2,
            beta_1: self.beta_1,
            beta_2: self.beta_2,
            correction_1: 1f32 - self.beta_1.powi(t),
            correction_2: 1f32 - self.beta_2.powi(t),
            epsilon: self.epsilon,
            // burn skips the decay when its rate is 0; the factor is then exactly 1 and `p·1 = p`.
            keep: (1.0 - lr * f64::from(self.weight_decay)) as f32,
            lr: lr as f32,
            first,
        };
        p.par_chunks_mut(CHUNK)
            .zip(m.par_chunks_mut(CHUNK))
            .zip(v.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK)))
            .for_each(|((p, m), (v, g))| {
                let n = p.len();
                pulp::Arch::new().dispatch(Update {
                    p,
                    m: &mut m[..n],
                    v: &mut v[..n],
                    g: &g[..n],
                    s: scalars,
                })
            });
        let tensor = |data: TensorData| Tensor::<D>::from_data(data, &device);
        let state = AdamWState::new(AdaptiveMomentumState::new(
            time,
            tensor(m_data),
            tensor(v_data),
        ));
        (tensor(p_data), Some(state))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        AdamW::to_device(state, device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn bits<const D: usize>(t: &Tensor<D>) -> Vec<u32> {
        t.clone()
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32")
            .iter()
            .map(|v| v.to_bits())
            .collect()
    }

    /// Six steps (the first without state) with weight decay and a changing learning rate,
    /// on shapes that fill part of a chunk and several chunks: the parameter and both moments
    /// are burn's bits.
    #[test]
    fn fused_adamw_is_burns_adamw_bit_for_bit() {
        let device = Device::flex();
        for (decay, epsilon) in [(0.01, 1e-8), (0.0, 1e-5)] {
            let config = AdamWConfig::new()
                .with_epsilon(epsilon)
                .with_weight_decay(decay);
            let (ours, burns) = (FusedAdamW::new(epsilon, decay), config.build());
            for shape in [[3, 5], [129, 257]] {
                let mut a = Tensor::<2>::random(shape, Distribution::Normal(0.0, 1.0), &device);
                let mut b = a.clone();
                let (mut sa, mut sb) = (None, None);
                for step in 0..6 {
                    let grad = Tensor::<2>::random(shape, Distribution::Normal(0.0, 0.1), &device);
                    let lr = 1e-3 / (1.0 + step as f64);
                    (a, sa) = ours.step(lr, a, grad.clone(), sa);
                    (b, sb) = burns.step(lr, b, grad, sb);
                    let (x, y) = (sa.as_ref().expect("state"), sb.as_ref().expect("state"));
                    assert_eq!(bits(&a), bits(&b), "{shape:?} step {step}: parameter");
                    assert_eq!(x.momentum.time, y.momentum.time);
                    assert_eq!(bits(&x.momentum.moment_1), bits(&y.momentum.moment_1));
                    assert_eq!(bits(&x.momentum.moment_2), bits(&y.momentum.moment_2));
                }
            }
        }
    }
}
