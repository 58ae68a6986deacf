//! The FiLM network's taped host forward and its backward, for training on a CPU device.

pub mod film;
