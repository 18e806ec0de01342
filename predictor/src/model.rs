//! A ball type's model: per-ball constants, normalisation, the MLP, and the on-disk format
//! (`model.toml` text + `weights.safetensors` bytes, see `predictor/MODEL_FORMAT.md`). Parsing and
//! encoding are pure (strings and byte slices); the registry in the server does the file I/O and names
//! the file in its errors. Every validation error names the offending field or tensor.
use std::collections::HashMap;

use nalgebra::{DMatrix, DVector};
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

pub use crate::auto::AutoConstants;
use crate::auto::MethodErrors;
use crate::rebound_correction::ReboundCorrection;
use std::collections::BTreeMap;

/// Number of MLP inputs: position, velocity, acceleration, jerk of the cubic state (seed Sec. 4.1).
pub const FEATURES: usize = 12;
/// Number of MLP outputs: c_x3, c_y4, c_z4 (seed Sec. 4.1).
pub const TARGETS: usize = 3;
/// The `format` value this code reads and writes.
pub const FORMAT_VERSION: u32 = 1;
const TOML_FILE: &str = "model.toml";
const WEIGHTS_FILE: &str = "weights.safetensors";

/// Per-ball-type constants of the seed closed forms, SI.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BallConstants {
    /// Seed Eq. (9) exponent rate, 1/s (shuttlecock: -1.87).
    pub c_y2: f64,
    /// Seed Eq. (11) terminal vertical speed, m/s (shuttlecock: -12).
    pub c_z3: f64,
}

/// Mean and standard deviation per component: `normalised = (raw - mean) / std`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

impl Normalisation {
    /// Identity normalisation of `n` components (mean 0, std 1).
    pub fn identity(n: usize) -> Self {
        Self {
            mean: vec![0.0; n],
            std: vec![1.0; n],
        }
    }

    /// Mean and (population) standard deviation of `samples`, each of length `n`; a std below
    /// `std_floor` is raised to it (features that are constant by construction, such as the position at
    /// the frame origin, would otherwise give std = 0).
    pub fn from_samples<S: AsRef<[f64]>>(samples: &[S], n: usize, std_floor: f64) -> Self {
        let mut mean = vec![0.0; n];
        let mut std = vec![0.0; n];
        let count = samples.len().max(1) as f64;
        for s in samples {
            for (m, v) in mean.iter_mut().zip(s.as_ref()) {
                *m += v / count;
            }
        }
        for s in samples {
            for ((sd, m), v) in std.iter_mut().zip(&mean).zip(s.as_ref()) {
                *sd += (v - m) * (v - m) / count;
            }
        }
        for sd in &mut std {
            *sd = sd.sqrt().max(std_floor);
        }
        Self { mean, std }
    }

    fn validate(&self, name: &str, n: usize) -> Result<(), ModelError> {
        let invalid = |field: String, reason: String| ModelError::Invalid {
            file: TOML_FILE,
            field,
            reason,
        };
        if self.mean.len() != n {
            return Err(invalid(
                format!("{name}.mean"),
                format!("has {} values, expected {n}", self.mean.len()),
            ));
        }
        if self.std.len() != n {
            return Err(invalid(
                format!("{name}.std"),
                format!("has {} values, expected {n}", self.std.len()),
            ));
        }
        for (i, m) in self.mean.iter().enumerate() {
            if !m.is_finite() {
                return Err(invalid(
                    format!("{name}.mean[{i}]"),
                    format!("is not finite ({m})"),
                ));
            }
        }
        for (i, s) in self.std.iter().enumerate() {
            if !(s.is_finite() && *s > 0.0) {
                return Err(invalid(
                    format!("{name}.std[{i}]"),
                    format!("must be finite and > 0 (got {s})"),
                ));
            }
        }
        Ok(())
    }
}

/// A dense ReLU MLP: 12 inputs, hidden ReLU layers, 3 linear outputs. Layer `i` maps
/// `weights[i].ncols()` inputs to `weights[i].nrows()` outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    pub weights: Vec<DMatrix<f64>>,
    pub biases: Vec<DVector<f64>>,
}

impl Mlp {
    /// Layer widths, input first (12, hidden..., 3).
    pub fn widths(&self) -> Vec<usize> {
        let mut w = Vec::with_capacity(self.weights.len() + 1);
        if let Some(first) = self.weights.first() {
            w.push(first.ncols());
        }
        w.extend(self.weights.iter().map(|m| m.nrows()));
        w
    }

    /// Test support: an MLP of the given hidden widths whose output is `normalised_output` for every
    /// input (zero last layer, bias = the output). Build the normalised value with
    /// [`Normalisation`]: `(constant - mean) / std`. Not a model to ship: it ignores its input.
    pub fn constant_output(hidden: &[usize], normalised_output: [f64; TARGETS]) -> Self {
        let mut widths = vec![FEATURES];
        widths.extend_from_slice(hidden);
        widths.push(TARGETS);
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        for (l, pair) in widths.windows(2).enumerate() {
            let (inp, out) = (pair[0], pair[1]);
            let last = l + 2 == widths.len();
            // Hidden layers carry a small deterministic pattern so inference is exercised; the zero
            // last layer makes the output exactly the bias.
            let w = if last {
                DMatrix::zeros(out, inp)
            } else {
                DMatrix::from_fn(out, inp, |r, c| {
                    (((r * 7 + c * 3) % 11) as f64 - 5.0) * 0.01
                })
            };
            let b = if last {
                DVector::from_column_slice(&normalised_output)
            } else {
                DVector::zeros(out)
            };
            weights.push(w);
            biases.push(b);
        }
        Self { weights, biases }
    }

    /// Checks 12 inputs, 3 outputs, chained shapes, finite values.
    pub fn validate(&self) -> Result<(), ModelError> {
        let invalid = |field: String, reason: String| ModelError::Invalid {
            file: WEIGHTS_FILE,
            field,
            reason,
        };
        if self.weights.is_empty() {
            return Err(invalid(
                "layers.0.weight".into(),
                "the MLP has no layers".into(),
            ));
        }
        if self.weights.len() != self.biases.len() {
            return Err(invalid(
                format!("layers.{}.bias", self.biases.len().min(self.weights.len())),
                format!(
                    "{} weight tensors but {} bias tensors",
                    self.weights.len(),
                    self.biases.len()
                ),
            ));
        }
        let mut inputs = FEATURES;
        for (i, (w, b)) in self.weights.iter().zip(&self.biases).enumerate() {
            if w.ncols() != inputs {
                return Err(invalid(
                    format!("layers.{i}.weight"),
                    format!(
                        "has {} inputs (shape [{}, {}]), expected {inputs}",
                        w.ncols(),
                        w.nrows(),
                        w.ncols()
                    ),
                ));
            }
            if w.nrows() == 0 {
                return Err(invalid(
                    format!("layers.{i}.weight"),
                    "has zero outputs".into(),
                ));
            }
            if b.len() != w.nrows() {
                return Err(invalid(
                    format!("layers.{i}.bias"),
                    format!("has {} values, expected {}", b.len(), w.nrows()),
                ));
            }
            if let Some(v) = w.iter().find(|v| !v.is_finite()) {
                return Err(invalid(
                    format!("layers.{i}.weight"),
                    format!("has a non-finite value ({v})"),
                ));
            }
            if let Some(v) = b.iter().find(|v| !v.is_finite()) {
                return Err(invalid(
                    format!("layers.{i}.bias"),
                    format!("has a non-finite value ({v})"),
                ));
            }
            inputs = w.nrows();
        }
        if inputs != TARGETS {
            return Err(invalid(
                format!("layers.{}.weight", self.weights.len() - 1),
                format!("has {inputs} outputs, expected {TARGETS}"),
            ));
        }
        Ok(())
    }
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

/// Held-out evaluation written by the trainer (`[validation]` in model.toml). Every field is optional.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Validation {
    /// Number of held-out flights evaluated.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub flights: Option<u32>,
    /// RMSE of the MLP outputs (c_x3, c_y4, c_z4) on held-out states, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_rmse: Option<[f64; TARGETS]>,
    /// Landing-point error (horizontal, metres) with 100 ms of flight remaining: median and 90th centile.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub median_error_100ms_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub p90_error_100ms_m: Option<f64>,
    /// The same with 200 ms of flight remaining.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub median_error_200ms_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub p90_error_200ms_m: Option<f64>,
    /// Free-form: how the figures were computed.
    #[serde(skip_serializing_if = "String::is_empty")]
    pub notes: String,
}

/// Coefficients of the physics predictor beyond `drag_k` (optional `[constants]` fields of model.toml;
/// the defaults below when absent). The Magnus vector is w = magnus_k * spin (1/s), in the flight frame
/// (x along the horizontal flight direction at the latest point, z up): `a_magnus = w x v`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhysicsConstants {
    /// Prior mean of w, flight frame, 1/s (default 0).
    pub magnus_prior_mean: [f64; 3],
    /// Prior std of each component of w, 1/s (default 10: loose).
    pub magnus_prior_std: f64,
    /// The prior std of w for the flight after a bounce seen on the surface, 1/s
    /// (`magnus_prior_std_after_bounce` in the file; default `None`: `magnus_prior_std`). The spin
    /// a bounce leaves is not the launches' the prior was calibrated on.
    pub magnus_prior_std_after_bounce: Option<f64>,
    /// Std of one observed coordinate, metres (default 0.002): weighs the prior against the points.
    pub position_std: f64,
    /// Exponential decay rate of the spin (and so of w), 1/s (default 0).
    pub spin_decay: f64,
    /// Prior std of the drag constant around `drag_k`, 1/m; 0 (the default) holds the drag at
    /// `drag_k`, > 0 fits it per flight.
    pub drag_prior_std: f64,
    /// The fit uses at most the latest this many points (`physics_window` in the file; default
    /// [`crate::physics::fit::DEFAULT_WINDOW`], which won on the real flights, whose constants drift
    /// over a flight; at least 3).
    pub window: usize,
    /// How many of a flight's first points the fit weighs down (`launch_frames` in the file;
    /// default 0: none), each by `launch_frame_weight` along the flight and upward, not sideways.
    /// The frames where a ball leaves a launcher (or a racket) lie off its free flight along it and
    /// upward: on the table-tennis training flights the fit of the first 20 points brought the ball
    /// down 6.4 ms late and 39 mm long, mostly from the first two frames. Only the flight's start
    /// (not the flight after a bounce seen on the surface) and only while the window reaches it.
    pub launch_frames: usize,
    /// The weight of each of those points' along-flight and vertical coordinates, relative to every
    /// other observed coordinate's 1 (`launch_frame_weight`; default 1; in (0, 1]).
    pub launch_frame_weight: f64,
    /// Factor on the physics fit's posterior standard deviations in a landing's uncertainty
    /// (`Landing::uncertainty`; default 1: the fit's own, from `position_std` and the priors),
    /// calibrated on training flights so that the stated spread matches the errors
    /// (`balltraj calibrate-auto --uncertainty`).
    pub uncertainty_scale: f64,
    /// Std of an unmodelled constant acceleration on each axis from the latest point on, m/s^2
    /// (`model_error_accel` in the file; default 0): the stated spreads add what it does to the
    /// position and velocity `tau` seconds ahead (`a^2 tau^4 / 4` and `a^2 tau^2` per axis), which
    /// the fit's posterior, from the camera noise and the priors alone, does not know. Calibrated
    /// with `uncertainty_scale` on the training flights' landings and crossings of planes above them
    /// (`balltraj calibrate-auto --uncertainty --model-error`).
    pub model_error_accel: f64,
    /// `uncertainty_scale` for the fits of a flight after a bounce seen on the surface
    /// (`uncertainty_scale_after_bounce` in the file; default `None`: `uncertainty_scale`). Those
    /// fits start on few points with a spin the bounce changed, and miss by more than their
    /// posterior says; calibrated on the training flights' crossings after their bounce
    /// (`balltraj calibrate-auto --uncertainty --after-bounce-fractions`).
    pub uncertainty_scale_after_bounce: Option<f64>,
    /// The squared Mahalanobis distance, in the stated (scaled) spread, that held each fraction
    /// [`ELLIPSE_LEVELS`] of the training flights' crossings (`ellipse_mahalanobis2` in the file;
    /// default `None`: the Gaussian's, [`gaussian_ellipse_mahalanobis2`]). The errors are heavier-
    /// tailed than a Gaussian: with 90 % matched by `uncertainty_scale`, the Gaussian's 50 % ellipse
    /// holds more than half and its 99 % one less. Measured by `balltraj calibrate-auto
    /// --uncertainty` on the same crossings as the scale; it changes no prediction, only what an
    /// ellipse of a level is.
    pub ellipse_mahalanobis2: Option<[f64; ELLIPSE_LEVELS.len()]>,
    /// The same for the fits of the flight after a bounce (`ellipse_mahalanobis2_after_bounce`;
    /// default `None`), measured on the crossings `uncertainty_scale_after_bounce` is fitted on.
    pub ellipse_mahalanobis2_after_bounce: Option<[f64; ELLIPSE_LEVELS.len()]>,
    /// Factor on the standard deviation of a crossing's time that the fit's (scaled) spread gives
    /// (`time_uncertainty_scale` in the file; default 1). The scales above are fitted on the spread
    /// within the plane; the time's is the spread along its normal, a different direction of the
    /// same posterior ([`TimeSpread`]).
    pub time_uncertainty_scale: f64,
    /// Std of an error of the flight's velocity along a crossing plane's normal that the fit's
    /// posterior does not know, m/s (`time_model_error` in the file; default 0): the crossing's
    /// place along the normal is off by it times the time ahead, and its time by that over the
    /// speed through the plane ([`TimeSpread`]). The throws' fall is a drag the model's does not
    /// follow. Calibrated with `time_uncertainty_scale` on the training flights' crossings
    /// (`balltraj calibrate-auto --uncertainty --time-spread`).
    pub time_model_error: f64,
    /// `time_uncertainty_scale` for the fits of a flight after a bounce seen on the surface
    /// (`time_uncertainty_scale_after_bounce` in the file; default `None`:
    /// `time_uncertainty_scale`), calibrated on the crossings after the bounce with
    /// `time_model_error` (`--time-spread --after-bounce-fractions`).
    pub time_uncertainty_scale_after_bounce: Option<f64>,
    /// The half widths, in stated time standard deviations, of the central intervals that held
    /// [`ELLIPSE_LEVELS`] of the training flights' crossing times (`time_half_widths` in the file;
    /// default `None`: a Gaussian's, [`gaussian_time_half_widths`]). Measured by `balltraj
    /// calibrate-auto --uncertainty` on the crossings the time's constants are fitted on; it
    /// changes no prediction, only what an interval of a level is.
    pub time_half_widths: Option<[f64; ELLIPSE_LEVELS.len()]>,
    /// The same for the fits of the flight after a bounce (`time_half_widths_after_bounce`).
    pub time_half_widths_after_bounce: Option<[f64; ELLIPSE_LEVELS.len()]>,
}

/// Checks a table of ellipses at [`ELLIPSE_LEVELS`]: finite, > 0, <= 1e6, rising strictly.
fn validate_ellipse_table(field: &str, t: &[f64; ELLIPSE_LEVELS.len()]) -> Result<(), ModelError> {
    if let Some(v) = t
        .iter()
        .find(|v| !(v.is_finite() && **v > 0.0 && **v <= 1e6))
    {
        return Err(invalid_toml(
            field,
            format!("every value must be finite, > 0 and <= 1e6 (got {v})"),
        ));
    }
    if t.windows(2).any(|w| w[1] <= w[0]) {
        return Err(invalid_toml(
            field,
            format!(
                "must rise strictly with the levels {ELLIPSE_LEVELS:?} (got {t:?}): a wider ellipse or interval holds more"
            ),
        ));
    }
    Ok(())
}

/// The levels of [`PhysicsConstants::ellipse_mahalanobis2`]: the fractions of true crossings its
/// ellipses hold.
pub const ELLIPSE_LEVELS: [f64; 5] = [0.5, 0.75, 0.9, 0.95, 0.99];

/// The half width, in standard deviations, of a Gaussian's central interval holding each of
/// [`ELLIPSE_LEVELS`] (0.674, 1.150, 1.645, 1.960, 2.576).
pub fn gaussian_time_half_widths() -> [f64; ELLIPSE_LEVELS.len()] {
    [
        0.674_489_750_196_081_7,
        1.150_349_380_376_008,
        1.644_853_626_951_472_2,
        1.959_963_984_540_054,
        2.575_829_303_548_901,
    ]
}

/// The squared Mahalanobis distance of a 2-D Gaussian's ellipse holding each of [`ELLIPSE_LEVELS`]:
/// -2 ln(1 - q) (1.386, 2.773, 4.605, 5.991, 9.210).
pub fn gaussian_ellipse_mahalanobis2() -> [f64; ELLIPSE_LEVELS.len()] {
    ELLIPSE_LEVELS.map(|q| -2.0 * (1.0 - q).ln())
}

impl Default for PhysicsConstants {
    fn default() -> Self {
        Self {
            magnus_prior_mean: [0.0; 3],
            magnus_prior_std: 10.0,
            magnus_prior_std_after_bounce: None,
            position_std: 0.002,
            spin_decay: 0.0,
            drag_prior_std: 0.0,
            window: crate::physics::fit::DEFAULT_WINDOW,
            launch_frames: 0,
            launch_frame_weight: 1.0,
            uncertainty_scale: 1.0,
            model_error_accel: 0.0,
            uncertainty_scale_after_bounce: None,
            ellipse_mahalanobis2: None,
            ellipse_mahalanobis2_after_bounce: None,
            time_uncertainty_scale: 1.0,
            time_model_error: 0.0,
            time_uncertainty_scale_after_bounce: None,
            time_half_widths: None,
            time_half_widths_after_bounce: None,
        }
    }
}

/// How a model states the spread of a crossing's time: `PhysicsConstants::time_uncertainty_scale`
/// and `time_model_error`. Copy; the default (1, 0) is the fit's own time spread.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeSpread {
    pub scale: f64,
    /// m/s.
    pub model_error: f64,
}

impl Default for TimeSpread {
    fn default() -> Self {
        Self {
            scale: 1.0,
            model_error: 0.0,
        }
    }
}

impl TimeSpread {
    /// The stated variance of a crossing's time `tau` seconds after the latest point, from the
    /// variance `time_var` (s^2) that the fit's spread (scaled, with its model error term) gives
    /// along the plane's normal, the flight crossing at `normal_speed` (m/s) along it:
    /// `scale^2 time_var + (model_error tau / normal_speed)^2`. Not finite when the flight does not
    /// move through the plane and there is a model error.
    pub fn var(&self, time_var: f64, tau: f64, normal_speed: f64) -> f64 {
        let fit = self.scale * self.scale * time_var.max(0.0);
        if self.model_error == 0.0 {
            return fit;
        }
        let c = self.model_error * tau.max(0.0) / normal_speed.abs();
        fit + c * c
    }
}

/// Largest `physics_window` a model file may give.
pub const MAX_PHYSICS_WINDOW: usize = 1000;

impl PhysicsConstants {
    /// The factor on the posterior of a fit of the flight before the surface's first bounce
    /// (`after_bounce` false) or after one: `uncertainty_scale` or
    /// `uncertainty_scale_after_bounce`.
    /// The constants of the stated time's spread, for a fit of the flight before the first
    /// bounce (`after_bounce` false) or after one.
    pub fn time_spread_for(&self, after_bounce: bool) -> TimeSpread {
        TimeSpread {
            scale: match self.time_uncertainty_scale_after_bounce {
                Some(s) if after_bounce => s,
                _ => self.time_uncertainty_scale,
            },
            model_error: self.time_model_error,
        }
    }

    pub fn uncertainty_scale_for(&self, after_bounce: bool) -> f64 {
        match self.uncertainty_scale_after_bounce {
            Some(s) if after_bounce => s,
            _ => self.uncertainty_scale,
        }
    }

    /// The squared Mahalanobis distances of the ellipses holding [`ELLIPSE_LEVELS`] of the true
    /// crossings, for a fit of the flight before the first bounce (`after_bounce` false) or after
    /// one, and whether the model measured them (else the Gaussian's). After a bounce: the table
    /// after it, else, where the model has no scale of its own there, the table before it.
    pub fn ellipse_mahalanobis2_for(
        &self,
        after_bounce: bool,
    ) -> ([f64; ELLIPSE_LEVELS.len()], bool) {
        let table = if after_bounce {
            self.ellipse_mahalanobis2_after_bounce.or(self
                .uncertainty_scale_after_bounce
                .is_none()
                .then_some(self.ellipse_mahalanobis2)
                .flatten())
        } else {
            self.ellipse_mahalanobis2
        };
        table.map_or_else(|| (gaussian_ellipse_mahalanobis2(), false), |t| (t, true))
    }

    /// The half widths of the time's central intervals at [`ELLIPSE_LEVELS`] for a fit of the
    /// flight before the first bounce (`after_bounce` false) or after one, and whether the model
    /// measured them: as [`PhysicsConstants::ellipse_mahalanobis2_for`], with the time's scale after
    /// the bounce.
    pub fn time_half_widths_for(&self, after_bounce: bool) -> ([f64; ELLIPSE_LEVELS.len()], bool) {
        let table = if after_bounce {
            self.time_half_widths_after_bounce.or(self
                .time_uncertainty_scale_after_bounce
                .is_none()
                .then_some(self.time_half_widths)
                .flatten())
        } else {
            self.time_half_widths
        };
        table.map_or_else(|| (gaussian_time_half_widths(), false), |t| (t, true))
    }

    fn validate(&self) -> Result<(), ModelError> {
        for (field, table) in [
            ("constants.ellipse_mahalanobis2", self.ellipse_mahalanobis2),
            (
                "constants.ellipse_mahalanobis2_after_bounce",
                self.ellipse_mahalanobis2_after_bounce,
            ),
            ("constants.time_half_widths", self.time_half_widths),
            (
                "constants.time_half_widths_after_bounce",
                self.time_half_widths_after_bounce,
            ),
        ] {
            if let Some(t) = table {
                validate_ellipse_table(field, &t)?;
            }
        }
        for (i, m) in self.magnus_prior_mean.iter().enumerate() {
            if !(m.is_finite() && m.abs() <= 1e3) {
                return Err(invalid_toml(
                    &format!("constants.magnus_prior_mean[{i}]"),
                    format!("must be finite with |value| <= 1e3 1/s (got {m})"),
                ));
            }
        }
        let s = self.magnus_prior_std;
        if !(s.is_finite() && s > 0.0 && s <= 1e6) {
            return Err(invalid_toml(
                "constants.magnus_prior_std",
                format!("must be finite, > 0 and <= 1e6 1/s (got {s})"),
            ));
        }
        if let Some(s) = self.magnus_prior_std_after_bounce
            && !(s.is_finite() && s > 0.0 && s <= 1e6)
        {
            return Err(invalid_toml(
                "constants.magnus_prior_std_after_bounce",
                format!("must be finite, > 0 and <= 1e6 1/s (got {s})"),
            ));
        }
        let p = self.position_std;
        if !(p.is_finite() && p > 0.0 && p <= 1.0) {
            return Err(invalid_toml(
                "constants.position_std",
                format!("must be finite, > 0 and <= 1 m (got {p})"),
            ));
        }
        let d = self.spin_decay;
        if !(d.is_finite() && (0.0..=1e3).contains(&d)) {
            return Err(invalid_toml(
                "constants.spin_decay",
                format!("must be finite, >= 0 and <= 1e3 1/s (got {d})"),
            ));
        }
        let k = self.drag_prior_std;
        if !(k.is_finite() && (0.0..=1e3).contains(&k)) {
            return Err(invalid_toml(
                "constants.drag_prior_std",
                format!("must be finite, >= 0 and <= 1e3 1/m (got {k})"),
            ));
        }
        let u = self.uncertainty_scale;
        if !(u.is_finite() && u > 0.0 && u <= 1e3) {
            return Err(invalid_toml(
                "constants.uncertainty_scale",
                format!("must be finite, > 0 and <= 1e3 (got {u})"),
            ));
        }
        if let Some(u) = self.uncertainty_scale_after_bounce
            && !(u.is_finite() && u > 0.0 && u <= 1e3)
        {
            return Err(invalid_toml(
                "constants.uncertainty_scale_after_bounce",
                format!("must be finite, > 0 and <= 1e3 (got {u})"),
            ));
        }
        let a = self.model_error_accel;
        if !(a.is_finite() && (0.0..=1e3).contains(&a)) {
            return Err(invalid_toml(
                "constants.model_error_accel",
                format!("must be finite, >= 0 and <= 1e3 m/s^2 (got {a})"),
            ));
        }
        for (field, s) in [
            (
                "constants.time_uncertainty_scale",
                Some(self.time_uncertainty_scale),
            ),
            (
                "constants.time_uncertainty_scale_after_bounce",
                self.time_uncertainty_scale_after_bounce,
            ),
        ] {
            if let Some(s) = s
                && !(s.is_finite() && s > 0.0 && s <= 1e3)
            {
                return Err(invalid_toml(
                    field,
                    format!("must be finite, > 0 and <= 1e3 (got {s})"),
                ));
            }
        }
        let c = self.time_model_error;
        if !(c.is_finite() && (0.0..=10.0).contains(&c)) {
            return Err(invalid_toml(
                "constants.time_model_error",
                format!("must be finite, >= 0 and <= 10 m/s (got {c})"),
            ));
        }
        if self.launch_frames > MAX_PHYSICS_WINDOW {
            return Err(invalid_toml(
                "constants.launch_frames",
                format!(
                    "must be at most {MAX_PHYSICS_WINDOW} points (got {})",
                    self.launch_frames
                ),
            ));
        }
        let w = self.launch_frame_weight;
        if !(w.is_finite() && w > 0.0 && w <= 1.0) {
            return Err(invalid_toml(
                "constants.launch_frame_weight",
                format!("must be finite, > 0 and <= 1 (got {w})"),
            ));
        }
        if !(3..=MAX_PHYSICS_WINDOW).contains(&self.window) {
            return Err(invalid_toml(
                "constants.physics_window",
                format!(
                    "must be at least 3 and at most {MAX_PHYSICS_WINDOW} points (got {})",
                    self.window
                ),
            ));
        }
        Ok(())
    }
}

/// The seed method's network: its MLP and the normalisations of its inputs and outputs
/// (`[features]`, `[targets]`, `[mlp]` of model.toml and the tensors of `weights.safetensors`).
#[derive(Debug, Clone, PartialEq)]
pub struct SeedNet {
    pub feature_norm: Normalisation,
    pub target_norm: Normalisation,
    pub mlp: Mlp,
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
    /// The physics predictor's Magnus prior, noise and spin decay (optional in model.toml).
    pub physics: PhysicsConstants,
    /// The auto method's prior and weighting (optional `[auto]` table of model.toml).
    pub auto: AutoConstants,
    /// The seed method's network. `None`: a model built from the ball's physics alone (no `[features]`,
    /// `[targets]`, `[mlp]` and no `weights.safetensors`), which serves every method but `seed`.
    pub net: Option<SeedNet>,
    pub provenance: Provenance,
    pub validation: Validation,
    /// The bounce model (`[bounce]` in model.toml), when the model has one: predictions then go on
    /// through the first bounce (`crate::rebound`). `None`: predictions stop at the landing, as before.
    pub bounce: Option<BounceParams>,
    /// Learned corrections of the rebound velocity (`[rebound_correction]` in model.toml, one table
    /// or an array of tables, each for a range of updates by number of points and/or observed
    /// duration; needs `[bounce]`): `crate::rebound_correction`. Empty: the bounce as `bounce`
    /// models it.
    pub rebound_correction: Vec<ReboundCorrection>,
    /// Named surface kinds the bounce may meet besides its own (`[surfaces.<name>]` in model.toml:
    /// restitution and friction; needs `[bounce]`), chosen per court or per request
    /// (`Surface.kind`). A kind's bounce is the physical impulse with its constants: the learned
    /// bounce map and rebound correction were learned on the model's own surface and do not serve
    /// it. Empty: the model's own bounce only.
    pub surfaces: BTreeMap<String, crate::physics::bounce::Surface>,
}

/// Longest surface kind name a model may give.
pub const MAX_SURFACE_KIND_LEN: usize = 64;

/// Checks a surface kind's name: 1 to [`MAX_SURFACE_KIND_LEN`] characters of `a-z`, `0-9`, `_`
/// and `-`.
pub fn validate_surface_kind_name(name: &str) -> Result<(), String> {
    let ok = !name.is_empty()
        && name.len() <= MAX_SURFACE_KIND_LEN
        && name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(format!(
            "a surface kind is 1 to {MAX_SURFACE_KIND_LEN} characters of a-z, 0-9, _ and - (got {name:?})"
        ))
    }
}

/// `[surfaces.<name>]` as written.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SurfaceKindFile {
    restitution: f64,
    friction: f64,
}

/// `[rebound_correction]` as written: one table (older files, and a single correction) or an array
/// of tables.
#[derive(Debug, Clone, Serialize)]
#[serde(untagged)]
enum CorrectionsFile {
    One(Box<ReboundCorrection>),
    Many(Vec<ReboundCorrection>),
}

/// By hand, not `untagged`: an untagged enum answers every error inside a table with "data did
/// not match any variant", and a file's author needs the field and the reason.
impl<'de> Deserialize<'de> for CorrectionsFile {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = CorrectionsFile;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("a [rebound_correction] table or [[rebound_correction]] tables")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                map: A,
            ) -> Result<Self::Value, A::Error> {
                ReboundCorrection::deserialize(serde::de::value::MapAccessDeserializer::new(map))
                    .map(|c| CorrectionsFile::One(Box::new(c)))
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                seq: A,
            ) -> Result<Self::Value, A::Error> {
                Vec::<ReboundCorrection>::deserialize(serde::de::value::SeqAccessDeserializer::new(
                    seq,
                ))
                .map(CorrectionsFile::Many)
            }
        }
        deserializer.deserialize_any(Visitor)
    }
}

impl CorrectionsFile {
    fn of(c: &[ReboundCorrection]) -> Option<Self> {
        match c {
            [] => None,
            [one] => Some(Self::One(Box::new(one.clone()))),
            many => Some(Self::Many(many.to_vec())),
        }
    }

    fn into_vec(self) -> Vec<ReboundCorrection> {
        match self {
            Self::One(c) => vec![*c],
            Self::Many(v) => v,
        }
    }
}

/// How the ball rebounds from its surface and flies after it (`[bounce]` in model.toml, SI): Garwin's
/// rigid-ball impulse of `physics::bounce` (restitution along the surface normal, Coulomb friction on
/// the contact point's slip, which includes the spin, and the spin change that friction implies),
/// then gravity + drag + Magnus (`a = -g e_z - drag_k |v| v + magnus_k (spin x v)`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BounceParams {
    /// Normal coefficient of restitution: v_n' = -e v_n.
    pub restitution: f64,
    /// Coulomb friction coefficient between ball and surface.
    pub friction: f64,
    /// Ball radius, metres (the lever arm of the friction on the spin).
    pub radius: f64,
    /// Moment of inertia as a fraction of m r^2 (2/3 thin shell, 2/5 solid sphere).
    pub inertia_factor: f64,
    /// Magnus coefficient (dimensionless): Magnus vector w = magnus_k * spin, spin in rad/s. Turns
    /// the physics fit's Magnus vector into a spin for the bounce and back. 0: no Magnus force (spin
    /// then comes in as zero).
    pub magnus_k: f64,
    /// Spin decay after the bounce, 1/s.
    #[serde(default)]
    pub spin_decay: f64,
    /// Drag constant after the bounce when the prediction has no physics fit of its own (1/m); with
    /// one, the fitted drag is used.
    pub drag_k: f64,
    /// Where the spin going into the bounce comes from when the prediction has a physics fit: the
    /// fit's Magnus vector (`fit`, the default) or the model's Magnus prior mean (`prior`: a
    /// spin fitted from a few frames can be noisier than the population's mean).
    #[serde(default, skip_serializing_if = "SpinIn::is_fit")]
    pub spin_in: SpinIn,
    /// Default surface (plane of the ball's centre at contact: z = z0 + slope_x x + slope_y y) when
    /// neither the request nor the court gives one; absent: the plane z = landing_z.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub surface: Option<SurfacePlane>,
    /// A learned linear bounce map (`[bounce.map]`): when present, the rebound is this map of the
    /// contact state instead of the physical (restitution + friction) bounce.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<BounceMap>,
    /// The surface is level in reality, so a tilt of it in the camera frame is the frame's: gravity
    /// is taken along the surface's downward normal (physics fit, flight to the contact and after
    /// it). Default false: gravity along -z whatever the surface.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub level_surface: bool,
    /// Standard deviation of the rebound velocity's error beyond what the pre-bounce fit's spread
    /// explains, in the contact's axes (side, forward, up), m/s: what the bounce model and any
    /// correction leave, learned on training flights (`balltraj rebound-spread`, with
    /// `rebound_fit_scale`; a correction stage's own by `balltraj rebound-correction`). It widens
    /// the served bounce's stated spread (`BounceContact.uncertainty`); a learned correction stage
    /// that carries its own `residual_std` replaces it for the updates it serves. Default 0.
    #[serde(default, skip_serializing_if = "is_zero3")]
    pub rebound_velocity_std: [f64; 3],
    /// Factor on the pre-bounce fit's part of the served bounce's stated spread, for the updates
    /// no learned correction stage serves (a stage's own `fit_scale` replaces it for its updates).
    /// Learned with `rebound_velocity_std` on training flights by `balltraj rebound-spread`; the
    /// fit's spread carried through the contact and the bounce need not be as calibrated after it
    /// as it was before. Default 1.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub rebound_fit_scale: f64,
    /// Factor on the stated time spread after the bounce (the crossing times of intercepts after
    /// it, the second landing's `time_std`), for the updates no learned correction stage serves (a
    /// stage's own `time_spread_scale` replaces it for its updates). Learned after the two above
    /// by `balltraj rebound-spread`, on the same crossings' times: the place spread is fitted to
    /// places, where the rebound's vertical velocity error, which sets most of the time's spread,
    /// is hardly told apart from the forward one. No place spread changes. Default 1.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub rebound_time_spread_scale: f64,
    /// The ellipses of the served bounce's stated spread (`BounceContact.uncertainty`, and the
    /// intercepts and second landing of a flight carried through the bounce) at the levels
    /// [`ELLIPSE_LEVELS`]: the squared Mahalanobis distances that held each level of the training
    /// crossings it was learned on (`balltraj rebound-spread`, `balltraj rebound-correction
    /// --spreads-only`). Absent: the Gaussian's. It changes no prediction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rebound_ellipse_mahalanobis2: Option<[f64; ELLIPSE_LEVELS.len()]>,
}

fn is_zero3(v: &[f64; 3]) -> bool {
    v.iter().all(|&x| x == 0.0)
}

fn one() -> f64 {
    1.0
}

fn is_one(v: &f64) -> bool {
    *v == 1.0
}

/// Checks a standard deviation triple (side, forward, up), m/s: finite, within [0, 100].
pub fn validate_velocity_std(field: &str, v: &[f64; 3]) -> Result<(), String> {
    if v.iter().all(|x| x.is_finite() && (0.0..=100.0).contains(x)) {
        Ok(())
    } else {
        Err(format!(
            "`{field}` must be three finite numbers within [0, 100] m/s (got {v:?})"
        ))
    }
}

/// Largest coefficient magnitude accepted in a bounce map (its inputs are in m/s and 1/s).
pub const MAX_BOUNCE_MAP_COEFFICIENT: f64 = 1e3;

/// A learned affine bounce map in the contact's own axes (x to the side, y along the horizontal
/// direction of the velocity into the contact, z up): with `x = [v_x, v_y, v_z, w_x, w_y, w_z, 1]`
/// (velocity into the contact, m/s, and Magnus vector, 1/s, both in those axes), the velocity after
/// the bounce is `rows[0..3] . x` and the Magnus vector after it `rows[3..6] . x`, in the same
/// axes. Learned by `balltraj bounce-map` (client/src/bounce_map.rs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BounceMap {
    /// 6 rows (v_x', v_y', v_z', w_x', w_y', w_z') of 7 coefficients (the 6 inputs, then the bias).
    pub rows: [[f64; 7]; 6],
}

impl BounceMap {
    /// The rebound's velocity and Magnus vector for a contact state, all in the contact's axes.
    pub fn apply(&self, vel: &[f64; 3], magnus: &[f64; 3]) -> ([f64; 3], [f64; 3]) {
        let x = [vel[0], vel[1], vel[2], magnus[0], magnus[1], magnus[2], 1.0];
        let row = |r: &[f64; 7]| r.iter().zip(&x).map(|(a, b)| a * b).sum::<f64>();
        let o: [f64; 6] = std::array::from_fn(|i| row(&self.rows[i]));
        ([o[0], o[1], o[2]], [o[3], o[4], o[5]])
    }

    /// Every coefficient finite and within ±[`MAX_BOUNCE_MAP_COEFFICIENT`].
    pub fn validate(&self) -> Result<(), ModelError> {
        for (i, row) in self.rows.iter().enumerate() {
            for (j, &c) in row.iter().enumerate() {
                if !(c.is_finite() && c.abs() <= MAX_BOUNCE_MAP_COEFFICIENT) {
                    return Err(invalid_toml(
                        "bounce.map.rows",
                        format!(
                            "row {i} coefficient {j} must be finite and within ±{MAX_BOUNCE_MAP_COEFFICIENT} (got {c})"
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// See [`BounceParams::spin_in`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SpinIn {
    #[default]
    Fit,
    Prior,
}

impl SpinIn {
    fn is_fit(&self) -> bool {
        *self == SpinIn::Fit
    }
}

/// A surface plane as written in model.toml and the courts file: the ball centre's contact plane
/// `z = z0 + slope_x x + slope_y y` (world frame, metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurfacePlane {
    pub z0: f64,
    #[serde(default)]
    pub slope_x: f64,
    #[serde(default)]
    pub slope_y: f64,
}

impl SurfacePlane {
    pub fn plane(&self) -> crate::bounce_predict::TablePlane {
        crate::bounce_predict::TablePlane {
            a: self.z0,
            b: self.slope_x,
            c: self.slope_y,
        }
    }
}

impl SeedModel {
    /// Gravity in the frame of the model's training data (see `[bounce] level_surface`): along the
    /// downward normal of its `[bounce.surface]` when that surface is declared level, else straight
    /// down. What in-process evaluations run the methods with (`PredictOptions::gravity`).
    pub fn frame_gravity(&self) -> [f64; 3] {
        let level = self
            .bounce
            .filter(|b| b.level_surface)
            .and_then(|b| b.surface)
            .map(|s| s.plane());
        crate::rebound::gravity_of_frame(level.as_ref())
    }
}

impl BounceParams {
    /// The catalogue's published constants of a ball (`physics::balls`) with the given post-bounce
    /// drag (the simulated models' bounce).
    pub fn from_spec(spec: &crate::physics::balls::BallSpec) -> Self {
        let aero = spec.aero();
        Self {
            restitution: spec.surface.restitution,
            friction: spec.surface.friction,
            radius: spec.radius,
            inertia_factor: spec.inertia_factor,
            magnus_k: aero.magnus_k,
            spin_decay: aero.spin_decay,
            drag_k: aero.drag_k,
            spin_in: SpinIn::Fit,
            surface: None,
            map: None,
            level_surface: false,
            rebound_velocity_std: [0.0; 3],
            rebound_fit_scale: 1.0,
            rebound_time_spread_scale: 1.0,
            rebound_ellipse_mahalanobis2: None,
        }
    }

    /// Checks every field; errors name it (`bounce.<field>`).
    pub fn validate(&self) -> Result<(), ModelError> {
        let ranges = [
            ("bounce.restitution", self.restitution, 0.0, 1.5),
            ("bounce.friction", self.friction, 0.0, 10.0),
            ("bounce.radius", self.radius, 1e-4, 1.0),
            ("bounce.inertia_factor", self.inertia_factor, 0.01, 1.0),
            ("bounce.magnus_k", self.magnus_k, 0.0, 1.0),
            ("bounce.spin_decay", self.spin_decay, 0.0, 1e3),
            ("bounce.drag_k", self.drag_k, 0.0, 1e3),
            (
                "bounce.rebound_fit_scale",
                self.rebound_fit_scale,
                0.0,
                100.0,
            ),
        ];
        for (field, v, lo, hi) in ranges {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(invalid_toml(
                    field,
                    format!("must be finite and within [{lo}, {hi}] (got {v})"),
                ));
            }
        }
        let t = self.rebound_time_spread_scale;
        if !(t.is_finite() && t > 0.0 && t <= 100.0) {
            return Err(invalid_toml(
                "bounce.rebound_time_spread_scale",
                format!("must be finite and within (0, 100] (got {t})"),
            ));
        }
        if let Some(s) = &self.surface {
            crate::rebound::validate_surface(&s.plane())
                .map_err(|e| invalid_toml("bounce.surface", e.to_string()))?;
        }
        if let Some(m) = &self.map {
            m.validate()?;
        }
        validate_velocity_std("bounce.rebound_velocity_std", &self.rebound_velocity_std)
            .map_err(|e| invalid_toml("bounce.rebound_velocity_std", e))?;
        if let Some(t) = &self.rebound_ellipse_mahalanobis2 {
            validate_ellipse_table("bounce.rebound_ellipse_mahalanobis2", t)?;
        }
        Ok(())
    }
}

/// Why a model could not be parsed or validated. `field` names the offending field or tensor.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("model.toml: {0}")]
    Toml(String),
    #[error("weights.safetensors: {0}")]
    Weights(String),
    #[error("{file}: field `{field}`: {reason}")]
    Invalid {
        file: &'static str,
        field: String,
        reason: String,
    },
}

/// The `model.toml` document as written on disk.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelFile {
    format: u32,
    ball_type: String,
    version: String,
    default_landing_z: f64,
    constants: ConstantsFile,
    // The seed network's tables: all three, or none (a model of the ball's physics alone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    features: Option<Normalisation>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    targets: Option<Normalisation>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    mlp: Option<MlpFile>,
    provenance: Provenance,
    #[serde(default)]
    validation: Validation,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    bounce: Option<BounceParams>,
    auto: Option<AutoFile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    rebound_correction: Option<CorrectionsFile>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    surfaces: BTreeMap<String, SurfaceKindFile>,
}

/// `[auto]`: every field optional (the defaults of [`AutoConstants`] when absent).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct AutoFile {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    prior_horizontal_m: Option<MethodErrors>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    prior_vertical_m: Option<MethodErrors>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    ewma_weight: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    physics_margin: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    transition_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    sharpness: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    weights_horizontal: Option<MethodErrors>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    weights_vertical: Option<MethodErrors>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ConstantsFile {
    c_y2: f64,
    c_z3: f64,
    drag_k: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    magnus_prior_mean: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    magnus_prior_std: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    magnus_prior_std_after_bounce: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    position_std: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    spin_decay: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    drag_prior_std: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    physics_window: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    launch_frames: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    launch_frame_weight: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    uncertainty_scale: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    model_error_accel: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    uncertainty_scale_after_bounce: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    ellipse_mahalanobis2: Option<[f64; ELLIPSE_LEVELS.len()]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    ellipse_mahalanobis2_after_bounce: Option<[f64; ELLIPSE_LEVELS.len()]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    time_uncertainty_scale: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    time_model_error: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    time_uncertainty_scale_after_bounce: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    time_half_widths: Option<[f64; ELLIPSE_LEVELS.len()]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    time_half_widths_after_bounce: Option<[f64; ELLIPSE_LEVELS.len()]>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MlpFile {
    /// Layer widths, input first: [12, hidden..., 3].
    layers: Vec<usize>,
    /// Only "relu" (hidden layers; the output layer is linear).
    activation: String,
}

fn invalid_toml(field: &str, reason: impl Into<String>) -> ModelError {
    ModelError::Invalid {
        file: TOML_FILE,
        field: field.to_string(),
        reason: reason.into(),
    }
}

fn invalid_weights(field: String, reason: impl Into<String>) -> ModelError {
    ModelError::Invalid {
        file: WEIGHTS_FILE,
        field,
        reason: reason.into(),
    }
}

/// The MLP of `[mlp]` with its tensors from `weights.safetensors`.
fn parse_mlp(file: &MlpFile, weights: &[u8]) -> Result<Mlp, ModelError> {
    if file.activation != "relu" {
        return Err(invalid_toml(
            "mlp.activation",
            format!("is {:?}, only \"relu\" is supported", file.activation),
        ));
    }
    let widths = &file.layers;
    if widths.len() < 2 {
        return Err(invalid_toml(
            "mlp.layers",
            "needs at least an input and an output width",
        ));
    }
    if widths[0] != FEATURES {
        return Err(invalid_toml(
            "mlp.layers",
            format!("input width is {}, expected {FEATURES}", widths[0]),
        ));
    }
    if widths[widths.len() - 1] != TARGETS {
        return Err(invalid_toml(
            "mlp.layers",
            format!(
                "output width is {}, expected {TARGETS}",
                widths[widths.len() - 1]
            ),
        ));
    }
    if let Some(w) = widths.iter().find(|w| **w == 0 || **w > 65_536) {
        return Err(invalid_toml(
            "mlp.layers",
            format!("width {w} is out of range 1..=65536"),
        ));
    }
    if weights.is_empty() {
        return Err(ModelError::Weights(
            "missing or empty, but model.toml's [mlp] needs the network's tensors".into(),
        ));
    }
    let st = SafeTensors::deserialize(weights).map_err(|e| ModelError::Weights(e.to_string()))?;
    let mut mlp = Mlp {
        weights: Vec::new(),
        biases: Vec::new(),
    };
    for (i, pair) in widths.windows(2).enumerate() {
        let (inp, out) = (pair[0], pair[1]);
        let w = read_tensor(&st, &format!("layers.{i}.weight"), &[out, inp])?;
        let b = read_tensor(&st, &format!("layers.{i}.bias"), &[out])?;
        // On disk [out, in] row-major (PyTorch's Linear layout).
        mlp.weights.push(DMatrix::from_row_slice(out, inp, &w));
        mlp.biases.push(DVector::from_vec(b));
    }
    let expected = 2 * (widths.len() - 1);
    if st.len() != expected {
        let mut names: Vec<&str> = st.names();
        names.sort_unstable();
        let extra = names
            .into_iter()
            .find(|n| {
                !(0..widths.len() - 1)
                    .any(|i| *n == format!("layers.{i}.weight") || *n == format!("layers.{i}.bias"))
            })
            .unwrap_or("?")
            .to_string();
        return Err(invalid_weights(
            extra,
            format!("unexpected tensor: mlp.layers {widths:?} needs exactly {expected} tensors"),
        ));
    }
    Ok(mlp)
}

/// Reads tensor `name` as f64 values with the expected shape (f32 or f64 on disk).
fn read_tensor(st: &SafeTensors<'_>, name: &str, shape: &[usize]) -> Result<Vec<f64>, ModelError> {
    let view = st
        .tensor(name)
        .map_err(|e| invalid_weights(name.to_string(), format!("missing or unreadable: {e}")))?;
    if view.shape() != shape {
        return Err(invalid_weights(
            name.to_string(),
            format!("has shape {:?}, expected {shape:?}", view.shape()),
        ));
    }
    let data = view.data();
    let values: Vec<f64> = match view.dtype() {
        Dtype::F64 => data
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect(),
        Dtype::F32 => data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
            .collect(),
        other => {
            return Err(invalid_weights(
                name.to_string(),
                format!("has dtype {other:?}, expected F32 or F64"),
            ));
        }
    };
    if let Some(v) = values.iter().find(|v| !v.is_finite()) {
        return Err(invalid_weights(
            name.to_string(),
            format!("has a non-finite value ({v})"),
        ));
    }
    Ok(values)
}

impl SeedModel {
    /// Test support: a model of `ball_type` with the given constants and MLP, identity feature
    /// normalisation, the given target normalisation, drag_k 0.1 /m, landing plane at z = 0.
    pub fn for_tests(
        ball_type: &str,
        constants: BallConstants,
        target_norm: Normalisation,
        mlp: Mlp,
    ) -> Self {
        Self {
            ball_type: ball_type.to_string(),
            version: "test".to_string(),
            constants,
            default_landing_z: 0.0,
            drag_k: 0.1,
            physics: PhysicsConstants::default(),
            auto: AutoConstants::default(),
            net: Some(SeedNet {
                feature_norm: Normalisation::identity(FEATURES),
                target_norm,
                mlp,
            }),
            provenance: Provenance {
                trained_on: "built in code by a test".to_string(),
                ..Provenance::default()
            },
            validation: Validation::default(),
            bounce: None,
            rebound_correction: Vec::new(),
            surfaces: BTreeMap::new(),
        }
    }

    /// Test support: a model whose MLP outputs `targets` (c_x3, c_y4, c_z4, flight frame) for every
    /// input: see [`Mlp::constant_output`].
    pub fn with_constant_targets(
        ball_type: &str,
        constants: BallConstants,
        targets: [f64; TARGETS],
    ) -> Self {
        let norm = Normalisation {
            mean: vec![0.0; TARGETS],
            std: vec![1.0; TARGETS],
        };
        Self::for_tests(
            ball_type,
            constants,
            norm,
            Mlp::constant_output(&[16], targets),
        )
    }

    /// Checks every invariant the predictor relies on; errors name the field or tensor.
    pub fn validate(&self) -> Result<(), ModelError> {
        if self.ball_type.is_empty() {
            return Err(invalid_toml("ball_type", "must not be empty"));
        }
        if self.version.is_empty() {
            return Err(invalid_toml("version", "must not be empty"));
        }
        let c = self.constants;
        if !(c.c_y2.is_finite() && c.c_y2.abs() >= 1e-9 && c.c_y2.abs() <= 1e3) {
            return Err(invalid_toml(
                "constants.c_y2",
                format!(
                    "must be finite with 1e-9 <= |c_y2| <= 1e3 1/s (got {})",
                    c.c_y2
                ),
            ));
        }
        if !(c.c_z3.is_finite() && c.c_z3.abs() <= 1e4) {
            return Err(invalid_toml(
                "constants.c_z3",
                format!("must be finite with |c_z3| <= 1e4 m/s (got {})", c.c_z3),
            ));
        }
        if !(self.drag_k.is_finite() && self.drag_k >= 0.0 && self.drag_k <= 1e3) {
            return Err(invalid_toml(
                "constants.drag_k",
                format!("must be finite, >= 0 and <= 1e3 1/m (got {})", self.drag_k),
            ));
        }
        if !self.default_landing_z.is_finite() {
            return Err(invalid_toml(
                "default_landing_z",
                format!("must be finite (got {})", self.default_landing_z),
            ));
        }
        self.physics.validate()?;
        if let Some(b) = &self.bounce {
            b.validate()?;
        }
        if !self.rebound_correction.is_empty() {
            if self.bounce.is_none() {
                return Err(invalid_toml(
                    "rebound_correction",
                    "corrects the bounce: the model needs a [bounce] table",
                ));
            }
            crate::rebound_correction::validate_all(&self.rebound_correction)
                .map_err(|(field, reason)| invalid_toml(&field, reason))?;
        }
        for (name, kind) in &self.surfaces {
            let field = format!("surfaces.{name}");
            if self.bounce.is_none() {
                return Err(invalid_toml(
                    &field,
                    "is a surface the ball bounces on: the model needs a [bounce] table",
                ));
            }
            validate_surface_kind_name(name).map_err(|e| invalid_toml(&field, e))?;
            for (key, v, hi) in [
                ("restitution", kind.restitution, 1.5),
                ("friction", kind.friction, 10.0),
            ] {
                if !(v.is_finite() && (0.0..=hi).contains(&v)) {
                    return Err(invalid_toml(
                        &format!("{field}.{key}"),
                        format!("must be finite and within [0, {hi}] (got {v})"),
                    ));
                }
            }
        }
        self.auto
            .validate()
            .map_err(|(field, reason)| invalid_toml(&field, reason))?;
        match &self.net {
            Some(net) => {
                net.feature_norm.validate("features", FEATURES)?;
                net.target_norm.validate("targets", TARGETS)?;
                net.mlp.validate()
            }
            None => Ok(()),
        }
    }

    /// Whether the model can run `method`: every method but `seed` (the paper's, which needs the
    /// MLP) runs on every model.
    pub fn serves(&self, method: crate::Method) -> bool {
        method != crate::Method::SeedMlp || self.net.is_some()
    }

    /// Why seed is refused on a model without the seed network (the predictor's and the wire's
    /// error say the same).
    pub fn no_seed_network(&self) -> String {
        format!(
            "method seed needs the seed network (MLP), and model {}/{} has none (it is built from \
             the ball's physics alone): ask for auto, physics, seed_free or parabola",
            self.ball_type, self.version
        )
    }

    /// Parses and validates a model from the text of `model.toml` and the bytes of
    /// `weights.safetensors`: shapes (12 in, 3 out, consistent layers), finiteness, positive stds. A
    /// model without the seed network (no `[features]`, `[targets]`, `[mlp]`) takes no weights: pass
    /// an empty slice.
    pub fn from_parts(model_toml: &str, weights: &[u8]) -> Result<SeedModel, ModelError> {
        let file: ModelFile =
            toml::from_str(model_toml).map_err(|e| ModelError::Toml(e.to_string()))?;
        if file.format != FORMAT_VERSION {
            return Err(invalid_toml(
                "format",
                format!("is {}, this build reads {FORMAT_VERSION}", file.format),
            ));
        }
        let net = match (file.features, file.targets, file.mlp) {
            (Some(features), Some(targets), Some(mlp)) => Some(SeedNet {
                feature_norm: features,
                target_norm: targets,
                mlp: parse_mlp(&mlp, weights)?,
            }),
            (None, None, None) if weights.is_empty() => None,
            (None, None, None) => {
                return Err(invalid_weights(
                    WEIGHTS_FILE.to_string(),
                    "is given, but model.toml has no [mlp] table (a model of the ball's physics \
                     alone takes no weights): add [features], [targets] and [mlp], or remove the file",
                ));
            }
            (f, t, m) => {
                let missing = [
                    (f.is_none(), "features"),
                    (t.is_none(), "targets"),
                    (m.is_none(), "mlp"),
                ]
                .into_iter()
                .find_map(|(missing, name)| missing.then_some(name))
                .unwrap_or("mlp");
                return Err(invalid_toml(
                    missing,
                    "is missing: [features], [targets] and [mlp] go together (the seed method's \
                     network), or all three are left out (a model of the ball's physics alone)",
                ));
            }
        };
        let model = SeedModel {
            ball_type: file.ball_type,
            version: file.version,
            constants: BallConstants {
                c_y2: file.constants.c_y2,
                c_z3: file.constants.c_z3,
            },
            default_landing_z: file.default_landing_z,
            drag_k: file.constants.drag_k,
            physics: {
                let d = PhysicsConstants::default();
                let c = &file.constants;
                PhysicsConstants {
                    magnus_prior_mean: c.magnus_prior_mean.unwrap_or(d.magnus_prior_mean),
                    magnus_prior_std: c.magnus_prior_std.unwrap_or(d.magnus_prior_std),
                    magnus_prior_std_after_bounce: c.magnus_prior_std_after_bounce,
                    position_std: c.position_std.unwrap_or(d.position_std),
                    spin_decay: c.spin_decay.unwrap_or(d.spin_decay),
                    drag_prior_std: c.drag_prior_std.unwrap_or(d.drag_prior_std),
                    window: c.physics_window.unwrap_or(d.window),
                    launch_frames: c.launch_frames.unwrap_or(d.launch_frames),
                    launch_frame_weight: c.launch_frame_weight.unwrap_or(d.launch_frame_weight),
                    uncertainty_scale: c.uncertainty_scale.unwrap_or(d.uncertainty_scale),
                    model_error_accel: c.model_error_accel.unwrap_or(d.model_error_accel),
                    uncertainty_scale_after_bounce: c.uncertainty_scale_after_bounce,
                    ellipse_mahalanobis2: c.ellipse_mahalanobis2,
                    ellipse_mahalanobis2_after_bounce: c.ellipse_mahalanobis2_after_bounce,
                    time_uncertainty_scale: c
                        .time_uncertainty_scale
                        .unwrap_or(d.time_uncertainty_scale),
                    time_model_error: c.time_model_error.unwrap_or(d.time_model_error),
                    time_uncertainty_scale_after_bounce: c.time_uncertainty_scale_after_bounce,
                    time_half_widths: c.time_half_widths,
                    time_half_widths_after_bounce: c.time_half_widths_after_bounce,
                }
            },
            auto: {
                let d = AutoConstants::default();
                let a = file.auto.as_ref();
                AutoConstants {
                    prior_horizontal_m: a
                        .and_then(|a| a.prior_horizontal_m)
                        .unwrap_or(d.prior_horizontal_m),
                    prior_vertical_m: a
                        .and_then(|a| a.prior_vertical_m)
                        .unwrap_or(d.prior_vertical_m),
                    ewma_weight: a.and_then(|a| a.ewma_weight).unwrap_or(d.ewma_weight),
                    physics_margin: a.and_then(|a| a.physics_margin).unwrap_or(d.physics_margin),
                    transition_s: a.and_then(|a| a.transition_s).unwrap_or(d.transition_s),
                    sharpness: a.and_then(|a| a.sharpness).unwrap_or(d.sharpness),
                    fixed_weights: match a.map(|a| (a.weights_horizontal, a.weights_vertical)) {
                        Some((Some(h), Some(v))) => Some([h, v]),
                        Some((None, None)) | None => None,
                        Some(_) => {
                            return Err(invalid_toml(
                                "auto.weights_horizontal",
                                "weights_horizontal and weights_vertical go together",
                            ));
                        }
                    },
                }
            },
            net,
            provenance: file.provenance,
            validation: file.validation,
            bounce: file.bounce,
            rebound_correction: file
                .rebound_correction
                .map_or_else(Vec::new, CorrectionsFile::into_vec),
            surfaces: file
                .surfaces
                .into_iter()
                .map(|(name, k)| {
                    (
                        name,
                        crate::physics::bounce::Surface {
                            restitution: k.restitution,
                            friction: k.friction,
                        },
                    )
                })
                .collect(),
        };
        model.validate()?;
        Ok(model)
    }

    /// Encodes the model back to (`model.toml` text, `weights.safetensors` bytes, f64 tensors); the
    /// bytes are empty for a model without the seed network (write no weights file then).
    pub fn to_parts(&self) -> Result<(String, Vec<u8>), ModelError> {
        self.validate()?;
        let (p, d) = (&self.physics, PhysicsConstants::default());
        let file = ModelFile {
            format: FORMAT_VERSION,
            ball_type: self.ball_type.clone(),
            version: self.version.clone(),
            default_landing_z: self.default_landing_z,
            constants: ConstantsFile {
                c_y2: self.constants.c_y2,
                c_z3: self.constants.c_z3,
                drag_k: self.drag_k,
                // Written only where they differ from the defaults (older files stay as they are).
                magnus_prior_mean: (p.magnus_prior_mean != d.magnus_prior_mean)
                    .then_some(p.magnus_prior_mean),
                magnus_prior_std: (p.magnus_prior_std != d.magnus_prior_std)
                    .then_some(p.magnus_prior_std),
                magnus_prior_std_after_bounce: p.magnus_prior_std_after_bounce,
                position_std: (p.position_std != d.position_std).then_some(p.position_std),
                spin_decay: (p.spin_decay != d.spin_decay).then_some(p.spin_decay),
                drag_prior_std: (p.drag_prior_std != d.drag_prior_std).then_some(p.drag_prior_std),
                physics_window: (p.window != d.window).then_some(p.window),
                launch_frames: (p.launch_frames != d.launch_frames).then_some(p.launch_frames),
                launch_frame_weight: (p.launch_frame_weight != d.launch_frame_weight)
                    .then_some(p.launch_frame_weight),
                uncertainty_scale: (p.uncertainty_scale != d.uncertainty_scale)
                    .then_some(p.uncertainty_scale),
                model_error_accel: (p.model_error_accel != d.model_error_accel)
                    .then_some(p.model_error_accel),
                uncertainty_scale_after_bounce: p.uncertainty_scale_after_bounce,
                ellipse_mahalanobis2: p.ellipse_mahalanobis2,
                ellipse_mahalanobis2_after_bounce: p.ellipse_mahalanobis2_after_bounce,
                time_uncertainty_scale: (p.time_uncertainty_scale != d.time_uncertainty_scale)
                    .then_some(p.time_uncertainty_scale),
                time_model_error: (p.time_model_error != d.time_model_error)
                    .then_some(p.time_model_error),
                time_uncertainty_scale_after_bounce: p.time_uncertainty_scale_after_bounce,
                time_half_widths: p.time_half_widths,
                time_half_widths_after_bounce: p.time_half_widths_after_bounce,
            },
            features: self.net.as_ref().map(|n| n.feature_norm.clone()),
            targets: self.net.as_ref().map(|n| n.target_norm.clone()),
            mlp: self.net.as_ref().map(|n| MlpFile {
                layers: n.mlp.widths(),
                activation: "relu".to_string(),
            }),
            provenance: self.provenance.clone(),
            validation: self.validation.clone(),
            bounce: self.bounce,
            rebound_correction: CorrectionsFile::of(&self.rebound_correction),
            surfaces: self
                .surfaces
                .iter()
                .map(|(name, k)| {
                    (
                        name.clone(),
                        SurfaceKindFile {
                            restitution: k.restitution,
                            friction: k.friction,
                        },
                    )
                })
                .collect(),
            auto: {
                let (a, d) = (&self.auto, AutoConstants::default());
                let file = AutoFile {
                    prior_horizontal_m: (a.prior_horizontal_m != d.prior_horizontal_m)
                        .then_some(a.prior_horizontal_m),
                    prior_vertical_m: (a.prior_vertical_m != d.prior_vertical_m)
                        .then_some(a.prior_vertical_m),
                    ewma_weight: (a.ewma_weight != d.ewma_weight).then_some(a.ewma_weight),
                    physics_margin: (a.physics_margin != d.physics_margin)
                        .then_some(a.physics_margin),
                    transition_s: (a.transition_s != d.transition_s).then_some(a.transition_s),
                    sharpness: (a.sharpness != d.sharpness).then_some(a.sharpness),
                    weights_horizontal: a.fixed_weights.map(|f| f[0]),
                    weights_vertical: a.fixed_weights.map(|f| f[1]),
                };
                let any = file.prior_horizontal_m.is_some()
                    || file.prior_vertical_m.is_some()
                    || file.ewma_weight.is_some()
                    || file.transition_s.is_some()
                    || file.physics_margin.is_some()
                    || file.sharpness.is_some()
                    || file.weights_horizontal.is_some();
                any.then_some(file)
            },
        };
        let text = toml::to_string(&file).map_err(|e| ModelError::Toml(e.to_string()))?;
        let Some(net) = &self.net else {
            // A model of the ball's physics alone has no weights file.
            return Ok((text, Vec::new()));
        };
        let mut buffers: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        for (i, (w, b)) in net.mlp.weights.iter().zip(&net.mlp.biases).enumerate() {
            let mut wb = Vec::with_capacity(w.len() * 8);
            for r in 0..w.nrows() {
                for c in 0..w.ncols() {
                    wb.extend_from_slice(&w[(r, c)].to_le_bytes());
                }
            }
            buffers.push((format!("layers.{i}.weight"), vec![w.nrows(), w.ncols()], wb));
            let bb: Vec<u8> = b.iter().flat_map(|v| v.to_le_bytes()).collect();
            buffers.push((format!("layers.{i}.bias"), vec![b.len()], bb));
        }
        let mut views = Vec::with_capacity(buffers.len());
        for (name, shape, data) in &buffers {
            let view = safetensors::tensor::TensorView::new(Dtype::F64, shape.clone(), data)
                .map_err(|e| ModelError::Weights(format!("{name}: {e}")))?;
            views.push((name.clone(), view));
        }
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), "balltraj-seed-mlp".to_string());
        let bytes = safetensors::serialize(views, Some(meta))
            .map_err(|e| ModelError::Weights(e.to_string()))?;
        Ok((text, bytes))
    }
}
