//! The image encoders: the prompt-conditioned FiLM network and the EfficientNet-B0 history
//! encoder, both with GroupNorm in place of BatchNorm as the official code builds them.

mod conv_block;
mod efficientnet;
mod film;
mod group_norm;

pub use conv_block::{ConvReluNorm, ConvReluNormConfig, group_norm_groups};
pub use efficientnet::{EfficientNet, EfficientNetConfig, MbConv, MbConvConfig, SamePadding};
pub use film::{FilmNetwork, FilmNetworkConfig, FilmResidualBlock, coordinate_maps};
pub use group_norm::{GroupNorm, GroupNormConfig};
