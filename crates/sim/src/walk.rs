//! Walks for labeling: action-free egocentric videos along smooth random paths, with
//! robot-like and human-walking-like cameras. The frames and intrinsics are the video; the
//! ground truth (depth, masks, object poses) is written apart, for scoring labels only.

use std::path::Path;

use lelan_data::batch::SampleRng;
use lelan_data::camera::CameraSpec;
use lelan_data::format::walk::{FrameTruth, GroundPose, ObjectTruth, WALK_SCHEMA, WalkRecord};
use serde::{Deserialize, Serialize};

use crate::geometry::{Pose2, V2};
use crate::render::{CameraRig, Frame, Lens, Renderer};
use crate::robot::contact;
use crate::world::World;

/// Half the width a walk keeps free around the camera's path, metres.
const WALK_BODY_M: f32 = 0.3;

/// Who carries the camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Carrier {
    /// A small robot: 0.25–0.6 m high, nearly level, pinhole 75–100° or fisheye 170–200°,
    /// 0.3–0.5 m/s.
    Robot,
    /// A person walking: 1.45–1.75 m high, pitched 8–25° down, pinhole 60–80°, 1.0–1.4 m/s,
    /// with head bob.
    Human,
}

impl Carrier {
    /// Name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Carrier::Robot => "robot",
            Carrier::Human => "human",
        }
    }

    /// The carrier called `name`.
    pub fn parse(name: &str) -> Option<Self> {
        [Carrier::Robot, Carrier::Human]
            .into_iter()
            .find(|c| c.name() == name)
    }

    /// A walking speed for one walk, m/s: a robot 0.3–0.5, a person 1.0–1.4.
    pub fn random_speed_mps(self, rng: &mut SampleRng) -> f32 {
        match self {
            Carrier::Robot => 0.3 + 0.2 * rng.uniform() as f32,
            Carrier::Human => 1.0 + 0.4 * rng.uniform() as f32,
        }
    }

    /// A random camera of this carrier, `width × height` pixels.
    pub fn random_rig(self, rng: &mut SampleRng, width: usize, height: usize) -> CameraRig {
        self.random_rig_with(rng, width, height, None)
    }

    /// As [`Carrier::random_rig`], with the lens kind forced for a robot carrier
    /// (`Some(true)`: fisheye, `Some(false)`: pinhole; people carry pinhole cameras).
    pub fn random_rig_with(
        self,
        rng: &mut SampleRng,
        width: usize,
        height: usize,
        fisheye: Option<bool>,
    ) -> CameraRig {
        let mut u = |lo: f64, hi: f64| lo + (hi - lo) * rng.uniform();
        match self {
            Carrier::Robot => {
                let (h, pitch) = (u(0.25, 0.6) as f32, u(0.0, 8.0) as f32);
                let draw = u(0.0, 1.0) < 0.3;
                if fisheye.unwrap_or(draw) {
                    CameraRig::fisheye(width, height, u(170.0, 200.0), h, pitch)
                } else {
                    CameraRig::pinhole(width, height, u(75.0, 100.0), h, pitch)
                }
            }
            Carrier::Human => {
                let (h, pitch) = (u(1.45, 1.75) as f32, u(8.0, 25.0) as f32);
                CameraRig::pinhole(width, height, u(60.0, 80.0), h, pitch)
            }
        }
    }
}

/// One frame of a walk with where it was taken.
#[derive(Debug, Clone)]
pub struct WalkFrame {
    /// Seconds since the start.
    pub time_s: f32,
    /// Carrier pose.
    pub pose: Pose2,
    /// Camera height at this frame (head bob), metres.
    pub camera_height_m: f32,
    /// The rendered frame.
    pub frame: Frame,
}

/// Films `frames` frames, one every `interval_s`, along a smooth random path through the
/// free space of `world`.
pub fn film(
    world: &World,
    rig: &CameraRig,
    carrier: Carrier,
    frames: usize,
    interval_s: f32,
    rng: &mut SampleRng,
) -> Vec<WalkFrame> {
    let body_m = WALK_BODY_M;
    let speed = carrier.random_speed_mps(rng);
    let turn = match carrier {
        Carrier::Robot => 0.6,
        Carrier::Human => 1.2,
    };
    let free_point = |rng: &mut SampleRng| {
        for _ in 0..500 {
            let p = V2::new(
                world.min_m.x + (world.max_m.x - world.min_m.x) * rng.uniform() as f32,
                world.min_m.y + (world.max_m.y - world.min_m.y) * rng.uniform() as f32,
            );
            if contact(world, p, body_m + 0.2).is_none() {
                return Some(p);
            }
        }
        None
    };
    let clear_line = |a: V2, b: V2| {
        let n = ((b - a).norm() / 0.1).ceil() as usize;
        (0..=n)
            .all(|i| contact(world, a + (b - a) * (i as f32 / n.max(1) as f32), body_m).is_none())
    };
    let start = free_point(rng).unwrap_or((world.min_m + world.max_m) / 2.0);
    let mut pose = Pose2::new(
        start.x,
        start.y,
        rng.uniform() as f32 * std::f32::consts::TAU,
    );
    let mut goal = start;
    let mut renderer = Renderer::new(*rig);
    let dt = 0.05;
    let mut t = 0.0f32;
    let mut next_frame = 0.0f32;
    let mut out = Vec::with_capacity(frames);
    let mut wobble = 0.0f32;
    while out.len() < frames {
        if (goal - pose.position()).norm() < 0.5 {
            for _ in 0..50 {
                if let Some(g) = free_point(rng)
                    && clear_line(pose.position(), g)
                    && (g - pose.position()).norm() > 1.5
                {
                    goal = g;
                    break;
                }
            }
        }
        let local = pose.to_local(goal);
        let bearing = local.y.atan2(local.x);
        wobble += (rng.uniform() as f32 - 0.5) * 0.4 * dt;
        wobble *= 0.98;
        let w = (2.0 * bearing).clamp(-turn, turn) + wobble;
        // Turn on the spot when facing away, walk otherwise.
        let v = if bearing.abs() > 1.2 { 0.0 } else { speed };
        let next = crate::robot::integrate(
            &pose,
            crate::robot::Command {
                v_mps: v,
                w_radps: w,
            },
            dt,
        );
        if contact(world, next.position(), body_m).is_none() {
            pose = next;
        } else {
            goal = pose.position(); // blocked: choose another goal
            pose.yaw_rad += turn * dt;
        }
        if t >= next_frame {
            out.push(shoot(&mut renderer, world, rig, carrier, t, pose));
            next_frame += interval_s;
        }
        t += dt;
    }
    out
}

/// One frame at `pose` and time `t_s`, with the carrier's head bob.
fn shoot(
    renderer: &mut Renderer,
    world: &World,
    rig: &CameraRig,
    carrier: Carrier,
    t_s: f32,
    pose: Pose2,
) -> WalkFrame {
    let bob = match carrier {
        Carrier::Human => 0.02 * (std::f32::consts::TAU * 1.8 * t_s).sin(),
        Carrier::Robot => 0.0,
    };
    let height = rig.height_m + bob;
    renderer.set_height(height);
    WalkFrame {
        time_s: t_s,
        pose,
        camera_height_m: height,
        frame: renderer.render(world, &pose),
    }
}

/// Films `frames` frames of approaches: again and again the carrier starts 0.8–2 m behind
/// one of `clutter`'s obstacles (0–0.3 m to the side of the line), looks at the object the
/// obstacle stands in front of and walks straight at it until 0.35 m short of the obstacle,
/// a frame every `interval_s`. These are the views of an obstacle episode — the object
/// asked for partly behind something in the way, coming closer — as a person walking up to
/// things films them; labeling gives their frames teachers that go around. Empty if
/// `clutter` is empty or no start is free.
pub fn film_approaches(
    world: &World,
    rig: &CameraRig,
    carrier: Carrier,
    clutter: &[crate::episode::Clutter],
    frames: usize,
    interval_s: f32,
    rng: &mut SampleRng,
) -> Vec<WalkFrame> {
    let body_m = WALK_BODY_M;
    let speed = carrier.random_speed_mps(rng);
    let mut renderer = Renderer::new(*rig);
    let mut out = Vec::with_capacity(frames);
    let mut t = 0.0f32;
    let mut failures = 0;
    while out.len() < frames && !clutter.is_empty() && failures < 200 {
        let c = clutter[rng.below(clutter.len())];
        let (Some(obstacle), Some(object)) =
            (world.object(c.instance), world.object(c.in_front_of))
        else {
            failures += 1;
            continue;
        };
        let (goal, block) = (object.centre_m(), obstacle.centre_m());
        let ray = block - goal;
        let dir = ray / ray.norm().max(1e-6);
        let side = V2::new(-dir.y, dir.x) * ((rng.uniform() as f32 - 0.5) * 0.6);
        let behind = 0.8 + 1.2 * rng.uniform() as f32;
        let mut p = block + dir * behind + side;
        let fp = obstacle.footprint();
        if contact(world, p, body_m).is_some()
            || crate::geometry::distance_to_polygon(p, &fp) < 0.35 + body_m
        {
            failures += 1;
            continue;
        }
        let aim = (rng.uniform() as f32 - 0.5) * 0.3;
        while out.len() < frames
            && crate::geometry::distance_to_polygon(p, &fp) >= 0.35 + body_m
            && contact(world, p, body_m).is_none()
        {
            let to = goal - p;
            let pose = Pose2::new(p.x, p.y, to.y.atan2(to.x) + aim);
            out.push(shoot(&mut renderer, world, rig, carrier, t, pose));
            p += to / to.norm().max(1e-6) * speed * interval_s;
            t += interval_s;
        }
        t += 2.0; // walking over to the next start
    }
    out
}

/// The camera spec of a rig (intrinsics, height, pitch, depth kind), as labeling reads it.
pub fn camera_spec(rig: &CameraRig) -> CameraSpec {
    let pitch = rig.pitch_down_rad.to_degrees();
    match &rig.lens {
        Lens::Pinhole(p) => CameraSpec::pinhole(p, rig.height_m, pitch),
        Lens::Fisheye(f) => CameraSpec::fisheye(f, rig.height_m, pitch),
    }
}

/// Errors writing a walk.
#[derive(Debug, thiserror::Error)]
pub enum WalkError {
    /// A file could not be written.
    #[error("writing {path}: {message}")]
    Write {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
}

/// Writes a walk: `walk.json`, `frames/NNNNNN.png`, and apart from them `truth/` with
/// `depth/NNNNNN.png` (16-bit, millimetres, 0 = no depth), `instance/NNNNNN.png` (16-bit
/// instance ids), `poses.jsonl` and `objects.json`.
pub fn write_walk(
    dir: &Path,
    world: &World,
    rig: &CameraRig,
    carrier: Carrier,
    interval_s: f32,
    frames: &[WalkFrame],
) -> Result<(), WalkError> {
    let err = |path: &Path, e: &dyn std::fmt::Display| WalkError::Write {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    for sub in ["frames", "truth/depth", "truth/instance"] {
        let d = dir.join(sub);
        std::fs::create_dir_all(&d).map_err(|e| err(&d, &e))?;
    }
    let record = WalkRecord {
        schema: WALK_SCHEMA.into(),
        seed: world.seed,
        split: name_of(&world.split),
        scene: world.kind.name().into(),
        carrier: carrier.name().into(),
        camera: camera_spec(rig),
        interval_s,
        frames: frames.len(),
    };
    let write_json =
        |path: &Path, text: String| std::fs::write(path, text).map_err(|e| err(path, &e));
    let objects: Vec<ObjectTruth> = world
        .objects
        .iter()
        .map(|o| ObjectTruth {
            instance: o.instance,
            category: name_of(&o.category),
            noun: o.category.info().noun.to_string(),
            colour: o.colour.word().into(),
            secondary: o.secondary.word().into(),
            finish: o.finish.word().into(),
            scale: o.scale,
            centre_m: o.centre_m().into(),
            footprint_m: o.footprint().iter().map(|p| [p.x, p.y]).collect(),
            height_m: o.height_m,
            synonyms: o
                .category
                .info()
                .synonyms
                .iter()
                .map(|s| s.to_string())
                .collect(),
        })
        .collect();
    write_json(&dir.join("truth/objects.json"), json(&objects))?;
    let mut lines = String::new();
    for (i, f) in frames.iter().enumerate() {
        let (w, h) = (f.frame.width as u32, f.frame.height as u32);
        let name = format!("{i:06}.png");
        let path = dir.join("frames").join(&name);
        f.frame
            .rgb_image()
            .save(&path)
            .map_err(|e| err(&path, &e))?;
        let depth: Vec<u16> = f
            .frame
            .depth_m
            .iter()
            .map(|&d| {
                if d.is_finite() && d > 0.0 {
                    (d * 1000.0).round().min(65535.0) as u16
                } else {
                    0
                }
            })
            .collect();
        let path = dir.join("truth/depth").join(&name);
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, depth)
            .ok_or_else(|| err(&path, &"depth buffer size"))?
            .save(&path)
            .map_err(|e| err(&path, &e))?;
        let path = dir.join("truth/instance").join(&name);
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, f.frame.instance.clone())
            .ok_or_else(|| err(&path, &"mask buffer size"))?
            .save(&path)
            .map_err(|e| err(&path, &e))?;
        let mut counts = std::collections::BTreeMap::<u16, u32>::new();
        for &id in f.frame.instance.iter().filter(|&&id| id != 0) {
            *counts.entry(id).or_default() += 1;
        }
        let truth = FrameTruth {
            index: i,
            time_s: f.time_s,
            pose: GroundPose {
                x_m: f.pose.x_m,
                y_m: f.pose.y_m,
                yaw_rad: f.pose.yaw_rad,
            },
            camera_height_m: f.camera_height_m,
            visible: counts.into_iter().collect(),
        };
        lines += &json(&truth);
        lines.push('\n');
    }
    write_json(&dir.join("truth/poses.jsonl"), lines)?;
    write_json(&dir.join("walk.json"), json(&record))?;
    Ok(())
}

/// The serde name of a unit enum variant ("train", "office_chair").
fn name_of<T: Serialize>(value: &T) -> String {
    serde_json::to_value(value)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

/// Compact JSON of a plain record (these cannot fail to serialise).
fn json<T: Serialize>(value: &T) -> String {
    serde_json::to_string(value).unwrap_or_default()
}
