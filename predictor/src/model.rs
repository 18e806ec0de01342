//! A ball type's model: per-ball constants, normalisation, the MLP, and the on-disk format
//! (`model.toml` text + `weights.safetensors` bytes). Parsing and encoding are pure (strings and byte
//! slices); the registry in the server does the file I/O and names the file in its errors.
//! OWNER: predictor helper (to be completed).

/// Per-ball-type constants of the seed closed forms, SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BallConstants {
    /// Seed Eq. (9) exponent rate, 1/s (shuttlecock: -1.87).
    pub c_y2: f64,
    /// Seed Eq. (11) terminal vertical speed, m/s (shuttlecock: -12).
    pub c_z3: f64,
}

/// Mean and standard deviation per component: `normalised = (raw - mean) / std`.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalisation {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

/// A dense ReLU MLP: 12 inputs, hidden ReLU layers, 3 linear outputs. Layer `i` maps
/// `weights[i].ncols()` inputs to `weights[i].nrows()` outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    pub weights: Vec<nalgebra::DMatrix<f64>>,
    pub biases: Vec<nalgebra::DVector<f64>>,
}

/// Provenance and evaluation recorded by the trainer (free-form, reported by ListModels).
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Provenance {
    /// What it was trained on, in words ("simulated flights ..." / "real flights of ...").
    pub trained_on: String,
    #[serde(default)]
    pub datasets: Vec<String>,
    #[serde(default)]
    pub flights: u32,
    #[serde(default)]
    pub seed: u64,
    /// ISO date of training.
    #[serde(default)]
    pub created: String,
    #[serde(default)]
    pub notes: String,
}

/// One ball type's complete model, ready to predict.
#[derive(Debug, Clone, PartialEq)]
pub struct SeedModel {
    pub ball_type: String,
    pub version: String,
    pub constants: BallConstants,
    /// Default landing plane height (world z, metres) when a trajectory names none.
    pub default_landing_z: f64,
    /// Quadratic drag constant k (1/m, a = -k |v| v) used by the physics baseline.
    pub drag_k: f64,
    pub feature_norm: Normalisation,
    pub target_norm: Normalisation,
    pub mlp: Mlp,
    pub provenance: Provenance,
}

/// Why a model could not be parsed or validated. `field` names the offending field or tensor.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("model.toml: {0}")]
    Toml(String),
    #[error("weights.safetensors: {0}")]
    Weights(String),
    #[error("{file}: field `{field}`: {reason}")]
    Invalid { file: &'static str, field: String, reason: String },
}

impl SeedModel {
    /// Parses and validates a model from the text of `model.toml` and the bytes of
    /// `weights.safetensors`: shapes (12 in, 3 out, consistent layers), finiteness, positive stds.
    pub fn from_parts(_model_toml: &str, _weights: &[u8]) -> Result<SeedModel, ModelError> {
        todo!("predictor helper")
    }

    /// Encodes the model back to (`model.toml` text, `weights.safetensors` bytes).
    pub fn to_parts(&self) -> Result<(String, Vec<u8>), ModelError> {
        todo!("predictor helper")
    }
}
