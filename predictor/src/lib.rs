//! balltraj-predictor: the pure prediction math shared by the server, the trainer, the benchmarks and the
//! client's simulator. Inputs are slices and plain structs; outputs are values or a typed error.
//! No tokio, no tonic, no file or network I/O, no logging.
#![forbid(unsafe_code)]

pub mod auto;
pub mod bounce_predict;
pub mod intercept;
pub mod model;
pub mod parabola;
pub mod physics;
pub mod physics_model;
pub mod rebound;
pub mod rebound_correction;
pub mod robust;
pub mod seed;
pub mod types;
pub mod units;

pub use seed::{WarmStart, predict};

pub use types::*;
