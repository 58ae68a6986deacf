//! Dataset formats.

pub mod official;
