//! The library's one error type, [`Error`], and its [`Result`]. Every variant says what was
//! wrong and where, so the binary can print it as is; none of them is ever raised after output
//! was made visible. The variant tells a caller what kind of wrong it was: a file that cannot be
//! read or written ([`Error::Io`]), damaged MCAP ([`Error::Mcap`]), a dataset or model outside
//! the contract, an engine's failure, bad data, or arguments that cannot work ([`Error::Usage`]).
//!
//! ```
//! use ctdg_infer::{dataset::Dataset, Error};
//!
//! match Dataset::open("no/such/file.mcap".as_ref()) {
//!     Err(Error::Io { path, error }) => assert_eq!((path.to_str(), error.kind()), (Some("no/such/file.mcap"), std::io::ErrorKind::NotFound)),
//!     other => panic!("{:?}", other.err()),
//! }
//! ```
use std::{io, path::PathBuf};

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {error}", path.display())]
    Io { path: PathBuf, error: io::Error },

    /// The file is not MCAP, is truncated, or its records are damaged.
    #[error("{}: {why}", path.display())]
    Mcap { path: PathBuf, why: String },

    /// A dataset or model breaks the contract (missing record, bad key, wrong version).
    #[error("{0}")]
    Contract(String),

    /// Model metadata disagrees with the dataset's record (§2.3).
    #[error("model and dataset disagree: {0}")]
    Mismatch(String),

    /// The model file is not an ONNX model of the contract's interface.
    #[error("{}: {why}", path.display())]
    Model { path: PathBuf, why: String },

    /// An inference backend could not be loaded or failed to run.
    #[error("backend {backend}: {why}")]
    Backend { backend: &'static str, why: String },

    /// A transition whose content is unusable (wrong lengths, non-finite values).
    #[error("{0}")]
    Data(String),

    /// The model produced NaN or infinite values; nothing was written.
    #[error("the model produced {count} non-finite output values (first at observed transition {first_index}); no output was written")]
    NonFinite { count: u64, first_index: u64 },

    /// A state given to a policy holds NaN or an infinity: engines differ on them (tract's
    /// tanh returns a finite value), so none is given one.
    #[error("state {row} of the call holds the non-finite value {value}")]
    NonFiniteState { row: usize, value: f32 },

    /// A policy's output for one of the states it was given is NaN or infinite: no action
    /// can be taken from it (an argmax over NaN would pick the first action).
    #[error("the policy's output `{output}` for state {row} of the call is the non-finite value {value}")]
    NonFiniteAction { output: String, row: usize, value: f32 },

    /// A run ended early on request ([`crate::stop::Stop`]); nothing was written.
    #[error("stopped on request; nothing was written")]
    Stopped,

    /// Arguments that cannot work together.
    #[error("{0}")]
    Usage(String),
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(io::Error) -> Error {
        let path = path.into();
        move |error| Error::Io { path, error }
    }
}
