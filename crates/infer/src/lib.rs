//! lelan-infer: the no-python runtime a robot embeds — load weights, act, control
//! (DESIGN.md). Not yet filled: the runtime issue builds it on `lelan-model`.
