//! The image encoders: the prompt-conditioned FiLM network and the EfficientNet-B0 history
//! encoder, both with GroupNorm in place of BatchNorm as the official code builds them. The
//! fast CPU path of the same networks (prepared inference, taped training) is `lelan-cpu`.

mod conv_block;
mod efficientnet;
mod film;
mod group_norm;
mod lowering;

pub use conv_block::{ConvReluNorm, ConvReluNormConfig, group_norm_groups};
pub use efficientnet::{
    ConvNorm, EfficientNet, EfficientNetConfig, MbConv, MbConvConfig, SamePadding,
};
pub use film::{FilmNetwork, FilmNetworkConfig, FilmResidualBlock, coordinate_maps};
pub use group_norm::{GroupNorm, GroupNormConfig};
pub use lowering::{
    CONCAT_TAPS_BELOW_CHANNELS, MATMUL_CONV_MAX_SIDE, Route, conv_as_matmul, conv2d_lowered,
    conv2d_taps, route,
};
