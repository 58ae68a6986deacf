//! The image encoders: the prompt-conditioned FiLM network and the EfficientNet-B0 history
//! encoder, both with GroupNorm in place of BatchNorm as the official code builds them.

mod conv_block;
mod efficientnet;
mod film;
mod film_tape;
mod group_norm;
mod lowering;
mod prepared;
mod prepared_efficientnet;
mod thin_product;
mod winograd;

pub use conv_block::{ConvReluNorm, ConvReluNormConfig, group_norm_groups};
pub use efficientnet::{EfficientNet, EfficientNetConfig, MbConv, MbConvConfig, SamePadding};
pub use film::{FilmNetwork, FilmNetworkConfig, FilmResidualBlock, coordinate_maps};
pub use film_tape::{FilmGradients, FilmTape};
pub use group_norm::{GroupNorm, GroupNormConfig};
pub use lowering::{
    CONCAT_TAPS_BELOW_CHANNELS, MATMUL_CONV_MAX_SIDE, Route, conv_as_matmul, conv2d_lowered,
    conv2d_taps, force_stock_conv, route,
};
pub use prepared::{
    FilmProfile, PrepareOptions, PreparedConv, PreparedFilm, PreparedNorm, Scratch, StageTimes,
    channel_major, channels_last, im2row,
};
pub use prepared_efficientnet::PreparedEfficientNet;
pub use thin_product::ThinProduct;
pub use winograd::WinogradConv;
