//! Plain value types shared by every caller of the predictor.

/// One observed (or predicted) ball position: time in seconds, position in metres, z up.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Point {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Point {
    pub const fn new(t: f64, x: f64, y: f64, z: f64) -> Self {
        Self { t, x, y, z }
    }
}

/// Which prediction method runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Method {
    /// Seed paper: cubic state -> MLP constants -> closed-form fits -> error correction.
    #[default]
    SeedMlp,
    /// Control: seed closed forms, all nine free constants fitted to the points, no MLP.
    SeedFit,
    /// Physics: gravity + quadratic drag + Magnus, state, spin and drag fitted by Levenberg-Marquardt
    /// to the latest points (priors from the model file), integrated forward (`physics::fit`).
    Physics,
    /// The other methods run and the predicted flight is composed per look-ahead and axis group
    /// (horizontal, vertical) from the ones with the lowest errors there: the model's prior, from its
    /// training flights, optionally updated by this flight's scored forecasts (`auto`). The
    /// prediction's `method` names the one with the most horizontal weight at the landing.
    Auto,
    /// Constant acceleration: a least-squares quadratic in t per world axis over the latest points,
    /// extrapolated (`parabola`). Fitted seed constants are zero; `heading` and `fit_rms` are set.
    Parabola,
}

impl Method {
    pub const fn as_str(self) -> &'static str {
        match self {
            Method::SeedMlp => "seed-mlp",
            Method::SeedFit => "seed-fit",
            Method::Physics => "physics",
            Method::Auto => "auto",
            Method::Parabola => "parabola",
        }
    }
}

/// Options of one prediction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictOptions {
    pub method: Method,
    /// Height of the landing plane, metres (world z).
    pub landing_z: f64,
    /// Time between predicted samples, seconds.
    pub step: f64,
    /// How far past the latest observed point to predict, seconds.
    pub horizon: f64,
    /// Gravity in world axes, m/s^2, for the methods that integrate the flight (physics, and the
    /// flight after the bounce): straight down unless the frame's z is not the vertical (a camera
    /// frame tilted against a level surface, [`crate::rebound::BounceSetup::run_options`]).
    pub gravity: [f64; 3],
}

impl Default for PredictOptions {
    fn default() -> Self {
        Self {
            method: Method::SeedMlp,
            landing_z: 0.0,
            step: 0.005,
            horizon: 2.0,
            gravity: [0.0, 0.0, -crate::units::G],
        }
    }
}

/// Outcome class of a prediction that did not fail.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PredictionStatus {
    #[default]
    Ok,
    /// Too few points to predict yet; no samples.
    WarmingUp,
    /// Error correction hit its iteration cap before its threshold; samples are given.
    NotConverged,
}

/// Where the predicted flight meets the landing plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landing {
    /// World frame, client clock; `point.z == landing_z`.
    pub point: Point,
    /// Seconds from the latest observed point.
    pub time_to_landing: f64,
    /// How uncertain the landing is, where the method can say (`physics`, and `auto` when its
    /// physics component ran): [`LandingUncertainty`].
    pub uncertainty: Option<LandingUncertainty>,
}

/// The spread of a predicted landing: the physics fit's posterior (its Gaussian priors and the
/// observed points' noise, Laplace approximation at the fitted state) carried to the landing through
/// the flight's sensitivities, times the model's calibrated `uncertainty_scale`, plus the spread of
/// an unmodelled acceleration (the model's `model_error_accel`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandingUncertainty {
    /// Covariance of the landing point's horizontal position, world axes, m^2: [xx, xy, yy].
    pub cov_xy: [f64; 3],
    /// Standard deviation of the time to landing, seconds.
    pub time_std: f64,
}

impl LandingUncertainty {
    /// The squared Mahalanobis distance of a horizontal offset (dx, dy) from the landing, in this
    /// covariance: below 1.386 for half of the landings and below 4.605 for 90 % of them when the
    /// covariance is right (chi-square, 2 degrees of freedom). `None` if the covariance is singular.
    pub fn mahalanobis2(&self, dx: f64, dy: f64) -> Option<f64> {
        let [a, b, c] = self.cov_xy;
        let det = a * c - b * b;
        (det > 0.0 && det.is_finite())
            .then(|| (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det)
    }
}

/// Constants of seed Eqs. (6), (9), (11) in the flight frame (x along the horizontal flight direction,
/// origin at the latest point, t = 0 at the latest point), SI units.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FittedConstants {
    pub c_x1: f64,
    pub c_x2: f64,
    pub c_x3: f64,
    pub c_y1: f64,
    pub c_y2: f64,
    pub c_y3: f64,
    pub c_y4: f64,
    pub c_z1: f64,
    pub c_z2: f64,
    pub c_z3: f64,
    pub c_z4: f64,
    /// Heading of the flight frame's x axis: radians from world +x towards world +y.
    pub heading: f64,
    pub correction_iterations: u32,
    /// RMS residual of the final fit over the observed points, metres.
    pub fit_rms: f64,
}

/// A prediction. Reused between updates: `samples` keeps its capacity so a streaming session does not
/// allocate per point.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Prediction {
    pub status: PredictionStatus,
    pub method: Method,
    pub points_used: usize,
    /// Future positions every `step` after the latest point, world frame, client clock.
    pub samples: Vec<Point>,
    pub landing: Option<Landing>,
    pub constants: FittedConstants,
}

/// Why a prediction could not be made. Never a panic, never NaN in the output.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PredictError {
    #[error("point {index} has a non-finite value (t={t}, x={x}, y={y}, z={z})")]
    NonFinite {
        index: usize,
        t: f64,
        x: f64,
        y: f64,
        z: f64,
    },
    #[error("time does not increase at point {index}: t={t} after t={previous}")]
    TimeNotIncreasing { index: usize, t: f64, previous: f64 },
    #[error("invalid option: {0}")]
    InvalidOptions(String),
    #[error("degenerate input: {0}")]
    Degenerate(String),
    #[error("fit did not converge: {0}")]
    NotConverged(String),
}
