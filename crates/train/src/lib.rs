//! lelan-train: training on an autodiff device — objectives, optimiser, schedule, checkpoints
//! (DESIGN.md). Not yet filled: the training issue builds it on `lelan-model`.
