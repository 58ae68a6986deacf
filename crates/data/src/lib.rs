//! lelan-data: dataset formats and, as the labeling issue fills it in, cameras, geometry, the
//! labeling pipeline and batches (DESIGN.md).
//!
//! Today: [`camera`] (pinhole and Kannala-Brandt / equidistant fisheye models, the camera and
//! robot frames, depth → point cloud, the masked median pose) and [`format::official`], a
//! reader of the released LeLaN dataset layout (per-frame pickles beside JPEGs) that needs no
//! Python.

pub mod batch;
pub mod camera;
pub mod format;
pub mod label;
pub mod relation;
