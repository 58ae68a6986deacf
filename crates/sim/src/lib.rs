//! lelan-sim: a small deterministic 3-D world for training video and closed-loop evaluation
//! when no robot is at hand (DESIGN.md, crates/sim).
//!
//! - [`world`]: worlds from a seed — four scene kinds, walls, materials, light, objects of the
//!   [`catalog`]'s 22 categories with colours, finishes, sizes, duplicates and distractors;
//! - [`render`]: RGB, depth and instance masks for pinhole and fisheye cameras at any size,
//!   height and pitch ([`texture`]: the procedural materials);
//! - [`robot`]: the unicycle with the deployment limits, collisions, shortest paths;
//! - [`episode`]: the [`episode::Controller`] trait, the paper's episode kinds, sampling,
//!   running and judging; [`scores`]: the tables; [`prompt`]: the prompt grammar;
//! - [`walk`]: action-free walks for the labeling pipeline; [`draw`]: pictures.
//!
//! It uses `lelan-data`'s camera models (the same projection code the labeling pipeline uses
//! on real video); walks reach the labeling pipeline as files, like any video.

pub mod catalog;
pub mod draw;
pub mod episode;
pub mod geometry;
pub mod prompt;
pub mod render;
pub mod robot;
pub mod scores;
pub mod texture;
pub mod walk;
pub mod world;
