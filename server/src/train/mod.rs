//! The trainer (issue 5): `balltraj-server train` turns recordings into a registry entry
//! (`models/<ball_type>/<version>/{model.toml,weights.safetensors}`).
//!
//! - [`data`]: reading data set folders, cutting flights at their first bounce, hold-out selection;
//! - [`augment`]: rigid motions of flights (seed Sec. 4.1);
//! - [`pipeline`]: calibration of c_y2, c_z3 and drag_k, seed-fit targets, the MLP, validation;
//! - [`mlp`]: the deterministic hand-written trainer (why not candle: see there);
//! - [`eval`]: the replay's accuracy metric, in process;
//! - [`cli`]: the `train` subcommand (flags, progress bar, files).
//!
//! Everything but `cli` and `data` is pure; the math is the predictor's, the metric the client's.
use std::path::PathBuf;

pub mod augment;
pub mod cli;
pub mod data;
pub mod eval;
pub mod mlp;
pub mod physics_model;
pub mod pipeline;

pub use cli::{TrainArgs, run};
pub use pipeline::{Flight, TrainOptions, TrainReport, train};

/// Why training failed. Every variant names what to fix.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrainError {
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{path}:{line}: {reason}")]
    Parse {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("data does not parse: {0}")]
    Data(String),
    #[error(
        "{recording}: no usable pre-bounce flight ({points} points before the first bounce, need {needed})"
    )]
    NoPreBounce {
        recording: String,
        points: usize,
        needed: usize,
    },
    #[error("too few usable flights: {usable} (need at least {needed}); {detail}")]
    TooFewFlights {
        usable: usize,
        needed: usize,
        detail: String,
    },
    #[error("calibration failed: {0}")]
    Calibration(String),
    #[error("the trained model is invalid: {0}")]
    Model(String),
    #[error("invalid arguments: {0}")]
    Args(String),
    #[error(transparent)]
    Mlp(#[from] mlp::MlpError),
}
