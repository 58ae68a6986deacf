//! Dataset formats.

pub mod official;
pub mod official_split;
