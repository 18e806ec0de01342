//! The trainer (issue 5): recordings -> seed-fit targets -> augmented states -> MLP -> registry entry.
use std::path::PathBuf;

pub mod augment;
pub mod data;
pub mod mlp;

/// Why training failed. Every variant names what to fix.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrainError {
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{path}:{line}: {reason}")]
    Parse { path: PathBuf, line: usize, reason: String },
    #[error("{0}: no recordings (*.csv) found")]
    NoRecordings(PathBuf),
    #[error("{recording}: no usable pre-bounce flight ({points} points before the first bounce, need {needed})")]
    NoPreBounce { recording: String, points: usize, needed: usize },
    #[error("too few usable flights: {usable} (need at least {needed}); {detail}")]
    TooFewFlights { usable: usize, needed: usize, detail: String },
    #[error(transparent)]
    Mlp(#[from] mlp::MlpError),
}
