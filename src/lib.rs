//! ctdg-infer: run counterfactual data generators (WRe-CTDG, S-CTDG) exported from
//! `python_train` on offline-RL datasets stored in MCAP, write the augmented datasets, and
//! run the resulting policies in controllers and evaluations.
//!
//! The layers, each knowing only what it must:
//! - [`contract`]: the shared vocabulary of `CONTRACT.md` (state and action specs).
//! - [`dataset`]: MCAP reading and safe rewriting; nothing of models. [`frames`]: the PNG
//!   image frames of image states, decoded into the pixels a model reads, and their cache.
//! - [`onnx`]: what an ONNX file declares, read without an engine; [`backend`]: the engines
//!   (tract, ONNX Runtime, the dense ones) that run it, named tensors in and out; [`model`]:
//!   the counterfactual interface on top of an engine. None of them knows MCAP.
//! - [`augment`]: where datasets and models meet (Algorithms 1 and 2 of the thesis).
//! - [`inspect`]: reports on a model or a dataset; [`bench`](mod@bench): inference throughput.
//! - [`policy`]: exported policies inside controllers, with their frame stack.
//! - [`envs`]: native ports of the simulators (Acrobot-v1, the diabetes study), batched;
//!   [`eval`]: policies rolled out in them, or scored on a dataset.
//! - [`rng`]: the keyed generator behind every random draw; [`stop`](mod@stop): a request from
//!   another thread that a long run end early.
pub mod augment;
pub mod backend;
pub mod bench;
pub mod contract;
pub mod dataset;
pub mod envs;
pub mod error;
pub mod eval;
pub mod frames;
pub mod inspect;
pub mod model;
pub mod onnx;
pub mod policy;
pub mod rng;
pub mod stop;

/// The contract's protobuf messages, generated from `proto/ctdg.proto` by `tools/proto-gen` and
/// checked in (`tests/proto.rs` keeps them in step with it).
pub mod proto {
    include!("proto/ctdg.rs");
}

pub use error::{Error, Result};
