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
