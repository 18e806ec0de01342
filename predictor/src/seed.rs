//! The seed paper's method (seed Secs. 3-4) and the physics baseline, as one pure `predict` call.
//!
//! Pipeline of one update (`Method::SeedMlp`):
//! 1. validate the points and options;
//! 2. flight frame and cubic state over the latest 20 points ([`frame`]);
//! 3. MLP: 12 features -> (c_x3, c_y4, c_z4) in the flight frame;
//! 4. error correction (seed Sec. 4.2): fit on the first N-13 points, compare the extrapolation with the
//!    last 3, Newton on each MLP constant until the mean error is below [`correction_tol`];
//! 5. closed-form fits on all points with the corrected constants ([`fit`]);
//! 6. samples every `step` and the landing on z = landing_z.
//!
//! # Output parameterisation (why the MLP predicts constants relative to the latest point)
//! The MLP's targets are c_x3, c_y4, c_z4 of Eqs. (6), (9), (11) written in the flight frame with its
//! origin at the latest observed point and t = 0 at the latest observed time. Physics does not depend on
//! where or when a ball flies, so in that frame the constants depend only on the flight's state, not on
//! the court's coordinates or the camera clock: the same flight shifted anywhere gets the same targets,
//! which is what lets a few dozen flights train the MLP and what makes predictions translate with their
//! input. In world coordinates and absolute time the same constants are huge and ill-conditioned
//! (c_z4 absorbs c_z1 ln(t + c_z2) at large t: tens of metres that change with the clock).
//!
//! # Features
//! The 12 features are the cubic state at the latest point in the flight frame: position (the cubic's
//! offset from the latest observed point: ~0, it carries only the smoothing of the latest point, so the
//! trainer should floor its std), velocity, acceleration, jerk. All are invariant to translation in
//! space and time and to rotation about the vertical.
//!
//! # Trainer building blocks
//! [`state_features`] (the 12 features at an index), [`fit_flight`] (all nine constants of a whole
//! flight, expressed in the frame at an index: the MLP targets via [`mlp_targets`]), and
//! [`flight_rss_y`], [`flight_rss_z`], [`calibrate_ball_constants`] (pooled calibration of c_y2, c_z3).
pub mod fit;
pub mod frame;

use nalgebra::{DVector, Vector3};

use crate::model::{BallConstants, FEATURES, SeedModel, SeedNet, TARGETS};
use crate::{
    FittedConstants, Landing, Method, Point, PredictError, PredictOptions, Prediction,
    PredictionStatus,
};
use fit::{ExpFit, FitError, LogFit, LogProblem, fit_exp, fit_exp_fixed};
use frame::{FlightFrame, frame_at};

/// Fewer points than this: status WarmingUp, no samples. Six points give the cubic state (4 needed)
/// two degrees of freedom of slack and the three-parameter fits of SeedFit at least three.
pub const MIN_POINTS: usize = 6;
/// Error correction (seed Sec. 4.2) holds out the latest 13 points from its early fit...
pub const CORRECTION_HOLDOUT: usize = 13;
/// ...and compares the early fit's extrapolation with the latest 3.
pub const CORRECTION_CHECK: usize = 3;
/// The early fit needs at least this many points; with fewer observed points than
/// `CORRECTION_HOLDOUT + CORRECTION_MIN_FIT` the MLP constants are used uncorrected.
pub const CORRECTION_MIN_FIT: usize = 8;
/// Correction stops when the mean error over the check points is below a tolerance: the early fit's
/// RMS residual times [`CORRECTION_TOL_NOISE`] (the mean of the 3 check points scatters by about
/// 0.58 RMS by itself: matching it more closely chases noise), between [`CORRECTION_TOL_MIN`] and this,
/// metres. Measured by streaming held-out real recordings through `predict` exactly as a session does
/// (jugglebot session 8, shipped throw model, 20 throws; seed-mlp horizontal median/p90): a fixed
/// 1e-6 m gave 9.4/25.6 mm at 300 ms, 3.8/43.7 mm at 100 ms and 152 µs mean per update; this rule
/// gives 8.3/13.8 mm, 2.9/6.9 mm and 87 µs (Newton chasing the last micrometres of camera noise walked
/// into worse valleys of c_2). Table tennis fold 4 unchanged (14.4 vs 14.5 mm at 100 ms); the bench
/// flight's streaming update at 60 points 24 -> 19 µs (tolerance 0.5 RMS instead: 35 µs, same errors).
pub const CORRECTION_TOL: f64 = 1e-4;
/// Floor of the correction tolerance (noise-free input is corrected to this), metres.
pub const CORRECTION_TOL_MIN: f64 = 1e-6;
/// Correction tolerance as a fraction of the early fit's RMS residual.
pub const CORRECTION_TOL_NOISE: f64 = 1.0;

/// The correction tolerance for an early fit with residual sum of squares `rss` over `n` points.
fn correction_tol(rss: f64, n: usize) -> f64 {
    let rms = (rss / n.max(1) as f64).sqrt();
    if rms.is_finite() {
        (CORRECTION_TOL_NOISE * rms).clamp(CORRECTION_TOL_MIN, CORRECTION_TOL)
    } else {
        CORRECTION_TOL_MIN
    }
}
/// Newton iterations per axis before the status becomes NotConverged.
pub const CORRECTION_MAX_ITER: u32 = 8;
/// Coordinates beyond this magnitude (metres) are rejected as degenerate (no court is that large, and
/// f64 would lose the millimetres).
pub const MAX_COORDINATE: f64 = 1e9;
/// Most samples one prediction may produce (horizon / step).
pub const MAX_SAMPLES: usize = 100_000;
/// Landing search: at most this far between scanned times, seconds (finer than `step` if step is big).
const LANDING_SCAN: f64 = 0.01;
/// The closed-form fits use at most the latest this many points (all of them below): the closed forms
/// are approximations, so the recent flight predicts the rest better, and the window bounds the cost of
/// one update on long streams (a 2 s throw at 300 Hz has 600 points). Measured by streaming held-out
/// real throws through `predict` as a session does (jugglebot session 8, 300 Hz, shipped throw model;
/// horizontal median/p90 at 400/200/100/50 ms): seed-mlp with 150 points 14.2/25.7, 6.5/11.6, 2.9/6.9,
/// 1.9/3.7 mm, with 75 points 10.0/15.9, 4.9/8.8, 3.0/5.3, 1.6/4.0 mm (100 points: 50 ms p90 6.4 mm);
/// seed-fit 150: 13.7/20.4, 6.1/8.4, 3.9/5.6, 2.8/4.2 mm, 75: 8.8/16.1, 4.4/6.6, 2.7/4.1, 1.5/2.6 mm.
/// Table-tennis flights (125 Hz) are shorter than the window. Point-evaluations per update over the
/// bench flight (200 points at 220 Hz) 1263 -> 834.
pub const FIT_WINDOW: usize = 75;
/// Streaming: a warm-started fit is re-checked against a cold search every this many points.
pub const RECHECK_EVERY: usize = 8;

/// What one update can reuse from the previous update of the same trajectory (warm start):
/// the previous optima of c_x2 and c_z2, the correction offsets, the flight heading, the time origin,
/// and scratch buffers (so a streaming session does not allocate per point).
#[derive(Debug, Clone, Default)]
pub struct WarmStart {
    valid: bool,
    last_t: f64,
    last_n: usize,
    heading: Option<f64>,
    /// Optima of b (= c_x2, c_z2), relative to the time origin `last_t`.
    b_x: Option<f64>,
    b_z: Option<f64>,
    b_x_check: Option<f64>,
    b_z_check: Option<f64>,
    b_x_free: Option<f64>,
    b_z_free: Option<f64>,
    /// Previous corrected constants (c_x3, c_y4, c_z4) in their frame, that frame's origin, and the
    /// previous early fit's c_y3: moved to the next frame they start the next correction (the corrected
    /// constants depend on the data, not on the MLP, so the previous ones are the better start).
    corrected: Option<Corrected>,
    /// The physics method's previous solution (drag + Magnus fit).
    physics: crate::physics::fit::PhysicsWarm,
    /// The auto method's forecast scores, and one prediction buffer per method it runs.
    auto: crate::auto::AutoState,
    auto_out: [Prediction; crate::auto::METHODS],
    /// Which of `auto_out` the latest auto update produced (all false before one, after a reset,
    /// and while an update runs).
    auto_ok: [bool; crate::auto::METHODS],
    scratch: Scratch,
    /// The flight is one after a bounce seen on the surface (its caller says so,
    /// [`WarmStart::set_after_bounce`]): the physics fit takes the model's Magnus prior for it.
    /// Kept through [`WarmStart::reset`].
    after_bounce: bool,
}

#[derive(Debug, Clone, Copy)]
struct Corrected {
    c: [f64; 3],
    c_y3: f64,
    origin: Point,
}

impl Corrected {
    /// The same curves' constants in `frame` (rotation between the two frames neglected: this is only
    /// a start for Newton). With `(t0, x0, y0, z0)` the old origin in the new frame:
    /// c_x3' = c_x3 + x0, c_y4' = c_y4 - c_y3 t0 + y0, c_z4' = c_z4 + z0 - c_z3 t0.
    fn moved_to(&self, frame: &FlightFrame, c_z3: f64) -> [f64; 3] {
        let [t0, x0, y0, z0] = frame.to_frame(&self.origin);
        [
            self.c[0] + x0,
            self.c[1] - self.c_y3 * t0 + y0,
            self.c[2] + z0 - c_z3 * t0,
        ]
    }
}

#[derive(Debug, Clone, Default)]
struct Scratch {
    t: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
    /// z - c_z3 t: Eq. (11) with its known linear term moved to the data side.
    zc: Vec<f64>,
    /// exp(c_y2 t) - 1 at every t (the Eq. (9) fits of one update share it).
    em1: Vec<f64>,
    input: Option<DVector<f64>>,
    acts: Vec<DVector<f64>>,
}

impl WarmStart {
    /// Forgets everything but the buffers (a new trajectory).
    pub fn reset(&mut self) {
        let scratch = std::mem::take(&mut self.scratch);
        let auto_out = std::mem::take(&mut self.auto_out);
        *self = WarmStart {
            scratch,
            auto_out,
            after_bounce: self.after_bounce,
            ..WarmStart::default()
        };
    }

    /// Says whether the points this warm start predicts are of a flight after a bounce seen on the
    /// surface (the physics fit then takes the model's `magnus_prior_std_after_bounce`). A change
    /// starts the fits afresh.
    pub fn set_after_bounce(&mut self, after_bounce: bool) {
        if self.after_bounce != after_bounce {
            self.reset();
            self.after_bounce = after_bounce;
        }
    }

    /// Previous heading of the flight frame, if any (radians).
    pub fn heading(&self) -> Option<f64> {
        self.heading
    }

    /// The physics fit of the latest update (world axes), when the method that ran has one (physics,
    /// auto) and it succeeded; `None` otherwise. Its `t` is the latest point's time of that fit.
    pub fn physics_flight(&self) -> Option<crate::bounce_predict::SpinState> {
        self.physics.world_state()
    }

    /// The spread of a landing at client time `landing_t` on a plane of world normal `normal`, from
    /// this update's physics fit ([`crate::physics::fit::PhysicsWarm::landing_uncertainty`], scaled
    /// by the model's `uncertainty_scale`, plus its `model_error_accel` term; the time's spread
    /// then [`crate::model::TimeSpread`]): when the update `ran`
    /// physics, or auto with its physics component succeeding, whichever method answers auto's
    /// landing. Where another method answers it, that method is the more accurate one there (the
    /// `[auto]` priors), so the physics fit's spread errs on the wide side: on table-tennis fold 4
    /// at 100 and 50 ms, 100 % and 97 % of auto's landings fell inside the stated 90 % ellipse. `None` otherwise: the other methods
    /// state no spread.
    pub fn landing_uncertainty(
        &self,
        model: &SeedModel,
        ran: crate::Method,
        landing_t: f64,
        normal: &Vector3<f64>,
    ) -> Option<crate::LandingUncertainty> {
        if !self.physics_ran(ran) {
            return None;
        }
        self.physics.landing_uncertainty(
            &crate::physics::fit::PhysicsParams::for_flight(model, self.after_bounce),
            landing_t,
            normal,
            model.physics.uncertainty_scale_for(self.after_bounce),
            model.physics.model_error_accel,
            model.physics.time_spread_for(self.after_bounce),
        )
    }

    /// How the model states the time's spread for this trajectory's fits (before or after a
    /// bounce seen on the surface).
    pub fn time_spread(&self, model: &SeedModel) -> crate::model::TimeSpread {
        model.physics.time_spread_for(self.after_bounce)
    }

    /// The posterior covariance of this update's physics fit's state (position, velocity, Magnus
    /// vector; world axes) at client time `t`
    /// ([`crate::physics::fit::PhysicsWarm::state_covariance`], scaled by the model's
    /// `uncertainty_scale`, plus its `model_error_accel` term), under the same conditions as
    /// [`WarmStart::landing_uncertainty`].
    pub fn state_covariance(
        &self,
        model: &SeedModel,
        ran: crate::Method,
        t: f64,
    ) -> Option<nalgebra::SMatrix<f64, 9, 9>> {
        if !self.physics_ran(ran) {
            return None;
        }
        self.physics.state_covariance(
            &crate::physics::fit::PhysicsParams::for_flight(model, self.after_bounce),
            t,
            model.physics.uncertainty_scale_for(self.after_bounce),
            model.physics.model_error_accel,
        )
    }

    /// Whether an update that `ran` this method holds a physics fit of its own: physics, or auto
    /// with its physics component succeeding.
    fn physics_ran(&self, ran: crate::Method) -> bool {
        match ran {
            crate::Method::Physics => self.physics.is_valid(),
            crate::Method::Auto => self.auto_physics().is_some(),
            _ => false,
        }
    }

    /// The physics method's own prediction within the latest auto update, when auto ran it and it
    /// succeeded; `None` otherwise. Its samples need not reach the surface.
    pub fn auto_physics(&self) -> Option<&Prediction> {
        self.auto_component(crate::Method::Physics)
    }

    /// `method`'s own prediction within the latest auto update, when auto ran it and it succeeded;
    /// `None` otherwise (and for a method auto does not run).
    pub fn auto_component(&self, method: crate::Method) -> Option<&Prediction> {
        let m = crate::auto::AUTO_METHODS
            .iter()
            .position(|&m| m == method)?;
        self.auto_ok[m].then(|| &self.auto_out[m])
    }

    /// Moves every stored optimum to a time origin `dt` seconds later: ln(t_old + b) with
    /// t_old = t_new + dt is ln(t_new + (b + dt)).
    fn shift(&mut self, dt: f64) {
        for b in [
            &mut self.b_x,
            &mut self.b_z,
            &mut self.b_x_check,
            &mut self.b_z_check,
            &mut self.b_x_free,
            &mut self.b_z_free,
        ] {
            *b = b.map(|v| v + dt);
        }
    }
}

/// The curves of one prediction in the flight frame.
#[derive(Debug, Clone, Copy)]
struct SeedCurves {
    x: fit::LogCurve,
    y: fit::ExpCurve,
    z: fit::LogCurve,
    c_z3: f64,
}

impl SeedCurves {
    #[inline]
    fn eval(&self, t: f64) -> [f64; 3] {
        [
            self.x.eval(t),
            self.y.eval(t),
            self.z.eval(t) + self.c_z3 * t,
        ]
    }
    #[inline]
    fn z(&self, t: f64) -> f64 {
        self.z.eval(t) + self.c_z3 * t
    }
}

fn fit_error(axis: &str, e: FitError) -> PredictError {
    match e {
        FitError::TooFewPoints(n) => {
            PredictError::Degenerate(format!("{axis} fit: too few points ({n})"))
        }
        FitError::NonFinite => {
            PredictError::NotConverged(format!("{axis} fit has no finite solution"))
        }
    }
}

fn validate_options(opts: &PredictOptions) -> Result<(), PredictError> {
    if !(opts.step.is_finite() && opts.step > 0.0) {
        return Err(PredictError::InvalidOptions(format!(
            "step must be finite and > 0 (got {})",
            opts.step
        )));
    }
    if !(opts.horizon.is_finite() && opts.horizon > 0.0) {
        return Err(PredictError::InvalidOptions(format!(
            "horizon must be finite and > 0 (got {})",
            opts.horizon
        )));
    }
    if !opts.landing_z.is_finite() {
        return Err(PredictError::InvalidOptions(format!(
            "landing_z must be finite (got {})",
            opts.landing_z
        )));
    }
    if opts.horizon / opts.step > MAX_SAMPLES as f64 {
        return Err(PredictError::InvalidOptions(format!(
            "horizon / step = {} exceeds {MAX_SAMPLES} samples",
            opts.horizon / opts.step
        )));
    }
    if !opts.landing_z.is_finite() || opts.landing_z.abs() > MAX_COORDINATE {
        return Err(PredictError::InvalidOptions(format!(
            "landing_z must be within ±{MAX_COORDINATE} m"
        )));
    }
    crate::physics::fit::validate_gravity(&opts.gravity)?;
    Ok(())
}

/// Checks finiteness, strictly increasing time and coordinate range.
pub fn validate_points(points: &[Point]) -> Result<(), PredictError> {
    let mut previous: Option<f64> = None;
    for (index, p) in points.iter().enumerate() {
        if !(p.t.is_finite() && p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return Err(PredictError::NonFinite {
                index,
                t: p.t,
                x: p.x,
                y: p.y,
                z: p.z,
            });
        }
        if let Some(prev) = previous
            && p.t <= prev
        {
            return Err(PredictError::TimeNotIncreasing {
                index,
                t: p.t,
                previous: prev,
            });
        }
        if p.x.abs() > MAX_COORDINATE || p.y.abs() > MAX_COORDINATE || p.z.abs() > MAX_COORDINATE {
            return Err(PredictError::Degenerate(format!(
                "point {index} lies beyond ±{MAX_COORDINATE} m ({}, {}, {})",
                p.x, p.y, p.z
            )));
        }
        previous = Some(p.t);
    }
    Ok(())
}

/// Fills the scratch with the points in `frame` (`zc = z - c_z3 t`). Reuses capacity.
fn load_frame(s: &mut Scratch, points: &[Point], frame: &FlightFrame, c_z3: f64) {
    s.t.clear();
    s.x.clear();
    s.y.clear();
    s.zc.clear();
    for p in points {
        let [t, x, y, z] = frame.to_frame(p);
        s.t.push(t);
        s.x.push(x);
        s.y.push(y);
        s.zc.push(z - c_z3 * t);
    }
}

/// Why `seed` cannot run on a model without the seed network.
fn no_seed_net(model: &SeedModel) -> PredictError {
    PredictError::InvalidOptions(model.no_seed_network())
}

/// MLP inference with preallocated activations: normalised features in, raw constants out.
fn mlp_constants(net: &SeedNet, features: &[f64; FEATURES], s: &mut Scratch) -> [f64; TARGETS] {
    let mlp = &net.mlp;
    let input = s.input.get_or_insert_with(|| DVector::zeros(FEATURES));
    if input.len() != FEATURES {
        *input = DVector::zeros(FEATURES);
    }
    for i in 0..FEATURES {
        input[i] = (features[i] - net.feature_norm.mean[i]) / net.feature_norm.std[i];
    }
    if s.acts.len() != mlp.weights.len()
        || s.acts
            .iter()
            .zip(&mlp.weights)
            .any(|(a, w)| a.len() != w.nrows())
    {
        s.acts = mlp
            .weights
            .iter()
            .map(|w| DVector::zeros(w.nrows()))
            .collect();
    }
    let layers = mlp.weights.len();
    for l in 0..layers {
        let (done, rest) = s.acts.split_at_mut(l);
        let prev = if l == 0 { &*input } else { &done[l - 1] };
        let out = &mut rest[0];
        out.copy_from(&mlp.biases[l]);
        out.gemv(1.0, &mlp.weights[l], prev, 1.0);
        if l + 1 < layers {
            out.apply(|v| *v = v.max(0.0));
        }
    }
    let mut c = [0.0; TARGETS];
    if let Some(last) = s.acts.last() {
        for k in 0..TARGETS {
            c[k] = last[k] * net.target_norm.std[k] + net.target_norm.mean[k];
        }
    }
    c
}

/// Error correction of one log axis (Eq. (6) or (11)): Newton on `c` so that the fit on `t[..nf]`
/// extrapolates to the mean of the last `CORRECTION_CHECK` points. Returns (c, iterations, converged).
///
/// Two rules bound the work without changing what the correction finds on real flights:
/// * Only the first iteration may fall back to a cold search of `b` when the warm start does not
///   converge. A later iteration whose warm fit does not converge ends the correction with the best
///   `c` so far (as the iteration cap does): it means the Newton step left the valley the correction
///   was in (typically a jump of `c` by the step clamp into the linear-motion limit of `b`, where the
///   extrapolation no longer depends on `c`), and a cold search there costs a whole grid scan for a
///   `c` that is not kept. Measured by streaming the loopback bench's 64 simulated table-tennis
///   flights (7,988 updates, `predict` exactly as a session does): point-evaluations per update 3,389
///   -> 2,400, cold searches per update 0.41 -> 0.30, p99 of one update ~380 -> ~155 µs. Through the
///   server (`balltraj replay --method seed`) on the training flights of both shipped models
///   (`/work/heldout/tt_train`, `/work/heldout/throw_train`) every horizontal median and p90 at
///   400/300/200/100/50 ms is unchanged to 0.1 mm (3D medians of the throws 14.5 -> 14.3 mm at 400 ms,
///   2.6 -> 2.4 mm at 100 ms).
/// * An iteration that starts from exactly the state (c, warm b) of an earlier one would repeat the
///   iterations since then (the loop is deterministic): the rest of the loop is not run, and `warm_b`
///   is left where the full loop would have left it. Exact: the same result bit for bit; 4.5 % of
///   the point-evaluations on the bench flights.
fn correct_log(
    t: &[f64],
    y: &[f64],
    nf: usize,
    c0: f64,
    warm_b: &mut Option<f64>,
) -> Result<(f64, u32, bool), FitError> {
    correct_log_loop(t, y, nf, c0, warm_b, true).map(|(c, iter, ok, _)| (c, iter, ok))
}

/// [`correct_log`]; `shortcut` false runs a detected cycle to the cap (the tests compare the two).
/// The fourth value says whether a cycle was cut short.
fn correct_log_loop(
    t: &[f64],
    y: &[f64],
    nf: usize,
    c0: f64,
    warm_b: &mut Option<f64>,
    shortcut: bool,
) -> Result<(f64, u32, bool, bool), FitError> {
    const ITERS: usize = CORRECTION_MAX_ITER as usize + 1;
    let n = t.len();
    let check = n - CORRECTION_CHECK..n;
    let mut c = c0;
    let mut best = (f64::INFINITY, c0);
    // Each iteration's starting state (c, warm b; bit patterns) and the b it ended with.
    let state = |c: f64, w: Option<f64>| (c.to_bits(), w.map_or(u64::MAX, f64::to_bits));
    let mut started = [(0u64, 0u64); ITERS];
    let mut ended = [0.0f64; ITERS];
    for iter in 0..=CORRECTION_MAX_ITER {
        let i = iter as usize;
        let now = state(c, *warm_b);
        // Iteration 0 is not compared: it alone may fall back to a cold search, so a later iteration
        // from its state need not repeat it (a cycle through it is caught one period later).
        if let Some(j) = (1..i).find(|&j| shortcut && started[j] == now) {
            // Iterations i, i+1, ... repeat j, j+1, ... with period i - j, without converging (they
            // did not the first time): the loop would end at the cap, in the state of iteration
            // `last`; `best` has already seen every state of the cycle.
            let last = j + (ITERS - 1 - j) % (i - j);
            *warm_b = Some(ended[last]);
            return Ok((best.1, CORRECTION_MAX_ITER, false, true));
        }
        started[i] = now;
        let problem = LogProblem {
            t: &t[..nf],
            y: &y[..nf],
            fixed_c: Some(c),
        };
        let f: LogFit = match problem.solve_warm(*warm_b, iter == 0)? {
            Some(f) => f,
            // Left the valley: keep the best c so far (see above).
            None => break,
        };
        *warm_b = Some(f.curve.b);
        ended[i] = f.curve.b;
        let k = CORRECTION_CHECK as f64;
        let err = check
            .clone()
            .map(|i| f.curve.eval(t[i]) - y[i])
            .sum::<f64>()
            / k;
        if err.abs() < best.0 {
            best = (err.abs(), c);
        }
        if err.abs() < correction_tol(f.rss, nf) {
            return Ok((c, iter, true, false));
        }
        if iter == CORRECTION_MAX_ITER {
            break;
        }
        let slope = check.clone().map(|i| f.dpred_dc(t[i])).sum::<f64>() / k;
        if !(slope.is_finite() && slope.abs() > 1e-9) {
            break;
        }
        let step = (-err / slope).clamp(-(1.0 + c.abs()), 1.0 + c.abs());
        c += step;
    }
    Ok((best.1, CORRECTION_MAX_ITER, false, false))
}

/// Error correction of Eq. (9): the early fit is linear in c_y4, so one Newton step is exact up to
/// rounding; iterate like the log axes for symmetry.
fn correct_exp(
    t: &[f64],
    em1: &[f64],
    y: &[f64],
    nf: usize,
    c_y2: f64,
    c0: f64,
) -> Result<(f64, f64, u32, bool), FitError> {
    let n = t.len();
    let check = n - CORRECTION_CHECK..n;
    let mut c = c0;
    for iter in 0..=CORRECTION_MAX_ITER {
        let f: ExpFit = fit_exp_fixed(&t[..nf], &em1[..nf], &y[..nf], c_y2, c)?;
        let k = CORRECTION_CHECK as f64;
        let err = check
            .clone()
            .map(|i| f.curve.eval(t[i]) - y[i])
            .sum::<f64>()
            / k;
        if err.abs() < correction_tol(f.rss, nf) {
            return Ok((c, f.curve.c_y3, iter, true));
        }
        let slope = check.clone().map(|i| f.dpred_dc(t[i])).sum::<f64>() / k;
        if iter == CORRECTION_MAX_ITER || !(slope.is_finite() && slope.abs() > 1e-9) {
            return Ok((c, f.curve.c_y3, iter, false));
        }
        c -= err / slope;
    }
    Ok((c, 0.0, CORRECTION_MAX_ITER, false))
}

/// Predicts the flight from `points` (one trajectory, increasing t, world frame) with `model`.
/// Writes into `out` (reusing its buffers). `warm` carries state between updates of one trajectory;
/// pass a fresh `WarmStart::default()` for a cold prediction. Fewer than [`MIN_POINTS`] valid points
/// give `Ok` with status `WarmingUp` and no samples. Never panics, never writes NaN.
pub fn predict(
    model: &SeedModel,
    points: &[Point],
    opts: &PredictOptions,
    warm: &mut WarmStart,
    out: &mut Prediction,
) -> Result<(), PredictError> {
    out.status = PredictionStatus::Ok;
    out.method = opts.method;
    out.points_used = points.len();
    out.samples.clear();
    out.landing = None;
    out.constants = FittedConstants::default();
    validate_options(opts)?;
    if !model.serves(opts.method) {
        return Err(no_seed_net(model));
    }
    validate_points(points)?;
    let n = points.len();
    if n < MIN_POINTS {
        out.status = PredictionStatus::WarmingUp;
        return Ok(());
    }
    let last = points[n - 1];
    let extent = points
        .iter()
        .map(|p| {
            (p.x - last.x)
                .abs()
                .max((p.y - last.y).abs())
                .max((p.z - last.z).abs())
        })
        .fold(0.0, f64::max);
    if extent <= 1e-9 {
        return Err(PredictError::Degenerate(
            "the points do not move (all at one position)".into(),
        ));
    }
    // Warm start only continues the same trajectory forwards.
    if warm.valid && (last.t <= warm.last_t || n < warm.last_n) {
        warm.reset();
    }
    if warm.valid {
        warm.shift(last.t - warm.last_t);
    }
    let result = match opts.method {
        Method::SeedMlp | Method::SeedFit => predict_seed(model, points, opts, warm, out),
        Method::Physics => crate::physics::fit::predict_physics_lm(
            &crate::physics::fit::PhysicsParams::for_flight(model, warm.after_bounce),
            points,
            opts,
            &mut warm.physics,
            out,
        ),
        Method::Auto => predict_auto(model, points, opts, warm, out),
        Method::Parabola => {
            crate::parabola::predict_parabola(&crate::parabola::DEFAULT, points, opts, out)
        }
    };
    match result {
        Ok(()) => {
            let finite =
                out.samples.iter().all(|p| {
                    p.t.is_finite() && p.x.is_finite() && p.y.is_finite() && p.z.is_finite()
                }) && out.landing.is_none_or(|l| {
                    l.point.x.is_finite() && l.point.y.is_finite() && l.time_to_landing.is_finite()
                });
            if !finite {
                out.samples.clear();
                out.landing = None;
                warm.reset();
                return Err(PredictError::NotConverged(
                    "the predicted flight is not finite".into(),
                ));
            }
            warm.valid = true;
            warm.last_t = last.t;
            warm.last_n = n;
            if let Some(l) = out.landing.as_mut() {
                l.uncertainty =
                    warm.landing_uncertainty(model, opts.method, l.point.t, &Vector3::z());
            }
            Ok(())
        }
        Err(e) => {
            out.samples.clear();
            out.landing = None;
            warm.reset();
            Err(e)
        }
    }
}

/// The auto method (see [`crate::auto`]): every method of [`crate::auto::AUTO_METHODS`] predicts
/// into its own buffer of the warm start; their forecasts are recorded and scored as the flight goes
/// on, and the answer is composed from them by look-ahead. Fails only if every method fails (with the
/// physics error).
fn predict_auto(
    model: &SeedModel,
    points: &[Point],
    opts: &PredictOptions,
    warm: &mut WarmStart,
    out: &mut Prediction,
) -> Result<(), PredictError> {
    use crate::auto::{AUTO_METHODS, LOOKAHEAD_S, METHODS, position_at};
    let c = &model.auto;
    let n = points.len();
    let last = points[n - 1];
    // With no weight on this flight's own forecasts (ewma_weight 0) the prior alone decides: nothing to
    // score, and a method without weight at any look-ahead need not run (unless one that has weight
    // fails).
    let adaptive = c.ewma_weight > 0.0;
    if adaptive {
        warm.auto.observe(c, points);
    }
    // A model without the seed network leaves seed out.
    let available = AUTO_METHODS.map(|m| model.serves(m));
    let mut needed = available;
    if !adaptive {
        let w = warm.auto.weights(c, available);
        for (m, need) in needed.iter_mut().enumerate() {
            *need = available[m] && w.iter().flatten().any(|wk| wk[m] > 0.0);
        }
    }
    // The methods' predictions go into the warm start's buffers (taken out and put back, so their
    // capacity is kept between updates).
    warm.auto_ok = [false; METHODS];
    let mut preds = std::mem::take(&mut warm.auto_out);
    let mut ok = [false; METHODS];
    let mut ran = [false; METHODS];
    let mut physics_error = None;
    // First pass: the needed methods; second pass: the others, only if a needed one failed.
    for pass in 0..2 {
        if pass == 1 && (0..METHODS).all(|m| !needed[m] || ok[m]) {
            break;
        }
        for (m, &method) in AUTO_METHODS.iter().enumerate() {
            if ran[m] || !available[m] || (pass == 0 && !needed[m]) {
                continue;
            }
            ran[m] = true;
            let p = &mut preds[m];
            p.status = PredictionStatus::Ok;
            p.points_used = n;
            p.samples.clear();
            p.landing = None;
            p.constants = FittedConstants::default();
            let o = PredictOptions { method, ..*opts };
            let result = match method {
                Method::SeedMlp | Method::SeedFit => predict_seed(model, points, &o, warm, p),
                Method::Physics => crate::physics::fit::predict_physics_lm(
                    &crate::physics::fit::PhysicsParams::for_flight(model, warm.after_bounce),
                    points,
                    &o,
                    &mut warm.physics,
                    p,
                ),
                Method::Parabola => {
                    crate::parabola::predict_parabola(&crate::parabola::DEFAULT, points, &o, p)
                }
                Method::Auto => Ok(()), // not in AUTO_METHODS
            };
            p.method = method;
            ok[m] =
                result.is_ok() && p.status != PredictionStatus::WarmingUp && !p.samples.is_empty();
            if let Err(e) = result
                && (method == Method::Physics || physics_error.is_none())
            {
                physics_error = Some(e);
            }
        }
    }
    if adaptive && warm.auto.wants_record(last.t) {
        warm.auto.record(last.t, |m, k| {
            if ok[m] {
                position_at(&preds[m].samples, last.t, opts.step, LOOKAHEAD_S[k])
            } else {
                None
            }
        });
    }
    let w = warm.auto.weights(c, ok);
    let result = if !ok.iter().any(|&v| v) {
        match physics_error {
            Some(e) => Err(e),
            None => {
                // No method failed, none has samples yet (warming up or landed at once): answer the
                // first one that ran as it is.
                let first = (0..METHODS).find(|&m| ran[m]).unwrap_or(0);
                copy_prediction(&preds[first], out);
                Ok(())
            }
        }
    } else if let Some(m) = (0..METHODS).find(|&m| w.iter().flatten().all(|wk| wk[m] == 1.0)) {
        copy_prediction(&preds[m], out);
        Ok(())
    } else {
        crate::auto::compose(&preds, &w, c.transition_s, &last, opts, out);
        Ok(())
    };
    warm.auto_out = preds;
    warm.auto_ok = ok;
    result
}

/// `out = from`, reusing `out.samples`' capacity.
fn copy_prediction(from: &Prediction, out: &mut Prediction) {
    out.status = from.status;
    out.method = from.method;
    out.points_used = from.points_used;
    out.samples.clear();
    out.samples.extend_from_slice(&from.samples);
    out.landing = from.landing;
    out.constants = from.constants;
}

fn predict_seed(
    model: &SeedModel,
    points: &[Point],
    opts: &PredictOptions,
    warm: &mut WarmStart,
    out: &mut Prediction,
) -> Result<(), PredictError> {
    let n = points.len();
    let bc = model.constants;
    let (frame, state) = frame_at(points, n - 1, warm.heading.unwrap_or(0.0))?;
    warm.heading = Some(frame.heading);
    let fitted = &points[n.saturating_sub(FIT_WINDOW)..];
    load_frame(&mut warm.scratch, fitted, &frame, bc.c_z3);
    if opts.method == Method::SeedMlp {
        let s = &mut warm.scratch;
        s.em1.clear();
        s.em1.extend(s.t.iter().map(|&t| (bc.c_y2 * t).exp_m1()));
    }
    let mut status = PredictionStatus::Ok;
    let mut iterations = 0;
    // Every RECHECK_EVERY points a warm fit is compared with a cold search (a warm start can follow a
    // valley of the objective that stopped being the deepest).
    let recheck = n.is_multiple_of(RECHECK_EVERY);
    let (xf, yf, zf) = match opts.method {
        Method::SeedFit => {
            let s = &warm.scratch;
            let xf = LogProblem {
                t: &s.t,
                y: &s.x,
                fixed_c: None,
            }
            .solve_checked(warm.b_x_free, recheck)
            .map_err(|e| fit_error("x", e))?;
            let yf = fit_exp(&s.t, &s.y, bc.c_y2, None).map_err(|e| fit_error("y", e))?;
            let zf = LogProblem {
                t: &s.t,
                y: &s.zc,
                fixed_c: None,
            }
            .solve_checked(warm.b_z_free, recheck)
            .map_err(|e| fit_error("z", e))?;
            warm.b_x_free = Some(xf.curve.b);
            warm.b_z_free = Some(zf.curve.b);
            if !(xf.converged && zf.converged) {
                status = PredictionStatus::NotConverged;
            }
            (xf, yf, zf)
        }
        _ => {
            let Some(net) = &model.net else {
                return Err(no_seed_net(model));
            };
            let mut c = mlp_constants(net, &state.features(), &mut warm.scratch);
            let s = &warm.scratch;
            let m = fitted.len();
            if m >= CORRECTION_HOLDOUT + CORRECTION_MIN_FIT {
                let nf = m - CORRECTION_HOLDOUT;
                // Start from the previous update's corrected constants (warm start), else the MLP's.
                let mut c0 = warm.corrected.map_or(c, |p| p.moved_to(&frame, bc.c_z3));
                for (v, mlp) in c0.iter_mut().zip(c) {
                    if !v.is_finite() {
                        *v = mlp;
                    }
                }
                let (cx, ix, okx) = correct_log(&s.t, &s.x, nf, c0[0], &mut warm.b_x_check)
                    .map_err(|e| fit_error("x correction", e))?;
                let (cy, c_y3, iy, oky) = correct_exp(&s.t, &s.em1, &s.y, nf, bc.c_y2, c0[1])
                    .map_err(|e| fit_error("y correction", e))?;
                let (cz, iz, okz) = correct_log(&s.t, &s.zc, nf, c0[2], &mut warm.b_z_check)
                    .map_err(|e| fit_error("z correction", e))?;
                warm.corrected = Some(Corrected {
                    c: [cx, cy, cz],
                    c_y3,
                    origin: frame.origin,
                });
                c = [cx, cy, cz];
                iterations = ix + iy + iz;
                if !(okx && oky && okz) {
                    status = PredictionStatus::NotConverged;
                }
            }
            let xf = LogProblem {
                t: &s.t,
                y: &s.x,
                fixed_c: Some(c[0]),
            }
            .solve_checked(warm.b_x.or(warm.b_x_check), recheck)
            .map_err(|e| fit_error("x", e))?;
            let yf =
                fit_exp_fixed(&s.t, &s.em1, &s.y, bc.c_y2, c[1]).map_err(|e| fit_error("y", e))?;
            let zf = LogProblem {
                t: &s.t,
                y: &s.zc,
                fixed_c: Some(c[2]),
            }
            .solve_checked(warm.b_z.or(warm.b_z_check), recheck)
            .map_err(|e| fit_error("z", e))?;
            warm.b_x = Some(xf.curve.b);
            warm.b_z = Some(zf.curve.b);
            (xf, yf, zf)
        }
    };
    let curves = SeedCurves {
        x: xf.curve,
        y: yf.curve,
        z: zf.curve,
        c_z3: bc.c_z3,
    };
    out.status = status;
    out.constants = FittedConstants {
        c_x1: xf.curve.a,
        c_x2: xf.curve.b,
        c_x3: xf.curve.c(),
        c_y1: yf.curve.c_y1,
        c_y2: yf.curve.c_y2,
        c_y3: yf.curve.c_y3,
        c_y4: yf.curve.c_y4,
        c_z1: zf.curve.a,
        c_z2: zf.curve.b,
        c_z3: bc.c_z3,
        c_z4: zf.curve.c(),
        heading: frame.heading,
        correction_iterations: iterations,
        fit_rms: ((xf.rss + yf.rss + zf.rss) / fitted.len() as f64).sqrt(),
    };
    sample_closed_form(&curves, &frame, opts, out);
    Ok(())
}

/// The curves at t = k h, k = 1, 2, ..., by recurrences instead of three transcendentals per sample:
/// `ln(1 + t/b)` grows by `ln(1 + h/(b + t)) = 2 atanh(h / (2 (b + t) + h))` (an odd series of four
/// terms, exact to rounding while the argument is below 0.02; `ln_1p` otherwise), and
/// `exp(c t) - 1` by `m' = m exp(c h) + (exp(c h) - 1)`. Each step adds a rounding of ~1e-16 relative,
/// so a 2 s horizon at 5 ms (400 steps) stays within ~1e-13 m of the direct evaluation.
struct Stepper<'a> {
    curves: &'a SeedCurves,
    h: f64,
    k: f64,
    lx: f64,
    lz: f64,
    em1: f64,
    r: f64,
    rm1: f64,
}

impl<'a> Stepper<'a> {
    fn new(curves: &'a SeedCurves, h: f64) -> Self {
        let rm1 = (curves.y.c_y2 * h).exp_m1();
        Self {
            curves,
            h,
            k: 0.0,
            lx: 0.0,
            lz: 0.0,
            em1: 0.0,
            r: rm1 + 1.0,
            rm1,
        }
    }

    /// ln(1 + (t + h)/b) - ln(1 + t/b).
    #[inline]
    fn log_step(b: f64, t: f64, h: f64) -> f64 {
        let z = h / (2.0 * (b + t) + h);
        if z.abs() < 0.02 {
            let z2 = z * z;
            2.0 * z * (1.0 + z2 * (1.0 / 3.0 + z2 * (0.2 + z2 * (1.0 / 7.0 + z2 / 9.0))))
        } else {
            (h / (b + t)).ln_1p()
        }
    }

    /// Advances to the next sample time; returns (t, x, y, z) in the frame.
    #[inline]
    fn next(&mut self) -> [f64; 4] {
        let c = self.curves;
        let t_prev = self.k * self.h;
        self.k += 1.0;
        let t = self.k * self.h;
        self.lx += Self::log_step(c.x.b, t_prev, self.h);
        self.lz += Self::log_step(c.z.b, t_prev, self.h);
        self.em1 = self.em1 * self.r + self.rm1;
        [
            t,
            c.x.y0 + c.x.a * self.lx,
            c.y.y0 + c.y.c_y1 * self.em1 + c.y.c_y3 * t,
            c.z.y0 + c.z.a * self.lz + c.c_z3 * t,
        ]
    }
}

/// First downward crossing of `h(t) = 0` in (t0, t1] with h(t0) > 0 >= h(t1): Illinois regula falsi.
/// Also the physics fit's landing search.
pub(crate) fn refine_crossing(h: impl Fn(f64) -> f64, mut t0: f64, mut t1: f64) -> f64 {
    let (mut h0, mut h1) = (h(t0), h(t1));
    let mut side = 0;
    for _ in 0..80 {
        if (t1 - t0).abs() <= 1e-12 * (1.0 + t1.abs()) {
            break;
        }
        let denom = h0 - h1;
        let mut tm = if denom.abs() > 0.0 {
            t0 + (t1 - t0) * h0 / denom
        } else {
            0.5 * (t0 + t1)
        };
        if !(tm > t0 && tm < t1) {
            tm = 0.5 * (t0 + t1);
        }
        let hm = h(tm);
        if hm == 0.0 {
            return tm;
        }
        if hm > 0.0 {
            t0 = tm;
            h0 = hm;
            if side == 1 {
                h1 *= 0.5;
            }
            side = 1;
        } else {
            t1 = tm;
            h1 = hm;
            if side == -1 {
                h0 *= 0.5;
            }
            side = -1;
        }
    }
    t1
}

/// Samples every `step` until the landing (inclusive) or the horizon, and the landing itself.
fn sample_closed_form(
    curves: &SeedCurves,
    frame: &FlightFrame,
    opts: &PredictOptions,
    out: &mut Prediction,
) {
    let zl = opts.landing_z - frame.origin.z;
    let h = |t: f64| curves.z(t) - zl;
    let mut landing_t = None;
    if opts.step <= LANDING_SCAN {
        // One pass: each sample's z also serves the landing scan.
        let mut prev_t = 0.0;
        let mut prev_h = h(0.0);
        let mut stepper = Stepper::new(curves, opts.step);
        loop {
            let [t, x, y, z] = stepper.next();
            if t > opts.horizon * (1.0 + 1e-12) {
                break;
            }
            if prev_h > 0.0 && z - zl <= 0.0 {
                landing_t = Some(refine_crossing(h, prev_t, t));
                break;
            }
            out.samples.push(frame.to_world(t, x, y, z));
            prev_t = t;
            prev_h = z - zl;
        }
        if landing_t.is_none() && prev_t < opts.horizon && prev_h > 0.0 && h(opts.horizon) <= 0.0 {
            landing_t = Some(refine_crossing(h, prev_t, opts.horizon));
        }
    } else {
        // Big steps: scan at most LANDING_SCAN apart so a short hop is not missed.
        let sub = (opts.step / LANDING_SCAN).ceil().max(1.0);
        let dt = opts.step / sub;
        let mut prev_t = 0.0;
        let mut prev_h = h(0.0);
        let mut j = 1.0;
        loop {
            let t = (j * dt).min(opts.horizon);
            let ht = h(t);
            if prev_h > 0.0 && ht <= 0.0 {
                landing_t = Some(refine_crossing(h, prev_t, t));
                break;
            }
            if t >= opts.horizon || !ht.is_finite() {
                break;
            }
            prev_t = t;
            prev_h = ht;
            j += 1.0;
        }
        let mut stepper = Stepper::new(curves, opts.step);
        loop {
            let [t, x, y, z] = stepper.next();
            if landing_t.is_some_and(|tl| t >= tl) || t > opts.horizon * (1.0 + 1e-12) {
                break;
            }
            out.samples.push(frame.to_world(t, x, y, z));
        }
    }
    if let Some(tl) = landing_t {
        let [x, y, _] = curves.eval(tl);
        let mut p = frame.to_world(tl, x, y, zl);
        p.z = opts.landing_z;
        out.samples.push(p);
        out.landing = Some(Landing {
            point: p,
            time_to_landing: tl,
            uncertainty: None,
        });
    }
}

// ---------------------------------------------------------------------------------------------------
// Trainer building blocks.

/// The 12 MLP features at `points[latest]` (cubic state over the latest 20 points up to `latest`, in the
/// flight frame there), exactly as `predict` computes them.
pub fn state_features(points: &[Point], latest: usize) -> Result<[f64; FEATURES], PredictError> {
    validate_points(points)?;
    Ok(frame_at(points, latest, 0.0)?.1.features())
}

/// The nine free constants of seed Eqs. (6), (9), (11) (c_y2 and c_z3 given) fitted to the whole flight
/// `points`, expressed in the flight frame at `points[latest]` (heading from the cubic state there,
/// origin and t = 0 at that point). `mlp_targets` of the result are the MLP's training targets for the
/// state at `latest`. `fit_rms` is the RMS 3-D residual over all points.
pub fn fit_flight(
    points: &[Point],
    latest: usize,
    constants: &BallConstants,
) -> Result<FittedConstants, PredictError> {
    validate_points(points)?;
    let (frame, _) = frame_at(points, latest, 0.0)?;
    let mut s = Scratch::default();
    load_frame(&mut s, points, &frame, constants.c_z3);
    let xf = LogProblem {
        t: &s.t,
        y: &s.x,
        fixed_c: None,
    }
    .solve(None)
    .map_err(|e| fit_error("x", e))?;
    let yf = fit_exp(&s.t, &s.y, constants.c_y2, None).map_err(|e| fit_error("y", e))?;
    let zf = LogProblem {
        t: &s.t,
        y: &s.zc,
        fixed_c: None,
    }
    .solve(None)
    .map_err(|e| fit_error("z", e))?;
    if !(xf.converged && zf.converged) {
        return Err(PredictError::NotConverged(
            "the whole-flight fit did not converge".into(),
        ));
    }
    Ok(FittedConstants {
        c_x1: xf.curve.a,
        c_x2: xf.curve.b,
        c_x3: xf.curve.c(),
        c_y1: yf.curve.c_y1,
        c_y2: constants.c_y2,
        c_y3: yf.curve.c_y3,
        c_y4: yf.curve.c_y4,
        c_z1: zf.curve.a,
        c_z2: zf.curve.b,
        c_z3: constants.c_z3,
        c_z4: zf.curve.c(),
        heading: frame.heading,
        correction_iterations: 0,
        fit_rms: ((xf.rss + yf.rss + zf.rss) / points.len() as f64).sqrt(),
    })
}

/// The MLP targets (c_x3, c_y4, c_z4) of fitted constants.
pub fn mlp_targets(c: &FittedConstants) -> [f64; TARGETS] {
    [c.c_x3, c.c_y4, c.c_z4]
}

fn frame_of_flight(points: &[Point]) -> Result<(FlightFrame, Scratch), PredictError> {
    validate_points(points)?;
    if points.len() < MIN_POINTS {
        return Err(PredictError::Degenerate(format!(
            "a flight needs {MIN_POINTS} points, got {}",
            points.len()
        )));
    }
    let (frame, _) = frame_at(points, points.len() - 1, 0.0)?;
    let mut s = Scratch::default();
    load_frame(&mut s, points, &frame, 0.0);
    Ok((frame, s))
}

/// Residual sum of squares (m^2) of Eq. (9) with all of c_y1, c_y3, c_y4 free and the candidate `c_y2`,
/// over one whole flight in its flight frame (at its last point). Minimise the sum over flights.
pub fn flight_rss_y(points: &[Point], c_y2: f64) -> Result<f64, PredictError> {
    let (_, s) = frame_of_flight(points)?;
    Ok(fit_exp(&s.t, &s.y, c_y2, None)
        .map_err(|e| fit_error("y", e))?
        .rss)
}

/// Residual sum of squares (m^2) of Eq. (11) with c_z1, c_z2, c_z4 free and the candidate `c_z3`,
/// over one whole flight in its flight frame.
pub fn flight_rss_z(points: &[Point], c_z3: f64) -> Result<f64, PredictError> {
    let (_, mut s) = frame_of_flight(points)?;
    for (zc, t) in s.zc.iter_mut().zip(&s.t) {
        *zc -= c_z3 * t;
    }
    Ok(LogProblem {
        t: &s.t,
        y: &s.zc,
        fixed_c: None,
    }
    .solve(None)
    .map_err(|e| fit_error("z", e))?
    .rss)
}

/// Golden-section minimum of `f` on [lo, hi].
fn golden(
    mut lo: f64,
    mut hi: f64,
    f: impl Fn(f64) -> Result<f64, PredictError>,
) -> Result<f64, PredictError> {
    let r = 0.5 * (5f64.sqrt() - 1.0);
    let mut a = hi - r * (hi - lo);
    let mut b = lo + r * (hi - lo);
    let (mut fa, mut fb) = (f(a)?, f(b)?);
    for _ in 0..60 {
        if (hi - lo).abs() < 1e-6 * (1.0 + lo.abs().max(hi.abs())) {
            break;
        }
        if fa < fb {
            hi = b;
            b = a;
            fb = fa;
            a = hi - r * (hi - lo);
            fa = f(a)?;
        } else {
            lo = a;
            a = b;
            fa = fb;
            b = lo + r * (hi - lo);
            fb = f(b)?;
        }
    }
    Ok(0.5 * (lo + hi))
}

/// Pooled calibration of the per-ball constants (seed Secs. 3.3-3.4: "the average value derived from
/// 200 fitted trajectories"): c_y2 minimising the summed Eq. (9) residual over `flights`, searched in
/// `c_y2_range` (1/s), and c_z3 minimising the summed Eq. (11) residual, searched in `c_z3_range` (m/s).
/// Golden-section search: the pooled residual is assumed unimodal in the range.
pub fn calibrate_ball_constants(
    flights: &[&[Point]],
    c_y2_range: (f64, f64),
    c_z3_range: (f64, f64),
) -> Result<BallConstants, PredictError> {
    if flights.is_empty() {
        return Err(PredictError::Degenerate(
            "calibration needs at least one flight".into(),
        ));
    }
    let c_y2 = golden(c_y2_range.0, c_y2_range.1, |c| {
        if c.abs() < 1e-9 {
            return Ok(f64::INFINITY);
        }
        flights.iter().map(|f| flight_rss_y(f, c)).sum()
    })?;
    let c_z3 = golden(c_z3_range.0, c_z3_range.1, |c| {
        flights.iter().map(|f| flight_rss_z(f, c)).sum()
    })?;
    Ok(BallConstants { c_y2, c_z3 })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether a warm start's flight is after a bounce survives its reset (the fit's own restarts)
    /// and a change of it starts the fits afresh.
    #[test]
    fn the_flight_after_a_bounce_is_remembered_through_a_reset() {
        let mut w = WarmStart::default();
        assert!(!w.after_bounce);
        w.set_after_bounce(true);
        w.valid = true;
        w.reset();
        assert!(w.after_bounce && !w.valid);
        w.valid = true;
        w.set_after_bounce(true);
        assert!(w.valid, "no change: the fits go on");
        w.set_after_bounce(false);
        assert!(!w.after_bounce && !w.valid);
    }

    /// Cutting a detected cycle of the correction short gives bit for bit what running it to the
    /// iteration cap gives (constant, iterations, status and the warm b left behind), on noisy
    /// near-linear and curved flights from far-off starting constants, where cycles happen.
    #[test]
    fn correction_cycle_shortcut_is_exact() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut uniform = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut cycles, mut cases) = (0, 0);
        for case in 0..400 {
            let n = 30 + case % 46;
            let b = [0.4, 1.5, 8.0, 200.0][case % 4];
            let a = 0.5 + 10.0 * uniform();
            let t: Vec<f64> = (0..n)
                .map(|k| (k as f64 - (n - 1) as f64) / 220.0)
                .collect();
            let y: Vec<f64> = t
                .iter()
                .map(|&ti| a * (ti + b).ln() + 0.3 + 2e-3 * (uniform() - 0.5))
                .collect();
            let nf = n - CORRECTION_HOLDOUT;
            let c0 = 0.3 + 20.0 * (uniform() - 0.5);
            let warm = [None, Some(b), Some(1e5)][case % 3];
            let (mut w1, mut w2) = (warm, warm);
            let fast = correct_log_loop(&t, &y, nf, c0, &mut w1, true);
            let slow = correct_log_loop(&t, &y, nf, c0, &mut w2, false);
            match (fast, slow) {
                (Ok(f), Ok(s)) => {
                    cases += 1;
                    assert_eq!(
                        (f.0.to_bits(), f.1, f.2),
                        (s.0.to_bits(), s.1, s.2),
                        "case {case}"
                    );
                    assert_eq!(w1.map(f64::to_bits), w2.map(f64::to_bits), "case {case}");
                    assert!(!s.3);
                    cycles += usize::from(f.3);
                }
                (f, s) => assert_eq!(f.is_err(), s.is_err(), "case {case}"),
            }
        }
        assert!(cases > 300, "{cases} cases fitted");
        assert!(
            cycles > 0,
            "no cycle among {cases} cases: the test does not exercise the shortcut"
        );
    }

    /// The sampling recurrences agree with direct evaluation over a long horizon, for curves near the
    /// logarithm's singularity (b small: the `ln_1p` fallback) and far from it, and fast-growing or
    /// decaying exponentials.
    #[test]
    fn stepper_matches_direct_evaluation() {
        for (bx, bz, c_y2) in [(1.25, 1.17, -0.5), (1e-3, 0.05, 3.0), (4e4, 2.0, -1e-6)] {
            let curves = SeedCurves {
                x: fit::LogCurve {
                    a: 10.0,
                    b: bx,
                    y0: 0.3,
                },
                y: fit::ExpCurve {
                    c_y1: 0.2,
                    c_y2,
                    c_y3: -0.1,
                    c_y4: 0.4,
                    y0: 0.6,
                },
                z: fit::LogCurve {
                    a: 13.4,
                    b: bz,
                    y0: -0.2,
                },
                c_z3: -9.0,
            };
            let h = 0.005;
            let mut s = Stepper::new(&curves, h);
            let mut worst: f64 = 0.0;
            for k in 1..=400 {
                let [t, x, y, z] = s.next();
                assert_eq!(t, k as f64 * h);
                let d = curves.eval(t);
                for (got, want) in [x, y, z].iter().zip(d) {
                    worst = worst.max((got - want).abs() / (1.0 + want.abs()));
                }
            }
            assert!(
                worst < 1e-12,
                "b = ({bx}, {bz}), c_y2 = {c_y2}: off by {worst:e}"
            );
        }
    }
}
