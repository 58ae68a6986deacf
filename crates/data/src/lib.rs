//! lelan-data: dataset formats and, as the labeling issue fills it in, cameras, geometry, the
//! labeling pipeline and batches (DESIGN.md).
//!
//! Today: [`format::official`], a reader of the released LeLaN dataset layout (per-frame
//! pickles beside JPEGs) that needs no Python.

pub mod format;
