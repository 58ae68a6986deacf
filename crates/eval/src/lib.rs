//! lelan-eval: the closed-loop benchmark. It drives learned policies (through the runtime a
//! robot embeds), their front ends and the classical baselines through the simulator's
//! held-out episodes, and scores them in the paper's table layout with paired tests: what
//! `lelan eval` and `lelan demo` print.
//!
//! ```no_run
//! use burn::tensor::Device;
//! use lelan_eval::{PolicyDriver, Runner, benchmark_episodes, eval_rig, paper_columns};
//! use lelan_infer::{LoadOptions, Policy};
//! use lelan_sim::episode::StartDraw;
//! use lelan_sim::robot::RobotConfig;
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let weights = "weights/tiny.safetensors".as_ref();
//! let policy = Policy::load(weights, &LoadOptions::default(), &Device::flex())?;
//! let mut driver = PolicyDriver::new(policy);
//! let (robot, rig) = (RobotConfig::default(), eval_rig(driver.image_px()));
//! let specs = benchmark_episodes(0..1, StartDraw::Narrow, &robot);
//! let results = Runner::new(&rig, &robot).run("policy", &specs, &mut driver)?;
//! println!("total success {:.2}", paper_columns(&results)[0].success);
//! # Ok(()) }
//! ```

pub mod baseline;
mod driver;
mod episodes;
mod error;
mod front_ends;
mod on_policy;
mod oracle;
mod run;
mod table;

pub use driver::PolicyDriver;
pub use episodes::{
    EPISODE_DRAW_PX, benchmark_episodes, describe_ending, episode_pictures, eval_episodes,
    eval_rig, multiple_as_noun, multiple_as_simple, shuffled_prompts,
};
pub use error::EvalError;
pub use front_ends::{GOAL_WINDOW_S, GoalPlanner, LookAround, LookAroundConfig};
pub use on_policy::{Filming, PolicyWalk, policy_walks};
pub use oracle::{Arc, HeadLimits, LabelOracle, LabelSource, arc_to};
pub use run::{Baseline, FrontEnds, Progress, Runner, front_ends};
pub use table::{
    MethodScores, PAIRED_GROUPS, PairedColumn, method_scores, paired_columns, paper_columns,
    paper_markdown,
};
