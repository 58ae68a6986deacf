//! The subcommands of the `lelan` binary as a library, so tests can drive them: each module
//! is a thin layer over the library crates (arguments → objects → report).

pub mod act;
pub mod backend;
pub mod bench;
pub mod charts;
pub mod eval;
pub mod fixture;
pub mod label;
pub mod ros2;
pub mod ros2_robot;
pub mod sim;
pub mod train;
