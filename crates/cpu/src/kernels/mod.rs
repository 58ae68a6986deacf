//! Host kernels of the CPU path.

pub mod thin_product;
pub mod winograd;

pub use thin_product::ThinProduct;
pub use winograd::WinogradConv;
