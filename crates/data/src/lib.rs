//! lelan-data: cameras, geometry, the labeling pipeline, dataset formats and batches
//! (DESIGN.md). Not yet filled: the labeling issue builds it on `lelan-model`.
