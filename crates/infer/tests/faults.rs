//! Fault properties of the runtime between the policy and the motors, over long random
//! sequences of hostile input: stamps out of order, repeated and stale frames, NaN, infinite
//! and huge predictions, clock faults, odometry jumps, empty and garbage scans.
//!
//! - `Controller`: no command exceeds the limits or is non-finite; a non-finite input, a
//!   missing prediction and a stale image give zero on the very tick they arrive; otherwise
//!   the command is the clamped first command, and it stops on arrival exactly when a
//!   reference count of near ticks says so.
//! - `SafetyGuard`: its command is finite and within its limits, and its arc never brings the
//!   body within the margin of a point of the latest scan unless it comes no nearer that
//!   point than it is (checked by an independent roll-out against the true points, within
//!   the grid's rounding).
//!
//! The runs are deterministic (a fixed ChaCha seed): CI sees the same sequences each time.
//! `LELAN_FAULT_SCALE=k` runs k times as many sequences from another seed.

use std::sync::atomic::{AtomicUsize, Ordering};

use lelan_infer::{
    Controller, ControllerConfig, Odometry, Prediction, SafetyConfig, SafetyGuard, StopReason,
    clamp_keep_radius,
};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};

/// How many times the default number of sequences, and the seed (1 by default).
fn scale() -> usize {
    std::env::var("LELAN_FAULT_SCALE")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&k| k > 0)
        .unwrap_or(1)
}

fn runner(cases: u32) -> TestRunner {
    let k = scale();
    let mut seed = [0u8; 32];
    seed[..8].copy_from_slice(&(k as u64).to_le_bytes());
    TestRunner::new_with_rng(
        Config {
            cases: cases * k as u32,
            failure_persistence: None,
            ..Config::default()
        },
        TestRng::from_seed(RngAlgorithm::ChaCha, &seed),
    )
}

/// Mostly ordinary values, sometimes large ones, sometimes the values that break arithmetic.
fn hostile(ordinary: f64) -> impl Strategy<Value = f64> {
    prop_oneof![
        12 => -ordinary..ordinary,
        2 => -1e6f64..1e6,
        1 => prop_oneof![
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            Just(f64::MAX),
            Just(-f64::MAX),
            Just(1e300),
            Just(-1e-310),
            Just(-0.0),
            Just(0.0),
        ],
    ]
}

#[derive(Debug, Clone)]
struct Tick {
    /// Clock step to this tick, seconds (negative: the clock went back).
    dt_s: f64,
    /// A clock that reads NaN or infinity at this tick only.
    clock_fault: Option<f64>,
    /// What arrives: nothing new, a repeat of the last prediction, or a new one.
    arrival: Arrival,
}

#[derive(Debug, Clone)]
enum Arrival {
    Nothing,
    Repeat,
    New {
        v: f64,
        w: f64,
        x: f64,
        z: f64,
        /// Age of its image at this tick, seconds (negative: stamped ahead of the clock).
        age_s: f64,
    },
}

fn controller_config() -> impl Strategy<Value = ControllerConfig> {
    (
        1.0f64..50.0,
        0.05f64..2.0,
        0.05f64..3.0,
        0.05f64..2.0,
        0.0f64..0.5,
        1usize..5,
    )
        .prop_map(|(rate_hz, v, w, age, radius, ticks)| ControllerConfig {
            rate_hz,
            v_max_mps: v,
            w_max_radps: w,
            max_image_age_s: age,
            arrival_radius_m: radius,
            arrival_ticks: ticks,
        })
}

fn tick() -> impl Strategy<Value = Tick> {
    let dt = prop_oneof![
        20 => Just(0.1),
        4 => 0.0f64..0.5,
        1 => Just(0.0),
        1 => -2.0f64..0.0,
        1 => 0.0f64..100.0,
    ];
    let fault = prop_oneof![
        30 => Just(None),
        1 => prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY)].prop_map(Some),
    ];
    let age = prop_oneof![
        8 => 0.0f64..0.3,
        2 => 0.0f64..3.0,
        1 => -3.0f64..0.0,
        1 => hostile(1.0),
    ];
    let arrival = prop_oneof![
        2 => Just(Arrival::Nothing),
        3 => Just(Arrival::Repeat),
        // Ends near the robot often enough that arrival happens.
        10 => (hostile(1.0), hostile(1.5), hostile(0.3), prop_oneof![hostile(0.3), hostile(3.0)], age)
            .prop_map(|(v, w, x, z, age_s)| Arrival::New { v, w, x, z, age_s }),
    ];
    (dt, fault, arrival).prop_map(|(dt_s, clock_fault, arrival)| Tick {
        dt_s,
        clock_fault,
        arrival,
    })
}

static CONTROLLER_TICKS: AtomicUsize = AtomicUsize::new(0);

#[test]
fn the_controller_never_exceeds_its_limits_and_stops_on_any_fault_at_once() {
    let mut runner = runner(2000);
    let strategy = (
        controller_config(),
        -1e3f64..1e3,
        prop::collection::vec(tick(), 500),
    );
    let result = runner.run(&strategy, |(config, start_s, ticks)| {
        let mut c = Controller::new(config.clone());
        let mut clock_s = start_s;
        let mut latest: Option<Prediction> = None;
        let mut near = 0usize;
        for (k, t) in ticks.iter().enumerate() {
            clock_s += t.dt_s;
            let now_s = t.clock_fault.unwrap_or(clock_s);
            match t.arrival {
                Arrival::Nothing => {}
                Arrival::Repeat => {}
                Arrival::New { v, w, x, z, age_s } => {
                    latest = Some(Prediction {
                        first_command: (v, w),
                        final_position_m: (x, z),
                        image_time_s: now_s - age_s,
                    });
                }
            }
            let cmd = c.tick(now_s, latest.as_ref());
            CONTROLLER_TICKS.fetch_add(1, Ordering::Relaxed);
            let at = || format!("tick {k}: {t:?} → {cmd:?}");
            prop_assert!(cmd.v_mps.is_finite() && cmd.w_radps.is_finite(), "{}", at());
            prop_assert!(cmd.v_mps.abs() <= config.v_max_mps, "{}", at());
            prop_assert!(cmd.w_radps.abs() <= config.w_max_radps, "{}", at());
            let Some(p) = &latest else {
                prop_assert_eq!(&cmd.stop, &Some(StopReason::NoPrediction));
                prop_assert_eq!((cmd.v_mps, cmd.w_radps), (0.0, 0.0));
                continue;
            };
            let (v, w) = p.first_command;
            let (x, z) = p.final_position_m;
            let finite = [v, w, x, z, p.image_time_s, now_s]
                .iter()
                .all(|f| f.is_finite());
            if !finite {
                near = 0;
                prop_assert_eq!(&cmd.stop, &Some(StopReason::NonFinite), "{}", at());
                prop_assert_eq!((cmd.v_mps, cmd.w_radps), (0.0, 0.0));
                continue;
            }
            if (now_s - p.image_time_s).abs() > config.max_image_age_s {
                prop_assert!(
                    matches!(cmd.stop, Some(StopReason::StaleImage { .. })),
                    "{}",
                    at()
                );
                prop_assert_eq!((cmd.v_mps, cmd.w_radps), (0.0, 0.0));
                continue;
            }
            near = if x.hypot(z) <= config.arrival_radius_m {
                near + 1
            } else {
                0
            };
            if near >= config.arrival_ticks {
                prop_assert!(
                    matches!(cmd.stop, Some(StopReason::Arrived { .. })),
                    "{}",
                    at()
                );
                prop_assert_eq!((cmd.v_mps, cmd.w_radps), (0.0, 0.0));
                continue;
            }
            prop_assert_eq!(&cmd.stop, &None, "{}", at());
            let clamped = clamp_keep_radius(v, w, config.v_max_mps, config.w_max_radps);
            prop_assert_eq!((cmd.v_mps, cmd.w_radps), clamped, "{}", at());
            // Never a reversal of either velocity.
            prop_assert!(cmd.v_mps * v >= 0.0 && cmd.w_radps * w >= 0.0, "{}", at());
        }
        Ok(())
    });
    if let Err(e) = result {
        panic!("{e}");
    }
    let ticks = CONTROLLER_TICKS.load(Ordering::Relaxed);
    println!("controller: {ticks} ticks");
    assert!(ticks >= 1_000_000, "{ticks} ticks");
}

#[derive(Debug, Clone)]
enum GuardOp {
    /// A scan: clock step, how the pose moves, robot-frame points.
    Observe {
        dt_s: f64,
        clock_fault: Option<f64>,
        motion: Motion,
        points: Vec<[f64; 2]>,
    },
    /// A command to guard, at the current pose.
    Guard { v: f64, w: f64 },
}

#[derive(Debug, Clone)]
enum Motion {
    /// A small step: (forward m, left m, turn rad).
    Step(f64, f64, f64),
    /// Odometry jumps to another pose.
    Jump(f64, f64, f64),
    /// Odometry reports a non-finite pose once.
    Broken(f64),
}

fn guard_op() -> impl Strategy<Value = GuardOp> {
    let point = prop_oneof![
        30 => (-0.6f64..0.6, -0.6f64..0.6).prop_map(|(x, y)| [x, y]),
        1 => (hostile(0.6), hostile(0.6)).prop_map(|(x, y)| [x, y]),
    ];
    let motion = prop_oneof![
        20 => (-0.05f64..0.05, -0.02f64..0.02, -0.1f64..0.1).prop_map(|(a, b, c)| Motion::Step(a, b, c)),
        1 => (-1e4f64..1e4, -1e4f64..1e4, -100.0f64..100.0).prop_map(|(a, b, c)| Motion::Jump(a, b, c)),
        1 => prop_oneof![Just(f64::NAN), Just(f64::INFINITY)].prop_map(Motion::Broken),
    ];
    let dt = prop_oneof![
        10 => Just(0.1),
        2 => -1.0f64..1.0,
        1 => 0.0f64..30.0,
    ];
    let fault = prop_oneof![
        20 => Just(None),
        1 => prop_oneof![Just(f64::NAN), Just(f64::NEG_INFINITY)].prop_map(Some),
    ];
    let scan = prop_oneof![
        1 => Just(Vec::new()),
        6 => prop::collection::vec(point, 1..24),
    ];
    prop_oneof![
        1 => (dt, fault, motion, scan).prop_map(|(dt_s, clock_fault, motion, points)| {
            GuardOp::Observe {
                dt_s,
                clock_fault,
                motion,
                points,
            }
        }),
        3 => (hostile(0.4), hostile(0.7)).prop_map(|(v, w)| GuardOp::Guard { v, w }),
    ]
}

fn safety_config() -> impl Strategy<Value = SafetyConfig> {
    (
        0.1f64..0.3,
        0.01f64..0.05,
        0.05f64..0.2,
        prop_oneof![Just(0.005), Just(0.02)],
        0.1f64..0.6,
        0.2f64..1.5,
    )
        .prop_map(|(radius, margin, lookahead, cell, v, w)| SafetyConfig {
            radius_m: radius,
            margin_m: margin,
            lookahead_m: lookahead,
            memory_s: 10.0,
            cell_m: cell,
            v_max_mps: v,
            w_max_radps: w,
        })
}

/// The robot-frame position after `t` seconds of `(v, ω)` from the origin, in closed form.
fn unicycle(v: f64, w: f64, t: f64) -> [f64; 2] {
    if w == 0.0 {
        return [v * t, 0.0];
    }
    let (s, c) = (w * t).sin_cos();
    [v / w * s, v / w * (1.0 - c)]
}

fn robot_frame(pose: &Odometry, p: [f64; 2]) -> [f64; 2] {
    let (s, c) = pose.yaw_rad.sin_cos();
    let (dx, dy) = (p[0] - pose.x_m, p[1] - pose.y_m);
    [c * dx + s * dy, -s * dx + c * dy]
}

static GUARD_TICKS: AtomicUsize = AtomicUsize::new(0);

#[test]
fn the_guard_never_commands_motion_into_a_point_it_has_just_seen() {
    let mut runner = runner(400);
    let strategy = (safety_config(), prop::collection::vec(guard_op(), 500));
    let result = runner.run(&strategy, |(config, ops)| {
        let mut guard = SafetyGuard::new(config.clone()).expect("valid settings");
        let mut pose = Odometry::default();
        let mut clock_s = 0.0;
        // World-frame points of the latest scan taken from a finite pose.
        let mut seen: Vec<[f64; 2]> = Vec::new();
        let horizon_s = config.lookahead_m / config.v_max_mps;
        // The guard works on points rounded to its grid and samples its roll-out every 1 cm.
        let tolerance_m = 1.415 * config.cell_m + 0.006;
        for (k, op) in ops.iter().enumerate() {
            match op {
                GuardOp::Observe {
                    dt_s,
                    clock_fault,
                    motion,
                    points,
                } => {
                    clock_s += dt_s;
                    let observed_from = match *motion {
                        Motion::Step(f, l, turn) => {
                            let (s, c) = pose.yaw_rad.sin_cos();
                            pose.x_m += c * f - s * l;
                            pose.y_m += s * f + c * l;
                            pose.yaw_rad += turn;
                            pose
                        }
                        Motion::Jump(x, y, yaw) => {
                            pose = Odometry {
                                x_m: x,
                                y_m: y,
                                yaw_rad: yaw,
                            };
                            pose
                        }
                        Motion::Broken(bad) => Odometry {
                            x_m: bad,
                            ..pose
                        },
                    };
                    guard.observe(clock_fault.unwrap_or(clock_s), &observed_from, points);
                    if let Motion::Broken(_) = motion {
                        continue;
                    }
                    let (s, c) = pose.yaw_rad.sin_cos();
                    seen = points
                        .iter()
                        .map(|p| [pose.x_m + c * p[0] - s * p[1], pose.y_m + s * p[0] + c * p[1]])
                        .filter(|p| p.iter().all(|v| v.is_finite()))
                        .collect();
                }
                GuardOp::Guard { v, w } => {
                    let out = guard.guard(&pose, *v, *w);
                    GUARD_TICKS.fetch_add(1, Ordering::Relaxed);
                    let at = || format!("op {k}: ({v}, {w}) → {out:?} at {pose:?}");
                    prop_assert!(out.v_mps.is_finite() && out.w_radps.is_finite(), "{}", at());
                    prop_assert!(out.v_mps.abs() <= config.v_max_mps, "{}", at());
                    prop_assert!(out.w_radps.abs() <= config.w_max_radps, "{}", at());
                    if !(v.is_finite() && w.is_finite()) {
                        prop_assert_eq!((out.v_mps, out.w_radps), (0.0, 0.0), "{}", at());
                        continue;
                    }
                    for p in seen.iter().map(|p| robot_frame(&pose, *p)) {
                        let gap = |q: [f64; 2]| (p[0] - q[0]).hypot(p[1] - q[1]) - config.radius_m;
                        let gap_now_m = gap([0.0, 0.0]);
                        for i in 1..=200 {
                            let t = horizon_s * i as f64 / 200.0;
                            let g = gap(unicycle(out.v_mps, out.w_radps, t));
                            prop_assert!(
                                g > config.margin_m - tolerance_m || g >= gap_now_m - tolerance_m,
                                "{}: at {t:.3} s the gap to {p:?} is {g:.4} m, {gap_now_m:.4} m now",
                                at()
                            );
                        }
                    }
                }
            }
        }
        Ok(())
    });
    if let Err(e) = result {
        panic!("{e}");
    }
    let ticks = GUARD_TICKS.load(Ordering::Relaxed);
    println!("guard: {ticks} guarded commands");
    assert!(ticks >= 100_000, "{ticks} guarded commands");
}
