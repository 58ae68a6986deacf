//! On-policy walks: a policy drives episodes in *training* worlds and the frames it visits are
//! filmed as walks, for the labeling pipeline to label like any other walk (the labels come
//! from the frames, so this stays the LeLaN way). A policy trained on walks filmed by people
//! and robots that do not collide never sees the views of its own mistakes (an obstacle right
//! ahead, an object it is about to touch); these walks hold them, with teachers that go
//! around.

use lelan_data::batch::SampleRng;
use lelan_sim::episode::{
    Controller, ControllerError, EpisodeKind, EpisodeResult, EpisodeSpec, Observation, StartDraw,
    run_episode, sample_episode,
};
use lelan_sim::geometry::V2;
use lelan_sim::prompt::PromptKind;
use lelan_sim::render::CameraRig;
use lelan_sim::robot::{Command, RobotConfig};
use lelan_sim::walk::WalkFrame;
use lelan_sim::world::{SceneKind, Split};

/// A controller that films what it is shown: every `every` ticks it keeps the observation's
/// frame with the odometry pose, then acts as the controller it wraps.
pub struct Filming<C> {
    inner: C,
    every: usize,
    tick: usize,
    frames: Vec<WalkFrame>,
}

impl<C: Controller> Filming<C> {
    /// Films `inner`'s episodes, a frame every `every` ticks (at least 1).
    pub fn new(inner: C, every: usize) -> Self {
        Self {
            inner,
            every: every.max(1),
            tick: 0,
            frames: Vec::new(),
        }
    }

    /// The frames filmed since the last call.
    pub fn take_frames(&mut self) -> Vec<WalkFrame> {
        std::mem::take(&mut self.frames)
    }
}

impl<C: Controller> Controller for Filming<C> {
    fn reset(&mut self, prompt: &str) {
        self.tick = 0;
        self.frames.clear();
        self.inner.reset(prompt);
    }

    fn act(&mut self, o: &Observation) -> Command {
        if self.tick.is_multiple_of(self.every) {
            self.frames.push(WalkFrame {
                time_s: o.time_s,
                pose: o.odometry,
                camera_height_m: o.rig.height_m,
                frame: o.frame.clone(),
            });
        }
        self.tick += 1;
        self.inner.act(o)
    }

    fn predicted_path(&self) -> Option<Vec<V2>> {
        self.inner.predicted_path()
    }

    fn take_error(&mut self) -> Option<ControllerError> {
        self.inner.take_error()
    }
}

/// One on-policy walk: the episode, how it went, and its frames.
pub struct PolicyWalk {
    /// The episode driven (its world, with the obstacle, is the walk's world).
    pub spec: EpisodeSpec,
    /// How it ended.
    pub result: EpisodeResult,
    /// The frames filmed.
    pub frames: Vec<WalkFrame>,
}

/// Drives `controller` through one episode of each of `kinds` (wide start, prompts of
/// `prompt_kind`) in the *training* world of `seed` (scene kind `SceneKind::ALL[seed % 4]`)
/// with `rig`, filming a frame every `every` ticks. Kinds the world offers no episode of
/// are left out (with [`PromptKind::Multiple`], worlds where no object shares its kind with
/// another); a controller that reports an error ends the walks with it. The episodes of
/// [`PromptKind::Simple`] are those of the on-policy rounds before prompt kinds were a
/// choice, draw for draw.
#[allow(clippy::too_many_arguments)]
pub fn policy_walks(
    controller: &mut dyn Controller,
    seed: u64,
    kinds: &[EpisodeKind],
    prompt_kind: PromptKind,
    rig: &CameraRig,
    robot: &RobotConfig,
    every: usize,
) -> Result<Vec<PolicyWalk>, ControllerError> {
    let scene = SceneKind::ALL[(seed % SceneKind::ALL.len() as u64) as usize];
    let mut rng = SampleRng(0x6f6e_706f ^ seed);
    let mut filming = Filming::new(controller, every);
    let mut walks = Vec::new();
    for &kind in kinds {
        let Some(spec) = sample_episode(
            seed,
            Split::Train,
            scene,
            kind,
            prompt_kind,
            StartDraw::Wide,
            rig,
            robot,
            &mut rng,
        ) else {
            continue;
        };
        let result = run_episode(&spec, rig, robot, &mut filming, None);
        if let Some(e) = filming.take_error() {
            return Err(e);
        }
        walks.push(PolicyWalk {
            spec,
            result,
            frames: filming.take_frames(),
        });
    }
    Ok(walks)
}
