//! candle building blocks shared by the rewire learners (crates/rewire-learner) and the attacker
//! (crates/rewire-attack, rewire-proxy).
//!
//! # Layout
//! - [`mlp`]: [`Mlp`], a plain multi-layer perceptron whose parameter names are checkpoint keys.
//! - [`dense`]: hand-written forward and backward passes of an [`Mlp`] for training loops.
//! - [`init`]: orthogonal initialisation (candle has none), applied to a [`candle_nn::VarMap`].
//! - [`grad`]: global gradient-norm clipping over a [`candle_core::backprop::GradStore`].
//! - [`policy`]: the discrete (greedy-Q) and continuous (Gaussian with state-independent
//!   log-std) policies.
//! - [`normalizer`]: running mean/variance observation normaliser with clipping.
//! - [`checkpoint`]: safetensors weights plus a JSON sidecar.
//!
//! Everything runs on the CPU in f32; the networks are small, and for these sizes candle is
//! fastest on one thread (`RAYON_NUM_THREADS=1`).
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod checkpoint;
pub mod dense;
pub mod grad;
pub mod init;
pub mod mlp;
pub mod normalizer;
pub mod optim;
pub mod policy;

pub use checkpoint::{Checkpoint, Sidecar};
pub use mlp::{Activation, Mlp};
pub use normalizer::RunningNormalizer;
pub use policy::{GaussianPolicy, QPolicy};

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A candle operation failed (shape mismatch, missing tensor, …).
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A JSON sidecar did not parse.
    #[error("{path}: {source}")]
    Json {
        /// The file.
        path: std::path::PathBuf,
        /// The parse error.
        source: serde_json::Error,
    },
    /// A checkpoint does not fit what the caller asked for.
    #[error("incompatible checkpoint: {0}")]
    Incompatible(String),
}

/// Result alias of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
