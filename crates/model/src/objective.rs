//! The three training objectives as the official code computes them (reference §11).

use burn::tensor::Tensor;

use crate::kinematics::CameraTrajectory;

/// Spacing that turns the NoMaD teacher's normalised waypoints into metres
/// (`metric_waypoint_spacing` of every LeLaN dataset).
pub const TEACHER_WAYPOINT_SPACING_M: f64 = 0.12;

/// J_col is switched off for samples whose target is this close ahead or closer, metres
/// (the code tests the forward coordinate z only; the paper writes |p̃| < 1).
pub const COLLISION_MASK_MAX_Z_M: f64 = 1.0;

/// The objectives of one batch, each a `[1]` tensor, kept apart for logging.
#[derive(Debug, Clone)]
pub struct Objectives {
    /// `mse(final (x, z), target (x, z))` over batch × 2.
    pub pose: Tensor<1>,
    /// Mean squared step-to-step change of v plus that of ω.
    pub smooth: Tensor<1>,
    /// Mean squared distance of the first teacher-length poses to the teacher, over the samples
    /// whose target is farther than 1 m ahead; `None` without a teacher.
    pub collision: Option<Tensor<1>>,
}

impl Objectives {
    /// `J_pose + J_smooth + w_col · J_col` (J_col counts only when present).
    pub fn total(&self, collision_weight: f64) -> Tensor<1> {
        let base = self.pose.clone() + self.smooth.clone();
        match &self.collision {
            Some(col) if collision_weight != 0.0 => base + col.clone() * collision_weight,
            _ => base,
        }
    }
}

/// J_pose: `target_m` is `[batch, 2]` as `(x, z)` metres in the current camera frame.
pub fn pose_objective(trajectory: &CameraTrajectory, target_m: Tensor<2>) -> Tensor<1> {
    (trajectory.final_position() - target_m).square().mean()
}

/// J_smooth over `v`, `ω` `[batch, N]`.
pub fn smooth_objective(v_mps: Tensor<2>, w_radps: Tensor<2>) -> Tensor<1> {
    let step_change = |t: Tensor<2>| {
        let [_, n] = t.dims();
        (t.clone().narrow(1, 0, n - 1) - t.narrow(1, 1, n - 1))
            .square()
            .mean()
    };
    step_change(v_mps) + step_change(w_radps)
}

/// J_col: `teacher` is `[batch, steps, 2]` in normalised (forward, left) units; it is scaled
/// by 0.12 m and compared with the first `steps` poses. Samples with target z ≤ 1 m are masked;
/// the result is the mean over the unmasked samples' values, 0 when all are masked.
pub fn collision_objective(
    trajectory: &CameraTrajectory,
    target_m: Tensor<2>,
    teacher: Tensor<3>,
) -> Tensor<1> {
    let batch = teacher.dims()[0];
    let all = Tensor::<1>::ones([batch], &teacher.device());
    collision_objective_masked(trajectory, target_m, teacher, all)
}

/// [`collision_objective`] over the samples with `valid = 1` only (samples whose object has no
/// teacher trajectory count as masked).
pub fn collision_objective_masked(
    trajectory: &CameraTrajectory,
    target_m: Tensor<2>,
    teacher: Tensor<3>,
    valid: Tensor<1>,
) -> Tensor<1> {
    let [batch, steps, two] = teacher.dims();
    assert_eq!(
        two, 2,
        "teacher waypoints are (forward, left) pairs, got {two} values"
    );
    let policy = trajectory.robot_forward_left(steps);
    let per_sample = (policy - teacher * TEACHER_WAYPOINT_SPACING_M)
        .square()
        .sum_dim(2)
        .sum_dim(1)
        .reshape([batch]);
    let z = target_m.narrow(1, 1, 1).reshape([batch]);
    let keep = z.greater_elem(COLLISION_MASK_MAX_Z_M).float() * valid;
    let kept = keep.clone().sum();
    // Denominator: values per kept sample × kept samples, at least 1 so all-masked gives 0.
    (per_sample * keep).sum() / (kept.clamp_min(1.0) * (steps * 2) as f64)
}

/// J_clear, ours (not the official code's): how far the predicted poses reach into the
/// clearance of the obstacle points the labels saw. `obstacles_m` is `[batch, points, 2]`
/// robot frame `(forward, left)` metres and `valid` `[batch, points]` marks real points. Each
/// of the trajectory's poses adds `Σ_points max(0, clearance_m − |pose − point|)²`; the result
/// is the mean over poses and over the samples J_col keeps (target farther than 1 m ahead),
/// 0 when none is kept. Unlike J_col's one teacher it does not say which side to pass on, so
/// a left and a right swerve around the same obstacle do not average into a collision.
pub fn clearance_objective(
    trajectory: &CameraTrajectory,
    target_m: Tensor<2>,
    obstacles_m: Tensor<3>,
    valid: Tensor<2>,
    clearance_m: f64,
) -> Tensor<1> {
    let [batch, points, two] = obstacles_m.dims();
    assert_eq!(
        two, 2,
        "obstacle points are (forward, left) pairs, got {two} values"
    );
    let [_, steps] = trajectory.x_m.dims();
    // [batch, steps, 1, 2] − [batch, 1, points, 2]
    let poses = trajectory
        .robot_forward_left(steps)
        .reshape([batch, steps, 1, 2]);
    let diff = poses - obstacles_m.reshape([batch, 1, points, 2]);
    // A small floor keeps the gradient of the distance finite at a point on the path.
    let distance = (diff.square().sum_dim(3).reshape([batch, steps, points]) + 1e-8).sqrt();
    let intrusion = (distance.neg() + clearance_m).clamp_min(0.0).square();
    let per_sample = (intrusion * valid.reshape([batch, 1, points]))
        .sum_dim(2)
        .sum_dim(1)
        .reshape([batch]);
    let z = target_m.narrow(1, 1, 1).reshape([batch]);
    let keep = z.greater_elem(COLLISION_MASK_MAX_Z_M).float();
    let kept = keep.clone().sum();
    (per_sample * keep).sum() / (kept.clamp_min(1.0) * steps as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::integrate;
    use burn::tensor::{Device, TensorData};

    fn t2(v: Vec<f32>, shape: [usize; 2]) -> Tensor<2> {
        Tensor::from_data(TensorData::new(v, shape), &Device::flex())
    }

    fn scalar(t: Tensor<1>) -> f64 {
        t.into_scalar::<f32>() as f64
    }

    #[test]
    fn closed_forms_for_straight_commands() {
        // v = 0.5 for 24 steps of 0.333 s: final pose (0, 3.996); target (1, 2) gives
        // J_pose = ((0 − 1)² + (3.996 − 2)²)/2.
        let v = t2(vec![0.5; 48], [2, 24]);
        let w = t2(vec![0.0; 48], [2, 24]);
        let traj = integrate(v.clone(), w.clone(), 0.333);
        let target = t2(vec![1.0, 2.0, 1.0, 2.0], [2, 2]);
        let expected = (1.0 + (3.996f64 - 2.0).powi(2)) / 2.0;
        assert!((scalar(pose_objective(&traj, target.clone())) - expected).abs() < 1e-5);
        assert_eq!(scalar(smooth_objective(v, w)), 0.0);

        // Teacher = the policy's own path (in 0.12 m units) except sample 0 is off by 1 unit
        // in "left" at every step: its 16 values sum to 8 · 0.12².
        let mut teacher = Vec::new();
        for b in 0..2 {
            for k in 0..8 {
                let forward = 0.5 * 0.333 * (k + 1) as f64 / 0.12;
                teacher.push(forward as f32);
                teacher.push(if b == 0 { 1.0 } else { 0.0 });
            }
        }
        let teacher = Tensor::<3>::from_data(TensorData::new(teacher, [2, 8, 2]), &Device::flex());
        // Both targets 2 m ahead: both kept, mean over 32 values.
        let col = scalar(collision_objective(&traj, target, teacher.clone()));
        assert!(
            (col - 8.0 * 0.12f64.powi(2) / 32.0).abs() < 1e-7,
            "J_col {col}"
        );
        // Sample 1's target 0.5 m ahead: masked, mean over sample 0's 16 values only.
        let one_near = t2(vec![1.0, 2.0, 1.0, 0.5], [2, 2]);
        let col = scalar(collision_objective(&traj, one_near, teacher.clone()));
        assert!(
            (col - 8.0 * 0.12f64.powi(2) / 16.0).abs() < 1e-7,
            "J_col {col}"
        );
        // Both targets within 1 m ahead: everything masked, J_col = 0.
        let near = t2(vec![1.0, 0.5, 1.0, 1.0], [2, 2]);
        assert_eq!(scalar(collision_objective(&traj, near, teacher)), 0.0);
    }

    #[test]
    fn clearance_is_the_squared_intrusion_of_the_poses_into_each_point() {
        // Straight at 0.5 m/s for 24 steps of 0.333 s: pose k at forward 0.1665 (k + 1).
        let v = t2(vec![0.5; 24], [1, 24]);
        let w = t2(vec![0.0; 24], [1, 24]);
        let traj = integrate(v, w, 0.333);
        let target = t2(vec![0.0, 3.0], [1, 2]);
        // One point 1.0 m ahead, 0.1 m to the left, and a padding point on the path.
        let points = Tensor::<3>::from_data(
            TensorData::new(vec![1.0f32, 0.1, 0.5, 0.0], [1, 2, 2]),
            &Device::flex(),
        );
        let valid = t2(vec![1.0, 0.0], [1, 2]);
        let expected: f64 = (0..24)
            .map(|k| {
                let d = (0.1665 * (k + 1) as f64 - 1.0).hypot(0.1);
                (0.25 - d).max(0.0).powi(2)
            })
            .sum::<f64>()
            / 24.0;
        let got = scalar(clearance_objective(
            &traj,
            target.clone(),
            points.clone(),
            valid.clone(),
            0.25,
        ));
        assert!(
            expected > 1e-4 && (got - expected).abs() < 1e-6,
            "{got} against {expected}"
        );
        // A target within 1 m masks the sample.
        let near = t2(vec![0.0, 0.9], [1, 2]);
        assert_eq!(
            scalar(clearance_objective(&traj, near, points, valid, 0.25)),
            0.0
        );
    }

    #[test]
    fn clearance_gradients_match_finite_differences() {
        let device = Device::flex().autodiff();
        let n = 24;
        let v0 = Tensor::<2>::from_data(TensorData::new(vec![0.4f32; n], [1, n]), &device);
        let wiggle: Vec<f32> = (0..n).map(|k| 0.05 * (k as f32).sin()).collect();
        let w0 = Tensor::<2>::from_data(TensorData::new(wiggle, [1, n]), &device);
        let points = Tensor::<3>::from_data(
            TensorData::new(vec![1.0f32, 0.1, 2.0, -0.15, 1.5, 0.3], [1, 3, 2]),
            &device,
        );
        let valid = Tensor::<2>::ones([1, 3], &device);
        let target = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 3.0], [1, 2]), &device);
        let loss = |v: Tensor<2>, w: Tensor<2>| {
            clearance_objective(
                &integrate(v, w, 0.333),
                target.clone(),
                points.clone(),
                valid.clone(),
                0.3,
            )
        };
        let w = w0.clone().require_grad();
        let grads = loss(v0.clone(), w.clone()).backward();
        let g = w
            .grad(&grads)
            .expect("a gradient")
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32");
        let base = w0.clone().into_data().try_to_vec::<f32>().expect("f32");
        let h = 5e-3f32;
        let mut checked = 0;
        for k in [0usize, 3, 7, 12] {
            let at = |delta: f32| {
                let mut x = base.clone();
                x[k] += delta;
                let w = Tensor::<2>::from_data(TensorData::new(x, [1, n]), &device);
                scalar(loss(v0.clone(), w))
            };
            let fd = (at(h) - at(-h)) / (2.0 * h as f64);
            assert!(
                (fd - g[k] as f64).abs() < 2e-4 + 0.03 * fd.abs(),
                "ω[{k}]: {} against {fd}",
                g[k]
            );
            checked += usize::from(fd.abs() > 1e-4);
        }
        assert!(checked >= 2, "the points should touch the path");
    }
}
