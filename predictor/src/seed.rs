//! The seed paper's method (seed Secs. 3-4).
//! OWNER: predictor helper (to be completed).
use crate::model::SeedModel;
use crate::{PredictError, PredictOptions, Prediction, Point};

/// What one update can reuse from the previous update of the same trajectory (warm start):
/// the previous optima of c_x2 and c_z2, the flight heading, the time origin.
#[derive(Debug, Clone, Default)]
pub struct WarmStart {
    _private: (),
}

/// Predicts the flight from `points` (one trajectory, increasing t, world frame) with `model`.
/// Writes into `out` (reusing its buffers). `warm` carries state between updates of one trajectory;
/// pass a fresh `WarmStart::default()` for a cold prediction.
pub fn predict(
    _model: &SeedModel,
    _points: &[Point],
    _opts: &PredictOptions,
    _warm: &mut WarmStart,
    _out: &mut Prediction,
) -> Result<(), PredictError> {
    todo!("predictor helper")
}
