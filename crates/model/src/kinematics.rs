//! The unicycle integrator as burn tensor ops (reference §10), so gradients flow from poses
//! to velocity commands.
//!
//! Frame: the camera frame of the current image, `x` right, `z` forward, metres; the robot
//! starts at the origin heading +z. Each step applies the exact constant-twist arc of
//! `(v_k, ω_k)` over `dt` (not an Euler step) in the moving body frame:
//! `z_k = v dt sinc(ω dt)`, `x_k = −v dt sinc(ω dt / 2) sin(ω dt / 2)`, heading `θ_k = −ω dt`.

use burn::tensor::Tensor;

/// Poses after each step, `[batch, horizon]` each, in the current camera frame.
#[derive(Debug, Clone)]
pub struct CameraTrajectory {
    /// Lateral position after step k, metres, +x = right.
    pub x_m: Tensor<2>,
    /// Forward position after step k, metres, +z = forward.
    pub z_m: Tensor<2>,
    /// Accumulated heading after step k, radians, about the camera y axis (down): a left
    /// turn (ω > 0) makes it negative, as the official `θ_k = −ω_k dt`.
    pub heading_rad: Tensor<2>,
}

impl CameraTrajectory {
    /// Final position `[batch, 2]` as `(x, z)` metres, the pose J_pose compares to the label.
    pub fn final_position(&self) -> Tensor<2> {
        let [_, n] = self.x_m.dims();
        Tensor::cat(
            vec![
                self.x_m.clone().narrow(1, n - 1, 1),
                self.z_m.clone().narrow(1, n - 1, 1),
            ],
            1,
        )
    }

    /// The first `steps` positions in the robot convention `[batch, steps, 2]` as
    /// (forward, left) = `(z, −x)` metres, the layout of the NoMaD teacher.
    pub fn robot_forward_left(&self, steps: usize) -> Tensor<3> {
        let forward = self.z_m.clone().narrow(1, 0, steps);
        let left = self.x_m.clone().narrow(1, 0, steps).neg();
        Tensor::stack(vec![forward, left], 2)
    }
}

/// `sin(a)/a` with its Taylor series near 0, so value and gradient stay finite at `a = 0`
/// exactly (the official `+1e-9` trick gives NaN at `a = −1e-9` in f32).
pub fn sinc(a: Tensor<2>) -> Tensor<2> {
    const SERIES_BELOW: f64 = 1e-3;
    let near_zero = a.clone().abs().lower_elem(SERIES_BELOW);
    // The masked-out branch must not see a = 0 either, or its NaN gradient leaks through.
    let safe = a.clone().mask_fill(near_zero.clone(), 1.0);
    let ratio = safe.clone().sin() / safe;
    let a2 = a.clone() * a;
    // 1 − a²/6 + a⁴/120: the next term is below 3e-22 for |a| < 1e-3.
    let series = (a2.clone() * (a2 / 120.0 - 1.0 / 6.0)) + 1.0;
    ratio.mask_where(near_zero, series)
}

/// Integrates `v [batch, N]` (m/s) and `ω [batch, N]` (rad/s, + = left) over `dt_s` steps.
pub fn integrate(v_mps: Tensor<2>, w_radps: Tensor<2>, dt_s: f64) -> CameraTrajectory {
    assert_eq!(
        v_mps.dims(),
        w_radps.dims(),
        "v and ω must have the same [batch, horizon] shape"
    );
    let angle = w_radps * dt_s;
    let step = v_mps * dt_s;
    // Arc displacement of one step in the frame at its start.
    let z_local = step.clone() * sinc(angle.clone());
    let half = angle.clone() / 2.0;
    let x_local = (step * sinc(half.clone()) * half.sin()).neg();
    // Heading before step k: exclusive cumulative sum of θ_j = −ω_j dt.
    let theta = angle.neg();
    let heading_after = theta.clone().cumsum(1);
    let heading_before = heading_after.clone() - theta;
    let (cos, sin) = (heading_before.clone().cos(), heading_before.sin());
    let dx = cos.clone() * x_local.clone() + sin.clone() * z_local.clone();
    let dz = cos * z_local - sin * x_local;
    CameraTrajectory {
        x_m: dx.cumsum(1),
        z_m: dz.cumsum(1),
        heading_rad: heading_after,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{DType, Device, TensorData};

    fn tensor(values: Vec<f64>, shape: [usize; 2], device: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(values, shape), (device, DType::F64))
    }

    fn values(t: Tensor<2>) -> Vec<f64> {
        t.into_data().try_into_vec_as::<f64>().expect("f64 data")
    }

    /// The official integrator: 3×3 homogeneous transforms composed by right-multiplication.
    fn reference_matrix_loop(v: &[f64], w: &[f64], dt: f64) -> Vec<(f64, f64)> {
        let mut t = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]; // (x, z) affine
        let mut out = Vec::new();
        for (&v, &w) in v.iter().zip(w) {
            let th = -w * dt;
            let (zk, xk) = if w.abs() < 1e-12 {
                (v * dt, 0.0)
            } else {
                ((v / w) * (w * dt).sin(), -(v / w) * (1.0 - (w * dt).cos()))
            };
            // Rotation about y by th: x' = cos x + sin z, z' = −sin x + cos z.
            let local = [
                [th.cos(), th.sin(), xk],
                [-th.sin(), th.cos(), zk],
                [0.0, 0.0, 1.0],
            ];
            let mut next = [[0.0; 3]; 3];
            for (i, row) in next.iter_mut().enumerate() {
                for (j, cell) in row.iter_mut().enumerate() {
                    *cell = (0..3).map(|k| t[i][k] * local[k][j]).sum();
                }
            }
            t = next;
            out.push((t[0][2], t[1][2]));
        }
        out
    }

    #[test]
    fn reference_test_vectors() {
        // Reference §10: (v, ω) constant over 24 steps; (X, Z) after steps 1, 8, 24.
        let cases = [
            (0.5, 0.0, [(0.0, 0.1665), (0.0, 1.332), (0.0, 3.996)]),
            (
                0.5,
                1.0,
                [
                    (-0.027467, 0.163440),
                    (-0.944052, 0.229821),
                    (-0.568790, 0.495245),
                ],
            ),
            (
                0.5,
                -0.5,
                [
                    (0.013829, 0.165732),
                    (0.763467, 0.971623),
                    (1.656666, -0.754182),
                ],
            ),
            (
                0.25,
                0.3,
                [
                    (-0.004155, 0.083112),
                    (-0.252266, 0.597332),
                    (-1.446475, 0.564359),
                ],
            ),
        ];
        let device = Device::flex();
        for (v, w, expected) in cases {
            let traj = integrate(
                tensor(vec![v; 24], [1, 24], &device),
                tensor(vec![w; 24], [1, 24], &device),
                0.333,
            );
            let (x, z) = (values(traj.x_m), values(traj.z_m));
            for (step, (ex, ez)) in [0, 7, 23].into_iter().zip(expected) {
                // The table has 6 decimals; ours is the exact arc (the official sinc uses
                // π ≈ 3.141592, a 2e-7 relative difference).
                assert!(
                    (x[step] - ex).abs() < 1e-5,
                    "v={v} w={w} step {step}: x {} vs {ex}",
                    x[step]
                );
                assert!(
                    (z[step] - ez).abs() < 1e-5,
                    "v={v} w={w} step {step}: z {} vs {ez}",
                    z[step]
                );
            }
        }
    }

    #[test]
    fn matches_matrix_composition_for_varying_commands() {
        let device = Device::flex();
        let n = 24;
        let v: Vec<f64> = (0..n)
            .map(|k| 0.25 + 0.2 * (0.7 * k as f64).sin())
            .collect();
        let w: Vec<f64> = (0..n)
            .map(|k| {
                if k % 5 == 0 {
                    0.0
                } else {
                    0.9 * (1.3 * k as f64).cos()
                }
            })
            .collect();
        let traj = integrate(
            tensor(v.clone(), [1, n], &device),
            tensor(w.clone(), [1, n], &device),
            0.333,
        );
        let (x, z) = (values(traj.x_m), values(traj.z_m));
        for (k, (rx, rz)) in reference_matrix_loop(&v, &w, 0.333).into_iter().enumerate() {
            assert!(
                (x[k] - rx).abs() < 1e-12 && (z[k] - rz).abs() < 1e-12,
                "step {k}: ({}, {}) vs ({rx}, {rz})",
                x[k],
                z[k]
            );
        }
    }

    /// Final pose (x + 2z, to mix both coordinates) as a scalar function of the commands.
    fn final_objective(v: &[f64], w: &[f64], device: &Device) -> f64 {
        let n = v.len();
        let traj = integrate(
            tensor(v.to_vec(), [1, n], device),
            tensor(w.to_vec(), [1, n], device),
            0.333,
        );
        let p = values(traj.final_position());
        p[0] + 2.0 * p[1]
    }

    fn check_gradients(v: Vec<f64>, w: Vec<f64>) {
        let device = Device::flex().autodiff();
        let n = v.len();
        let vt = tensor(v.clone(), [1, n], &device).require_grad();
        let wt = tensor(w.clone(), [1, n], &device).require_grad();
        let traj = integrate(vt.clone(), wt.clone(), 0.333);
        let p = traj.final_position();
        let objective = p.clone().narrow(1, 0, 1) + p.narrow(1, 1, 1) * 2.0;
        let grads = objective.sum().backward();
        let gv = values(vt.grad(&grads).expect("grad v"));
        let gw = values(wt.grad(&grads).expect("grad w"));
        let plain = Device::flex();
        let eps = 1e-6;
        for k in 0..n {
            for (which, grad) in [("v", &gv), ("w", &gw)] {
                let (mut plus_v, mut plus_w) = (v.clone(), w.clone());
                let (mut minus_v, mut minus_w) = (v.clone(), w.clone());
                if which == "v" {
                    plus_v[k] += eps;
                    minus_v[k] -= eps;
                } else {
                    plus_w[k] += eps;
                    minus_w[k] -= eps;
                }
                let fd = (final_objective(&plus_v, &plus_w, &plain)
                    - final_objective(&minus_v, &minus_w, &plain))
                    / (2.0 * eps);
                assert!(grad[k].is_finite(), "∂/∂{which}_{k} is not finite");
                let rel = (grad[k] - fd).abs() / fd.abs().max(1e-3);
                assert!(
                    rel <= 1e-6,
                    "∂/∂{which}_{k}: autodiff {} vs finite difference {fd} (rel {rel:e})",
                    grad[k]
                );
            }
        }
    }

    #[test]
    fn gradients_match_central_finite_differences_f64() {
        let v: Vec<f64> = (0..24)
            .map(|k| 0.3 + 0.15 * (0.4 * k as f64).cos())
            .collect();
        let w: Vec<f64> = (0..24)
            .map(|k| 0.8 * (0.9 * k as f64 + 0.3).sin())
            .collect();
        check_gradients(v, w);
    }

    #[test]
    fn gradients_are_finite_and_correct_at_zero_turn_rate() {
        // ω = 0 exactly for every step: sinc(0) and its derivative must not be 0/0.
        let v: Vec<f64> = (0..24).map(|k| 0.2 + 0.01 * k as f64).collect();
        check_gradients(v, vec![0.0; 24]);
    }
}
