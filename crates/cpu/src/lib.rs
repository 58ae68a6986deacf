//! lelan-cpu: the fast CPU path of the LeLaN networks of `lelan-model`, for inference and
//! training on a host device (flex, ndarray). The modules stay the reference; every path here
//! is tested against them.
//!
//! * `kernels/`: the host kernels: thin matrix products for the deep convolutions
//!   ([`ThinProduct`]) and Winograd F(2×2, 3×3) for the residual 3×3 ones ([`WinogradConv`]).
//! * `prepared/`: networks with their weights prepared once for inference, row matrices built
//!   on the host and the passes after each product fused ([`PreparedFilm`],
//!   [`PreparedEfficientNet`]).
//! * `taped/`: the FiLM network's host forward that keeps what its backward needs, and that
//!   backward ([`FilmTape`]), for training.
//! * [`CpuPolicy`]: the policy through both, as `lelan-infer` and `lelan-train` run it.
//!
//! ```no_run
//! use burn::tensor::{Device, Tensor};
//! use lelan_cpu::CpuPolicy;
//! use lelan_model::{LelanConfig, PolicyInput};
//!
//! # fn main() -> Result<(), lelan_cpu::CpuError> {
//! let device = Device::flex();
//! let config = LelanConfig::tiny();
//! let policy = config.init(&device);
//! let prepared = policy.prepare()?;
//! let input = PolicyInput {
//!     image: Tensor::zeros([1, 3, 96, 96], &device),
//!     text: Tensor::zeros([1, config.text_dim], &device),
//!     history: None,
//! };
//! // The modules' outputs within 1e-5, faster.
//! let out = policy.forward_prepared(&prepared, input);
//! assert_eq!(out.v_mps.dims(), [1, 24]);
//! # Ok(()) }
//! ```

mod error;
mod kernels;
mod policy;
mod prepared;
mod taped;

pub use error::CpuError;
pub use kernels::{ThinProduct, WinogradConv};
pub use policy::{CpuPolicy, PreparedEncoders, TapedForward, TapedGradients};
pub use prepared::efficientnet::{PrepareEfficientNet, PreparedEfficientNet};
pub use prepared::film::{
    FilmProfile, PrepareFilm, PrepareOptions, PreparedConv, PreparedFilm, PreparedNorm, Scratch,
    StageTimes, channels_last,
};
pub use taped::film::{CHUNK_FLOATS, FilmGradients, FilmTape, TapedFilm};
