//! The benchmark's episodes, the prompt-shuffled control, and pictures of episodes.

use std::path::Path;

use lelan_data::batch::SampleRng;
use lelan_sim::draw::{self, palette};
use lelan_sim::episode::{EpisodeKind, EpisodeResult, EpisodeSpec, StartDraw, sample_episode};
use lelan_sim::geometry::V2;
use lelan_sim::prompt::PromptKind;
use lelan_sim::render::{CameraRig, Frame};
use lelan_sim::robot::{Contact, RobotConfig};
use lelan_sim::world::{SceneKind, Split};

use crate::EvalError;

/// The evaluation camera: the robot's pinhole 90° at 0.5 m, at the policy's input size.
pub fn eval_rig(size: usize) -> CameraRig {
    CameraRig::pinhole(size, size, 90.0, 0.5, 0.0)
}

/// Side of the camera that decides which episodes the benchmark draws (a target must show
/// enough of its pixels at the start): 96, the side of every table so far. [`benchmark_episodes`]
/// draws with it whatever camera the policies then see, so policies of different input sides
/// run the same episodes.
pub const EPISODE_DRAW_PX: usize = 96;

/// The benchmark's episodes: [`eval_episodes`] drawn with the [`EPISODE_DRAW_PX`] camera, the
/// same list for every camera size the episodes are then run with.
pub fn benchmark_episodes(
    seeds: std::ops::Range<u64>,
    draw: StartDraw,
    robot: &RobotConfig,
) -> Vec<EpisodeSpec> {
    eval_episodes(seeds, draw, &eval_rig(EPISODE_DRAW_PX), robot)
}

/// Held-out episodes: for each world seed in `seeds` and each scene kind, one episode per
/// episode kind × prompt kind where the world offers one, starting as `draw` says. Starts,
/// targets and prompts are drawn from one generator in that order, so a seed's episodes
/// depend on where the range starts: `0..4` is the benchmark of the tables, `100..104` a
/// second set drawn the same way.
pub fn eval_episodes(
    seeds: std::ops::Range<u64>,
    draw: StartDraw,
    rig: &CameraRig,
    robot: &RobotConfig,
) -> Vec<EpisodeSpec> {
    let mut rng = SampleRng(0x6576_616c);
    let mut specs = Vec::new();
    for seed in seeds {
        for scene in SceneKind::ALL {
            for kind in EpisodeKind::ALL {
                for pk in PromptKind::ALL {
                    if let Some(s) = sample_episode(
                        seed,
                        Split::Eval,
                        scene,
                        kind,
                        pk,
                        draw,
                        rig,
                        robot,
                        &mut rng,
                    ) {
                        specs.push(s);
                    }
                }
            }
        }
    }
    specs
}

/// The language control of `lelan eval --shuffled-prompts`: the same episodes, each with the
/// words of the episode half the list further on (a rotation by `n/2`, so for `n ≥ 2` no
/// episode keeps its own prompt), while target, start and success rule stay the episode's.
pub fn shuffled_prompts(specs: &[EpisodeSpec]) -> Vec<EpisodeSpec> {
    let n = specs.len();
    specs
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let mut s = s.clone();
            s.prompt.text = specs[(i + n / 2) % n].prompt.text.clone();
            s
        })
        .collect()
}

/// `lelan eval --multiple-as-simple`: each multiple-object episode whose target has a colour
/// no peer shares asked for by colour and noun instead of by a relation
/// ([`lelan_sim::prompt::colour_prompt`]); the others, and everything else, unchanged.
pub fn multiple_as_simple(specs: &mut [EpisodeSpec]) {
    reask_multiple(specs, lelan_sim::prompt::colour_prompt);
}

/// `lelan eval --multiple-as-noun`: every multiple-object episode asks for its target by its
/// noun alone ([`lelan_sim::prompt::noun_prompt`], "go toward the chair"), which names the
/// target's kind and none of its peers apart: what the relation adds over the noun.
pub fn multiple_as_noun(specs: &mut [EpisodeSpec]) {
    reask_multiple(specs, lelan_sim::prompt::noun_prompt);
}

/// Each multiple-object episode's prompt replaced by what `prompt` makes of its world and
/// target, where it makes one.
fn reask_multiple(
    specs: &mut [EpisodeSpec],
    prompt: fn(&lelan_sim::world::World, u16) -> Option<String>,
) {
    for spec in specs
        .iter_mut()
        .filter(|s| s.prompt.kind == PromptKind::Multiple)
    {
        if let Some(text) = prompt(&spec.world(), spec.prompt.target) {
            spec.prompt.text = text;
        }
    }
}

fn save(img: &image::RgbImage, path: &Path) -> Result<(), EvalError> {
    img.save(path).map_err(|source| EvalError::Picture {
        path: path.to_path_buf(),
        source,
    })
}

/// Writes `<name>_map.png`, the top-down map of an episode, and, given its first frame,
/// `<name>_frame.png` with the first predicted path drawn on it, into `dir`.
pub fn episode_pictures(
    result: &EpisodeResult,
    first: Option<&Frame>,
    rig: &CameraRig,
    robot: &RobotConfig,
    dir: &Path,
    name: &str,
) -> Result<(), EvalError> {
    save(
        &draw::episode_map(result, robot.radius_m, 40.0),
        &dir.join(format!("{name}_map.png")),
    )?;
    if let Some(frame) = first {
        let path: Vec<_> = result
            .predicted
            .first()
            .map(|(_, p)| {
                p.iter()
                    .map(|q| result.spec.start.to_local(V2::from(*q)))
                    .collect()
            })
            .unwrap_or_default();
        save(
            &draw::frame_with_path(frame, rig, &path, palette::PREDICTED),
            &dir.join(format!("{name}_frame.png")),
        )?;
    }
    Ok(())
}

/// One line on how an episode ended, naming what it touched.
pub fn describe_ending(spec: &EpisodeSpec, r: &EpisodeResult) -> String {
    match (&r.time_to_goal_s, &r.collision) {
        (Some(t), _) => format!("arrived in {t:.1} s"),
        (None, Some(c)) => {
            let what = match c {
                Contact::Structure => "a wall".to_string(),
                Contact::Object(id) => spec
                    .world()
                    .object(*id)
                    .map_or(format!("object {id}"), |o| {
                        format!("the {}", lelan_sim::prompt::colour_noun(o, false))
                    }),
            };
            format!("did not arrive: touched {what} after {:.1} s", r.duration_s)
        }
        (None, None) if r.wrong_object => format!(
            "did not arrive: stopped at another object after {:.1} s",
            r.duration_s
        ),
        (None, None) => format!("did not arrive within {:.0} s", r.duration_s),
    }
}
