//! The physics predictor: gravity + quadratic drag + Magnus force, with the ball's state and its Magnus
//! vector fitted to the observed points by Levenberg-Marquardt, then integrated forward.
//!
//! Model (flight frame of [`crate::seed::frame`]: x along the horizontal flight direction, z up, origin
//! and t = 0 at the latest observed point):
//! `p' = v`, `v' = -g e_z - k |v| v + w x v`, `w' = -decay w`, where `w = magnus_k * spin` (1/s) is the
//! Magnus vector (fitted directly: it is what the data determine; `magnus_k` and the spin are not
//! separable from positions). Unknowns theta = (p, v, w, k) at t = 0: ten numbers; the drag constant
//! k is fitted only when [`PhysicsParams::drag_prior_std`] > 0 (real shots differ in drag: on
//! tt-aarinkhadpe whole-flight fits give k = 0.10 to 0.19 /m), else held at `drag_k`.
//!
//! Fit: weighted least squares over the latest [`PhysicsParams::window`] points,
//! `sum_i |p(t_i) - obs_i|^2 + (sigma_p / sigma_w)^2 |w - w_prior|^2 + (sigma_p / sigma_k)^2 (k - drag_k)^2`:
//! Gaussian priors on the Magnus vector (free spin from a few frames is too noisy, issue 6) and on the
//! drag constant. The model is integrated backwards from t = 0 through every observed time with RK4
//! together with its variational equations (`S' = (df/dy) S + df/dtheta`, midpoint rule), so each
//! evaluation gives the residuals and their Jacobian at once; the normal equations (10 x 10) are
//! accumulated on the fly, nothing is stored per point.
//!
//! Warm start: [`PhysicsWarm`] keeps the previous solution; the next update starts from it propagated to
//! the new latest time (usually one Gauss-Newton step and one check). Cold start: the cubic state
//! (seed Sec. 4.1) with w = the prior mean.
//!
//! Pure math: no I/O, no allocation per update (fixed-size nalgebra matrices; `out.samples` is reused).
use nalgebra::{Cholesky, Matrix3, SMatrix, SVector, Vector3};

use super::{Aero, BallState, rk4_step_in};
use crate::model::SeedModel;
use crate::seed::frame::{FlightFrame, frame_at};
use crate::seed::{MAX_COORDINATE, MAX_SAMPLES, MIN_POINTS, refine_crossing, validate_points};
use crate::units::G;
use crate::{
    FittedConstants, Landing, Method, Point, PredictError, PredictOptions, Prediction,
    PredictionStatus,
};

/// Unknowns: position (3), velocity (3), Magnus vector (3) at the latest observed time, drag constant.
pub const UNKNOWNS: usize = 10;
/// Index of the drag constant in the unknowns.
const DRAG: usize = 9;
/// Default fit window: the latest this many points. Short windows won on real data, even with the
/// drag fitted (the model's constants drift over a flight: lift and drag depend on spin and speed):
/// 5-fold CV on tt-aarinkhadpe (125 Hz), 3D median at 200 ms left 2.7 cm with 20-25 points, 2.8 at
/// 30-60, 3.0-3.1 at 150 (with drag held: 3.8 / 4.4-4.7 / 5.0); jugglebot-throws (300 Hz) 0.64-0.69 cm
/// with 12-25 points, 0.7 at 60, 1.1 at 150.
pub const DEFAULT_WINDOW: usize = 25;
/// Largest RK4 step of the backward fit, seconds: an interval between two observations longer than this
/// (a slow camera, a gap of missing frames) is split. The RK4 error at 8 ms on a table-tennis flight
/// with heavy topspin is below a micrometre per 0.1 s.
pub const FIT_MAX_STEP: f64 = 0.01;
/// Largest RK4 step of the forward prediction, seconds: samples closer than this are interpolated
/// (cubic Hermite, error ~h^4 |d4x/dt4| / 384: below 1e-8 m at 10 ms on a table-tennis flight); RK4's
/// own error at 10 ms is below a micrometre over 0.5 s (test: noiseless recovery within 1e-6 m). The
/// forward integration is most of an update's cost: one step per 5 ms sample, not 2.5.
const FORWARD_MAX_STEP: f64 = 0.01;
/// Default std of one observed coordinate, metres (weights the prior against the points).
pub const DEFAULT_POSITION_STD: f64 = 0.002;
/// Default std of each component of the Magnus vector's prior, 1/s: loose (a table-tennis ball with
/// heavy spin reaches |w| ~ 5 1/s, a tennis ball ~ 0.5 1/s).
pub const DEFAULT_MAGNUS_PRIOR_STD: f64 = 10.0;
/// Most model evaluations (integrations with the variational equations) of one fit.
const MAX_EVALUATIONS: u32 = 40;
/// Converged when the Gauss-Newton step's predicted decrease of the cost is below this times
/// `position_std^2` and the step is small ([`step_is_small`]): the step then moves the solution by at
/// most ~0.04 of its posterior standard deviation in any direction, and it is taken without a check
/// (its own error is second order: Gauss-Newton converges quadratically here, the next step would be
/// ~1e-7 in w).
const CONVERGED_DECREASE: f64 = 1e-3;
/// A warm start further than this from the observations (RMS per point, metres) is discarded for a cold
/// start: it belongs to another flight (a bounce, a new throw in the same session).
const WARM_MAX_RMS: f64 = 0.05;
/// Marquardt damping bounds and the starting damping of a cold fit.
const LAMBDA_COLD: f64 = 1e-3;
const LAMBDA_MIN: f64 = 1e-12;
const LAMBDA_MAX: f64 = 1e10;

type Mat9 = SMatrix<f64, UNKNOWNS, UNKNOWNS>;
type Vec9 = SVector<f64, UNKNOWNS>;
/// Number of unknowns the flight's sensitivities are carried for: v0, w0, k (the sensitivity to p0
/// is the identity for positions and zero for velocities: no force depends on position).
const SENS: usize = UNKNOWNS - 3;
type Sens = SMatrix<f64, 3, SENS>;

/// Coefficients of one physics fit, SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhysicsParams {
    /// Quadratic drag constant, 1/m (`a = -k |v| v`).
    pub drag_k: f64,
    /// Exponential decay rate of the Magnus vector (spin decay), 1/s.
    pub spin_decay: f64,
    /// Prior mean of the Magnus vector w = magnus_k * spin, flight frame, 1/s.
    pub magnus_prior_mean: Vector3<f64>,
    /// Prior std of each component of w, 1/s (> 0).
    pub magnus_prior_std: f64,
    /// Std of one observed coordinate, metres (> 0).
    pub position_std: f64,
    /// Prior std of the drag constant, 1/m; 0 holds it at `drag_k` (not fitted).
    pub drag_prior_std: f64,
    /// Fit on at most the latest this many points (>= 3).
    pub window: usize,
    /// How many of the flight's first points (the first of the `points` a prediction is given) the
    /// fit weighs by `launch_weight` along the flight and upward (the flight frame's x and z; the
    /// sideways coordinate keeps weight 1). 0: none.
    pub launch_frames: usize,
    /// The weight of those coordinates (in (0, 1]) relative to every other observed coordinate's.
    pub launch_weight: f64,
}

impl PhysicsParams {
    /// Drag only (no Magnus prior beyond the loose default), for tests and callers without a model.
    pub fn with_drag(drag_k: f64) -> Self {
        Self {
            drag_k,
            spin_decay: 0.0,
            magnus_prior_mean: Vector3::zeros(),
            magnus_prior_std: DEFAULT_MAGNUS_PRIOR_STD,
            position_std: DEFAULT_POSITION_STD,
            drag_prior_std: 0.0,
            window: DEFAULT_WINDOW,
            launch_frames: 0,
            launch_weight: 1.0,
        }
    }

    /// [`PhysicsParams::from_model`] for a flight after a bounce seen on the surface
    /// (`after_bounce`): the Magnus prior's std is the model's `magnus_prior_std_after_bounce`
    /// where it gives one, and no launch frames are weighed down (that flight starts at the bounce).
    pub fn for_flight(model: &SeedModel, after_bounce: bool) -> Self {
        let mut p = Self::from_model(model);
        if after_bounce {
            p.launch_frames = 0;
            if let Some(s) = model.physics.magnus_prior_std_after_bounce {
                p.magnus_prior_std = s;
            }
        }
        p
    }

    /// The coefficients of a ball type's model file (`[constants]` drag_k and the optional physics
    /// fields, see MODEL_FORMAT.md).
    pub fn from_model(model: &SeedModel) -> Self {
        let p = &model.physics;
        Self {
            drag_k: model.drag_k,
            spin_decay: p.spin_decay,
            magnus_prior_mean: Vector3::from(p.magnus_prior_mean),
            magnus_prior_std: p.magnus_prior_std,
            position_std: p.position_std,
            drag_prior_std: p.drag_prior_std,
            window: p.window,
            launch_frames: p.launch_frames,
            launch_weight: p.launch_frame_weight,
        }
    }

    fn validate(&self) -> Result<(), PredictError> {
        let bad = |what: &str, v: f64| {
            Err(PredictError::InvalidOptions(format!(
                "physics {what} is out of range ({v})"
            )))
        };
        if !(self.drag_k.is_finite() && (0.0..=1e3).contains(&self.drag_k)) {
            return bad("drag_k", self.drag_k);
        }
        if !(self.spin_decay.is_finite() && (0.0..=1e3).contains(&self.spin_decay)) {
            return bad("spin_decay", self.spin_decay);
        }
        if let Some(m) = self.magnus_prior_mean.iter().find(|m| !m.is_finite()) {
            return bad("magnus_prior_mean", *m);
        }
        if !(self.magnus_prior_std.is_finite() && self.magnus_prior_std > 0.0) {
            return bad("magnus_prior_std", self.magnus_prior_std);
        }
        if !(self.position_std.is_finite() && self.position_std > 0.0) {
            return bad("position_std", self.position_std);
        }
        if !(self.drag_prior_std.is_finite() && (0.0..=1e3).contains(&self.drag_prior_std)) {
            return bad("drag_prior_std", self.drag_prior_std);
        }
        if self.window < 3 {
            return bad("window", self.window as f64);
        }
        if !(self.launch_weight.is_finite()
            && self.launch_weight > 0.0
            && self.launch_weight <= 1.0)
        {
            return bad("launch_weight", self.launch_weight);
        }
        Ok(())
    }
}

/// What one physics update hands the next update of the same trajectory: the fitted state and Magnus
/// vector at the previous latest point, in that point's flight frame. Copy, no heap.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PhysicsWarm {
    valid: bool,
    /// World position and client clock of the previous latest point (the frame origin).
    origin: Point,
    heading: f64,
    theta: [f64; UNKNOWNS],
    lambda: f64,
    /// Model evaluations the last fit took (diagnostics, benchmarks).
    evaluations: u32,
    /// Time of the first point the window may reach back to: set when a window longer than
    /// [`DEFAULT_WINDOW`] stopped holding one flight (a bounce, a hit), to the first of the latest
    /// [`DEFAULT_WINDOW`] points; the window then grows again from there. `None`: no limit.
    segment_t: Option<f64>,
    /// The fit's normal matrix at `theta` (`J^T J` + the priors, in units of one observed
    /// coordinate's variance): the posterior precision times `position_std^2`. For
    /// [`PhysicsWarm::landing_uncertainty`].
    normal: Mat9,
    /// Gravity in the frame's axes, m/s^2, as the fit used it.
    gravity: [f64; 3],
    /// Whether the drag constant was held at the model's (not fitted).
    drag_held: bool,
}

impl PhysicsWarm {
    /// Forgets the previous solution (a new trajectory).
    pub fn reset(&mut self) {
        *self = PhysicsWarm::default();
    }

    /// Whether a previous solution is held.
    pub fn is_valid(&self) -> bool {
        self.valid
    }

    /// Heading of the previous flight frame, if any (radians).
    pub fn heading(&self) -> Option<f64> {
        self.valid.then_some(self.heading)
    }

    /// The drag constant of the previous solution (fitted, or the model's), 1/m.
    pub fn drag_k(&self) -> Option<f64> {
        self.valid.then_some(self.theta[DRAG])
    }

    /// Position and velocity at the latest point, and the Magnus vector, in its flight frame.
    pub fn state(&self) -> Option<(Vector3<f64>, Vector3<f64>, Vector3<f64>)> {
        let t = &self.theta;
        self.valid.then(|| {
            (
                Vector3::new(t[0], t[1], t[2]),
                Vector3::new(t[3], t[4], t[5]),
                Vector3::new(t[6], t[7], t[8]),
            )
        })
    }

    /// The fitted flight in world axes: time (client clock) and world position of the latest point
    /// the fit was made at, velocity, Magnus vector (1/s) and drag constant there. What the bounce
    /// continuation (`crate::rebound`) starts from.
    pub fn world_state(&self) -> Option<crate::bounce_predict::SpinState> {
        let (p, v, w) = self.state()?;
        let (sin, cos) = self.heading.sin_cos();
        let out = |a: Vector3<f64>| Vector3::new(cos * a.x - sin * a.y, sin * a.x + cos * a.y, a.z);
        let o = self.origin;
        Some(crate::bounce_predict::SpinState {
            t: o.t,
            pos: Vector3::new(o.x, o.y, o.z) + out(p),
            vel: out(v),
            magnus: out(w),
            drag_k: self.theta[DRAG],
        })
    }

    /// Model evaluations (integrations with the variational equations) of the last fit.
    pub fn evaluations(&self) -> u32 {
        self.evaluations
    }

    /// The spread of a landing at client time `landing_t` on a plane of world normal `normal`
    /// (pointing up), from this fit: the posterior covariance of the fitted unknowns (Laplace
    /// approximation: `position_std^2` times the inverse normal matrix, so the priors count) carried
    /// to the landing through the flight's sensitivities (the variational equations integrated
    /// forward from the latest point, steps of at most [`UNCERTAINTY_MAX_STEP`]), projected along the
    /// flight onto the plane (`dL = dx - v (n . dx) / (n . v)`); the posterior's standard deviations
    /// times `scale` (the model's calibrated `uncertainty_scale`), plus what an unmodelled constant
    /// acceleration of std `model_error_accel` per axis does by then ([`model_error_covariance`]).
    /// `None` without a valid fit, for a landing before the latest point or
    /// more than [`UNCERTAINTY_MAX_AHEAD`] ahead, when the flight does not come down through the
    /// plane there, or when the result is not finite. No allocation.
    pub fn landing_uncertainty(
        &self,
        params: &PhysicsParams,
        landing_t: f64,
        normal: &Vector3<f64>,
        scale: f64,
        model_error_accel: f64,
        time: crate::model::TimeSpread,
    ) -> Option<crate::LandingUncertainty> {
        let tau = landing_t - self.origin.t;
        if !(self.valid
            && (0.0..=UNCERTAINTY_MAX_AHEAD).contains(&tau)
            && scale > 0.0
            && model_error_accel >= 0.0)
        {
            return None;
        }
        let y = self.carried(params, tau);
        // d(position at the landing) / d(unknowns): the identity for p0, the sensitivities for the rest.
        let mut j = SMatrix::<f64, 3, UNKNOWNS>::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).fill_with_identity();
        j.fixed_view_mut::<3, SENS>(0, 3).copy_from(&y.sp);
        if self.drag_held {
            j.column_mut(DRAG).fill(0.0);
        }
        let chol = Cholesky::new(self.normal)?;
        let sigma2 = (params.position_std * scale).powi(2);
        let cov_x = j * chol.solve(&j.transpose()) * sigma2
            + model_error_covariance(model_error_accel, tau).fixed_view::<3, 3>(0, 0);
        let frame = FlightFrame::new(self.heading, self.origin);
        let n = frame.rotate_in(normal);
        // The flight must cross the plane downwards (and not graze it: `spread_on_plane`).
        let nv = n.dot(&y.v);
        if nv.is_nan() || nv >= 0.0 {
            return None;
        }
        let (cov_l, time_var) = crate::intercept::spread_on_plane(&cov_x, &y.v, &n)?;
        let (sin, cos) = self.heading.sin_cos();
        let r = nalgebra::Matrix2::new(cos, -sin, sin, cos);
        let cov_w = r * cov_l.fixed_view::<2, 2>(0, 0) * r.transpose();
        let out = crate::LandingUncertainty {
            cov_xy: [
                cov_w[(0, 0)],
                0.5 * (cov_w[(0, 1)] + cov_w[(1, 0)]),
                cov_w[(1, 1)],
            ],
            time_std: time.var(time_var, tau, nv).sqrt(),
        };
        (out.cov_xy.iter().all(|v| v.is_finite()) && out.time_std.is_finite()).then_some(out)
    }
}

impl PhysicsWarm {
    /// The fitted flight and its sensitivities `tau >= 0` seconds after the latest point, in steps
    /// of at most [`UNCERTAINTY_MAX_STEP`].
    fn carried(&self, params: &PhysicsParams, tau: f64) -> Variational {
        let theta = Vec9::from(self.theta);
        let gravity = Vector3::from(self.gravity);
        let mut y = Variational::start(&theta);
        let steps = (tau / UNCERTAINTY_MAX_STEP).ceil().max(1.0);
        let h = tau / steps;
        for _ in 0..steps as u32 {
            y.step(theta[DRAG], params.spin_decay, &gravity, h);
        }
        y
    }

    /// The posterior covariance of the fitted flight's state at client time `t` (position,
    /// velocity and Magnus vector, world axes, SI: m, m/s, 1/s), with the flight that
    /// [`PhysicsWarm::landing_uncertainty`] uses: the Laplace posterior of the unknowns times
    /// `(position_std * scale)^2`, carried by the variational equations, plus the position and
    /// velocity blocks of [`model_error_covariance`] (`model_error_accel`). What the served bounce's
    /// spread ([`crate::rebound::ReboundUncertainty`]) starts from. `None` as for the landing (no
    /// valid fit, `t` before the latest point or more than [`UNCERTAINTY_MAX_AHEAD`] ahead, a
    /// singular normal matrix, a result that is not finite). No allocation.
    pub fn state_covariance(
        &self,
        params: &PhysicsParams,
        t: f64,
        scale: f64,
        model_error_accel: f64,
    ) -> Option<SMatrix<f64, 9, 9>> {
        let tau = t - self.origin.t;
        if !(self.valid
            && (0.0..=UNCERTAINTY_MAX_AHEAD).contains(&tau)
            && scale > 0.0
            && model_error_accel >= 0.0)
        {
            return None;
        }
        let y = self.carried(params, tau);
        // d(p, v, w at t) / d(unknowns), flight frame: w = s w0.
        let mut j = SMatrix::<f64, 9, UNKNOWNS>::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).fill_with_identity();
        j.fixed_view_mut::<3, SENS>(0, 3).copy_from(&y.sp);
        j.fixed_view_mut::<3, SENS>(3, 3).copy_from(&y.sv);
        j.fixed_view_mut::<3, 3>(6, 6)
            .copy_from(&(Matrix3::identity() * y.s));
        if self.drag_held {
            j.column_mut(DRAG).fill(0.0);
        }
        let chol = Cholesky::new(self.normal)?;
        let sigma2 = (params.position_std * scale).powi(2);
        let mut cov = j * chol.solve(&j.transpose()) * sigma2;
        // Isotropic, so the same in either axes.
        let q = model_error_covariance(model_error_accel, tau);
        let block = cov.fixed_view::<6, 6>(0, 0) + q;
        cov.fixed_view_mut::<6, 6>(0, 0).copy_from(&block);
        // To world axes: the same rotation about z for each of the three vectors.
        let (sin, cos) = self.heading.sin_cos();
        let r = Matrix3::new(cos, -sin, 0.0, sin, cos, 0.0, 0.0, 0.0, 1.0);
        let mut rot = SMatrix::<f64, 9, 9>::zeros();
        for b in 0..3 {
            rot.fixed_view_mut::<3, 3>(3 * b, 3 * b).copy_from(&r);
        }
        let out = rot * cov * rot.transpose();
        let out = (out + out.transpose()) * 0.5;
        out.iter().all(|v| v.is_finite()).then_some(out)
    }
}

/// A flight of gravity, quadratic drag `drag_k` and the Magnus vector `magnus` (decaying at
/// `spin_decay`) from position `pos` and velocity `vel`, `tau >= 0` seconds on: its position and
/// velocity there and the sensitivity of that position to the starting velocity and Magnus vector
/// (3 x 6: d/dv, then d/dw; the variational
/// equations of the fit, in the same steps of at most [`UNCERTAINTY_MAX_STEP`]; any axes, `gravity`
/// in them). For the spread of the served bounce's second landing. No allocation.
pub fn carried_sensitivity(
    pos: &Vector3<f64>,
    vel: &Vector3<f64>,
    magnus: &Vector3<f64>,
    drag_k: f64,
    spin_decay: f64,
    gravity: &Vector3<f64>,
    tau: f64,
) -> (Vector3<f64>, Vector3<f64>, SMatrix<f64, 3, 6>) {
    let mut theta = Vec9::zeros();
    theta.fixed_rows_mut::<3>(0).copy_from(pos);
    theta.fixed_rows_mut::<3>(3).copy_from(vel);
    theta.fixed_rows_mut::<3>(6).copy_from(magnus);
    theta[DRAG] = drag_k;
    let mut y = Variational::start(&theta);
    if tau > 0.0 && tau.is_finite() {
        let steps = (tau / UNCERTAINTY_MAX_STEP).ceil().max(1.0);
        let h = tau / steps;
        for _ in 0..steps as u32 {
            y.step(drag_k, spin_decay, gravity, h);
        }
    }
    (y.p, y.v, y.sp.fixed_view::<3, 6>(0, 0).into_owned())
}

/// The covariance of the position and velocity (6 x 6, any axes) that an unmodelled constant
/// acceleration of std `accel` (m/s^2) on each axis, independent, adds `tau` seconds after the
/// latest point: the position moves by `a tau^2 / 2` and the velocity by `a tau`, so the blocks are
/// `accel^2` times `tau^4 / 4`, `tau^3 / 2` (both cross blocks) and `tau^2`, each times the identity.
/// What a model's `model_error_accel` adds to the fit's posterior in the stated spreads
/// ([`PhysicsWarm::landing_uncertainty`], [`PhysicsWarm::state_covariance`]): the drag and spin
/// the fit takes from its priors and the flight's drifting constants are not in that posterior.
pub fn model_error_covariance(accel: f64, tau: f64) -> SMatrix<f64, 6, 6> {
    let a2 = accel * accel;
    let mut q = SMatrix::<f64, 6, 6>::zeros();
    for i in 0..3 {
        q[(i, i)] = a2 * tau.powi(4) / 4.0;
        q[(i, i + 3)] = a2 * tau.powi(3) / 2.0;
        q[(i + 3, i)] = a2 * tau.powi(3) / 2.0;
        q[(i + 3, i + 3)] = a2 * tau * tau;
    }
    q
}

/// Largest step of the forward sensitivity integration of [`PhysicsWarm::landing_uncertainty`],
/// seconds. The sensitivities' midpoint rule is second order: against 20 ms steps, 50 ms moved the
/// six shipped models' calibrated scales by at most 0.1 % and cost 3 µs less per update
/// (`cargo bench -p balltraj-predictor --bench predict -- physics/streaming`).
pub const UNCERTAINTY_MAX_STEP: f64 = 0.05;
/// Furthest ahead [`PhysicsWarm::landing_uncertainty`] answers, seconds.
pub const UNCERTAINTY_MAX_AHEAD: f64 = 10.0;

/// Trajectory state with its sensitivities to (v0, w0), and the decay factor s = w / w0.
#[derive(Debug, Clone, Copy)]
struct Variational {
    p: Vector3<f64>,
    v: Vector3<f64>,
    w: Vector3<f64>,
    s: f64,
    /// dp / d(v0, w0).
    sp: Sens,
    /// dv / d(v0, w0).
    sv: Sens,
}

#[inline]
fn cross_matrix(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

impl Variational {
    fn start(theta: &Vec9) -> Self {
        let mut sv = Sens::zeros();
        sv.fixed_view_mut::<3, 3>(0, 0).fill_with_identity();
        Self {
            p: theta.fixed_rows::<3>(0).into_owned(),
            v: theta.fixed_rows::<3>(3).into_owned(),
            w: theta.fixed_rows::<3>(6).into_owned(),
            s: 1.0,
            sp: Sens::zeros(),
            sv,
        }
    }

    /// One step of `h` seconds (negative: backwards): classical RK4 for the flight (the scheme of
    /// `physics::rk4_step`, so the residuals are as exact as the forward prediction), and the midpoint
    /// rule on RK4's own half-step state for the variational equations
    /// `sp' = sv`, `sv' = A sv + [0 | -s [v]x | -|v| v]`, `A = d(acc)/dv = -k (|v| I + v v^T / |v|) + [w]x`.
    /// The Jacobian only steers Levenberg-Marquardt (the optimum is where the exact residuals are
    /// least), and second order is ~1e-4 relative at 8 ms: half the cost of RK4 on the 36 sensitivities
    /// for no measurable loss of convergence.
    #[inline]
    fn step(&mut self, k: f64, decay: f64, gravity: &Vector3<f64>, h: f64) {
        let acc = |v: &Vector3<f64>, w: &Vector3<f64>| gravity - v * (k * v.norm()) + w.cross(v);
        let half = 0.5 * h;
        // RK4 stages of (p, v, w, s); p' = v, w' = -decay w.
        let (v1, w1, s1) = (self.v, self.w, self.s);
        let a1 = acc(&v1, &w1);
        let v2 = v1 + a1 * half;
        let w2 = w1 * (1.0 - decay * half);
        let s2 = s1 * (1.0 - decay * half);
        let a2 = acc(&v2, &w2);
        let v3 = v1 + a2 * half;
        let w3 = w1 - w2 * (decay * half);
        let a3 = acc(&v3, &w3);
        let v4 = v1 + a3 * h;
        let w4 = w1 - w3 * (decay * h);
        let a4 = acc(&v4, &w4);
        let c = h / 6.0;
        // Sensitivities: midpoint rule with the stage-2 state.
        let dsv1 = Self::sens_rate(k, &v1, &w1, s1, &self.sv);
        let sv_mid = self.sv + dsv1 * half;
        let dsv2 = Self::sens_rate(k, &v2, &w2, s2, &sv_mid);
        self.p += (v1 + (v2 + v3) * 2.0 + v4) * c;
        self.v += (a1 + (a2 + a3) * 2.0 + a4) * c;
        self.w -= (w1 + (w2 + w3) * 2.0 + w4) * (decay * c);
        // s' = -decay s is linear: its RK4 step is the factor below.
        let dh = decay * h;
        self.s *= 1.0 - dh * (1.0 - dh / 2.0 * (1.0 - dh / 3.0 * (1.0 - dh / 4.0)));
        self.sp += sv_mid * h;
        self.sv += dsv2 * h;
    }

    /// `sv' = A sv + [0 | -s [v]x | -|v| v]`.
    #[inline]
    fn sens_rate(k: f64, v: &Vector3<f64>, w: &Vector3<f64>, s: f64, sv: &Sens) -> Sens {
        let speed = v.norm();
        let mut a = cross_matrix(w);
        if speed > 0.0 {
            a -= Matrix3::from_diagonal_element(k * speed) + v * (v.transpose() * (k / speed));
        }
        let mut d = a * sv;
        let mut dw = d.fixed_view_mut::<3, 3>(0, 3);
        dw -= cross_matrix(v) * s;
        // d(acc)/dk = -|v| v.
        let mut dk = d.column_mut(SENS - 1);
        dk -= v * speed;
        d
    }
}

/// The normal equations of one evaluation: `h = J^T J` (+ prior), `g = J^T r` (+ prior), the cost
/// `|r|^2` (+ prior) and its observation part.
#[derive(Debug, Clone, Copy)]
struct Normal {
    h: Mat9,
    g: Vec9,
    cost: f64,
    cost_obs: f64,
}

/// One fit problem: the window of points in a flight frame, the coefficients.
struct Problem<'a> {
    points: &'a [Point],
    frame: &'a FlightFrame,
    params: &'a PhysicsParams,
    /// (sigma_p / sigma_w)^2: the prior's weight relative to one observed coordinate.
    prior_weight: f64,
    /// (sigma_p / sigma_k)^2, or 0 when the drag is held.
    drag_weight: f64,
    /// Gravity in the frame's axes, m/s^2.
    gravity: Vector3<f64>,
    /// The weight of each coordinate of the window's first `launch_count` points (the flight's launch
    /// frames, [`PhysicsParams::launch_frames`]) in the flight frame; every other point's is 1.
    launch_weight: Vector3<f64>,
    launch_count: usize,
}

impl Problem<'_> {
    /// Residuals and Jacobian at `theta`, integrating backwards from the latest point through every
    /// observed time. `None` if the integration is not finite.
    fn evaluate(&self, theta: &Vec9) -> Option<Normal> {
        let k = theta[DRAG];
        // Negative or NaN drag: no physical flight.
        if k.is_nan() || k < 0.0 {
            return None;
        }
        let decay = self.params.spin_decay;
        let mut y = Variational::start(theta);
        let mut tau = 0.0;
        // Sums over points of J_i = [I | sp_i] and r_i.
        let mut sum_sp = Sens::zeros();
        let mut sum_sptsp = SMatrix::<f64, SENS, SENS>::zeros();
        let mut sum_r = Vector3::zeros();
        let mut sum_sptr = SVector::<f64, SENS>::zeros();
        let mut cost_obs = 0.0;
        let m = self.points.len();
        let first = self.launch_count.min(m);
        // The latest m - first points at weight 1 (the hot loop, no branch), then the launch frames.
        let (launch, rest) = self.points.split_at(first);
        let mut started = false;
        let mut advance = |y: &mut Variational, pt: &Point| {
            let [t, x, yy, z] = self.frame.to_frame(pt);
            if started {
                let dt = t - tau;
                let steps = (dt.abs() / FIT_MAX_STEP).ceil().max(1.0);
                let h = dt / steps;
                for _ in 0..steps as u32 {
                    y.step(k, decay, &self.gravity, h);
                }
                tau = t;
            }
            started = true;
            y.p - Vector3::new(x, yy, z)
        };
        for pt in rest.iter().rev() {
            let r = advance(&mut y, pt);
            sum_sp += y.sp;
            sum_sptsp += y.sp.tr_mul(&y.sp);
            sum_r += r;
            sum_sptr += y.sp.tr_mul(&r);
            cost_obs += r.norm_squared();
        }
        for pt in launch.iter().rev() {
            let r = advance(&mut y, pt);
            let (wsp, wr) = weighed(&self.launch_weight, &y.sp, &r);
            sum_sp += wsp;
            sum_sptsp += y.sp.tr_mul(&wsp);
            sum_r += wr;
            sum_sptr += y.sp.tr_mul(&wr);
            cost_obs += r.dot(&wr);
        }
        let mut h = Mat9::zeros();
        // Sum of the points' weights per coordinate: 1 each, the launch frames' launch_weight.
        h.fixed_view_mut::<3, 3>(0, 0).set_diagonal(
            &(Vector3::repeat((m - first) as f64) + self.launch_weight * first as f64),
        );
        h.fixed_view_mut::<3, SENS>(0, 3).copy_from(&sum_sp);
        h.fixed_view_mut::<SENS, 3>(3, 0)
            .copy_from(&sum_sp.transpose());
        h.fixed_view_mut::<SENS, SENS>(3, 3).copy_from(&sum_sptsp);
        let mut g = Vec9::zeros();
        g.fixed_rows_mut::<3>(0).copy_from(&sum_r);
        g.fixed_rows_mut::<SENS>(3).copy_from(&sum_sptr);
        // Prior on w: residual sqrt(rho) (w - mean).
        let rho = self.prior_weight;
        let dw = theta.fixed_rows::<3>(6) - self.params.magnus_prior_mean;
        for j in 0..3 {
            h[(6 + j, 6 + j)] += rho;
            g[6 + j] += rho * dw[j];
        }
        let mut cost = cost_obs + rho * dw.norm_squared();
        // Drag: a prior residual sqrt(rho_k) (k - drag_k), or held (its row and column are the
        // identity's and its gradient 0: every step leaves k where it started, at drag_k).
        let dk = k - self.params.drag_k;
        if self.drag_weight > 0.0 {
            h[(DRAG, DRAG)] += self.drag_weight;
            g[DRAG] += self.drag_weight * dk;
            cost += self.drag_weight * dk * dk;
        } else {
            h.row_mut(DRAG).fill(0.0);
            h.column_mut(DRAG).fill(0.0);
            h[(DRAG, DRAG)] = 1.0;
            g[DRAG] = 0.0;
        }
        (cost.is_finite() && h.iter().all(|v| v.is_finite()) && g.iter().all(|v| v.is_finite()))
            .then_some(Normal {
                h,
                g,
                cost,
                cost_obs,
            })
    }
}

/// A launch frame's sensitivities and residual weighed by `w` per coordinate.
fn weighed(w: &Vector3<f64>, sp: &Sens, r: &Vector3<f64>) -> (Sens, Vector3<f64>) {
    (Matrix3::from_diagonal(w) * sp, r.component_mul(w))
}

/// Priors of the physics fit calibrated on whole flights (see [`calibrate_priors`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibratedPriors {
    /// Mean of the fitted Magnus vectors, flight frame at each flight's last point, 1/s.
    pub magnus_prior_mean: [f64; 3],
    /// Largest per-component standard deviation of the fitted Magnus vectors, 1/s.
    pub magnus_prior_std: f64,
    /// The per-component standard deviations (flight frame), 1/s.
    pub magnus_axis_std: [f64; 3],
    /// Mean and standard deviation of the fitted drag constants, 1/m.
    pub drag_k: f64,
    pub drag_prior_std: f64,
    /// Flights whose fit succeeded (the statistics are over these).
    pub flights: usize,
}

/// Trainer building block: fits every flight as a whole (all its points, the drag free and the Magnus
/// prior loose) and returns the mean and spread of the fitted Magnus vectors and drag constants, the
/// priors for `[constants]` (`magnus_prior_mean`, `magnus_prior_std`, `drag_k`, `drag_prior_std`).
/// `params` gives the spin decay, the position noise and the starting drag; `gravity` (world axes,
/// m/s^2) the frame's gravity (`PredictOptions::gravity`). Each flight must end before its first
/// bounce. Flights that cannot be fitted are skipped; fewer than 2 fitted is an error.
pub fn calibrate_priors(
    flights: &[&[Point]],
    params: &PhysicsParams,
    gravity: [f64; 3],
) -> Result<CalibratedPriors, PredictError> {
    let whole = PhysicsParams {
        window: usize::MAX,
        drag_prior_std: 1.0,
        magnus_prior_std: DEFAULT_MAGNUS_PRIOR_STD,
        ..*params
    };
    let opts = PredictOptions {
        horizon: 0.01,
        landing_z: -MAX_COORDINATE,
        gravity,
        ..PredictOptions::default()
    };
    let mut out = Prediction::default();
    let (mut n, mut sw, mut sww, mut sk, mut skk) =
        (0.0, Vector3::zeros(), Vector3::zeros(), 0.0, 0.0);
    for f in flights {
        let mut warm = PhysicsWarm::default();
        if predict_physics_lm(&whole, f, &opts, &mut warm, &mut out).is_err() {
            continue;
        }
        let (Some((_, _, w)), Some(k)) = (warm.state(), warm.drag_k()) else {
            continue;
        };
        n += 1.0;
        sw += w;
        sww += w.component_mul(&w);
        sk += k;
        skk += k * k;
    }
    if n < 2.0 {
        return Err(PredictError::Degenerate(format!(
            "calibrating the physics priors needs 2 fitted flights, got {n}"
        )));
    }
    let mean = sw / n;
    let var = sww / n - mean.component_mul(&mean);
    let k = sk / n;
    Ok(CalibratedPriors {
        magnus_prior_mean: mean.into(),
        magnus_prior_std: var.map(|v| v.max(0.0).sqrt()).max().max(1e-6),
        magnus_axis_std: var.map(|v| v.max(0.0).sqrt()).into(),
        drag_k: k,
        drag_prior_std: (skk / n - k * k).max(0.0).sqrt(),
        flights: n as usize,
    })
}

/// Solves `(h + lambda diag(h)) d = -g`; `None` if not positive definite.
fn damped_step(n: &Normal, lambda: f64) -> Option<Vec9> {
    let mut a = n.h;
    for j in 0..UNKNOWNS {
        a[(j, j)] += lambda * n.h[(j, j)].max(1e-12);
    }
    let chol = Cholesky::new(a)?;
    let d = -chol.solve(&n.g);
    d.iter().all(|v| v.is_finite()).then_some(d)
}

/// Whether a Gauss-Newton step is small enough to be taken unchecked as the last one: at most 1e-5 m
/// in position, 1e-4 m/s in velocity, 1e-3 1/s in w and 1e-4 1/m in k. Its own error is second order
/// in these.
fn step_is_small(d: &Vec9) -> bool {
    let norm = |i: usize| d.fixed_rows::<3>(i).norm();
    norm(0) <= 1e-5 && norm(3) <= 1e-4 && norm(6) <= 1e-3 && d[DRAG].abs() <= 1e-4
}

/// The outcome of one Levenberg-Marquardt run.
struct LmResult {
    theta: Vec9,
    /// The normal matrix of the last evaluation (at `theta`, or one Gauss-Newton step before it).
    normal: Mat9,
    cost_obs: f64,
    evaluations: u32,
    converged: bool,
    lambda: f64,
}

/// Levenberg-Marquardt from `theta`: `None` if the start cannot be evaluated.
fn levenberg_marquardt(problem: &Problem<'_>, mut theta: Vec9, lambda0: f64) -> Option<LmResult> {
    let mut cur = problem.evaluate(&theta)?;
    let mut evaluations = 1;
    let mut lambda = lambda0.clamp(LAMBDA_MIN, LAMBDA_MAX);
    let tol = CONVERGED_DECREASE * problem.params.position_std.powi(2);
    let mut converged = false;
    while evaluations < MAX_EVALUATIONS {
        // Converged when even the undamped Gauss-Newton step would barely lower the cost: take it.
        if let Some(gn) = damped_step(&cur, 0.0)
            && -0.5 * cur.g.dot(&gn) <= tol
            && step_is_small(&gn)
        {
            theta += gn;
            converged = true;
            break;
        }
        let Some(d) = damped_step(&cur, lambda) else {
            lambda *= 10.0;
            if lambda > LAMBDA_MAX {
                break;
            }
            continue;
        };
        let trial = theta + d;
        evaluations += 1;
        match problem.evaluate(&trial) {
            Some(next) if next.cost < cur.cost => {
                theta = trial;
                cur = next;
                lambda = (lambda * 0.1).max(LAMBDA_MIN);
            }
            _ => {
                lambda *= 10.0;
                if lambda > LAMBDA_MAX {
                    break;
                }
            }
        }
    }
    Some(LmResult {
        theta,
        normal: cur.h,
        cost_obs: cur.cost_obs,
        evaluations,
        converged,
        lambda,
    })
}

/// Integrates (p, v, w) forward by `dt` seconds with steps of at most `max_step`.
fn propagate(
    aero: &Aero,
    gravity: &Vector3<f64>,
    s: &BallState,
    dt: f64,
    max_step: f64,
) -> BallState {
    let steps = (dt.abs() / max_step).ceil().max(1.0);
    let h = dt / steps;
    let mut s = *s;
    for _ in 0..steps as u32 {
        s = rk4_step_in(aero, gravity, &s, h);
    }
    s
}

/// Rotates a frame vector by `angle` about z (from a frame of heading `a` to one of heading `a - angle`).
fn rotate_z(v: &Vector3<f64>, angle: f64) -> Vector3<f64> {
    let (s, c) = angle.sin_cos();
    Vector3::new(c * v.x - s * v.y, s * v.x + c * v.y, v.z)
}

/// The previous solution moved to `frame` (the new latest point): integrated forward to the new time,
/// then re-expressed in the new frame's axes and origin.
fn warm_theta(
    warm: &PhysicsWarm,
    params: &PhysicsParams,
    gravity: Vector3<f64>,
    frame: &FlightFrame,
) -> Option<Vec9> {
    let dt = frame.origin.t - warm.origin.t;
    if !(warm.valid && dt > 0.0 && dt < 1.0) {
        return None;
    }
    let t = &warm.theta;
    let old = BallState {
        pos: Vector3::new(t[0], t[1], t[2]),
        vel: Vector3::new(t[3], t[4], t[5]),
        spin: Vector3::new(t[6], t[7], t[8]),
    };
    // A held drag restarts at the model's; a fitted one continues from the previous fit.
    let k = if params.drag_prior_std > 0.0 {
        t[DRAG]
    } else {
        params.drag_k
    };
    let aero = Aero {
        drag_k: k,
        magnus_k: 1.0,
        spin_decay: params.spin_decay,
    };
    let old_frame = FlightFrame::new(warm.heading, warm.origin);
    let s = propagate(
        &aero,
        &old_frame.rotate_in(&gravity),
        &old,
        dt,
        FIT_MAX_STEP,
    );
    let world = old_frame.to_world(dt, s.pos.x, s.pos.y, s.pos.z);
    let [_, x, y, z] = frame.to_frame(&world);
    let turn = warm.heading - frame.heading;
    let v = rotate_z(&s.vel, turn);
    let w = rotate_z(&s.spin, turn);
    let theta = Vec9::from_column_slice(&[x, y, z, v.x, v.y, v.z, w.x, w.y, w.z, k]);
    theta.iter().all(|v| v.is_finite()).then_some(theta)
}

fn validate_options(opts: &PredictOptions) -> Result<(), PredictError> {
    let ok = opts.step.is_finite()
        && opts.step > 0.0
        && opts.horizon.is_finite()
        && opts.horizon > 0.0
        && opts.landing_z.is_finite()
        && opts.landing_z.abs() <= MAX_COORDINATE
        && opts.horizon / opts.step <= MAX_SAMPLES as f64;
    if !ok {
        return Err(PredictError::InvalidOptions(format!(
            "need finite step > 0, horizon > 0, |landing_z| <= {MAX_COORDINATE} m and at most \
             {MAX_SAMPLES} samples (got step {}, horizon {}, landing_z {})",
            opts.step, opts.horizon, opts.landing_z
        )));
    }
    validate_gravity(&opts.gravity)
}

/// Gravity must be finite, point down (z < 0) and lie within 30 % of G in magnitude.
pub fn validate_gravity(g: &[f64; 3]) -> Result<(), PredictError> {
    let norm = Vector3::from(*g).norm();
    if g.iter().all(|v| v.is_finite()) && g[2] < 0.0 && (norm - G).abs() <= 0.3 * G {
        Ok(())
    } else {
        Err(PredictError::InvalidOptions(format!(
            "gravity must be finite, point down and be within 30 % of {G} m/s^2 (got {g:?})"
        )))
    }
}

/// The physics prediction: fits (p, v, w) at the latest point to the latest `params.window` points by
/// Levenberg-Marquardt (warm-started from `warm` when it holds the previous update of this trajectory),
/// then integrates forward and writes samples every `opts.step` until the landing on
/// `z = opts.landing_z` (inclusive, by Hermite interpolation) or the horizon. `out.constants` gets the
/// heading and the fit's RMS residual (metres, per point). Fewer than `MIN_POINTS` points: `Ok` with
/// status `WarmingUp`. Never panics, never writes NaN; no allocation once `out.samples` has grown.
pub fn predict_physics_lm(
    params: &PhysicsParams,
    points: &[Point],
    opts: &PredictOptions,
    warm: &mut PhysicsWarm,
    out: &mut Prediction,
) -> Result<(), PredictError> {
    out.status = PredictionStatus::Ok;
    out.method = Method::Physics;
    out.points_used = points.len();
    out.samples.clear();
    out.landing = None;
    out.constants = FittedConstants::default();
    let result = fit_and_sample(params, points, opts, warm, out);
    let finite = out
        .samples
        .iter()
        .all(|p| p.t.is_finite() && p.x.is_finite() && p.y.is_finite() && p.z.is_finite());
    match result {
        Ok(()) if finite => Ok(()),
        Ok(()) => {
            out.samples.clear();
            out.landing = None;
            warm.reset();
            Err(PredictError::NotConverged(
                "the predicted flight is not finite".into(),
            ))
        }
        Err(e) => {
            out.samples.clear();
            out.landing = None;
            warm.reset();
            Err(e)
        }
    }
}

/// Longest time a fit window spans, seconds: more than any one flight lasts, so that the integration
/// of the fit (a step of at most [`FIT_MAX_STEP`] between points) stays bounded whatever the times.
pub const MAX_FIT_SPAN_S: f64 = 10.0;

/// The latest points of `window` (increasing in t, not empty) within [`MAX_FIT_SPAN_S`] of its last.
fn within_fit_span(window: &[Point]) -> &[Point] {
    let last_t = window[window.len() - 1].t;
    &window[window.partition_point(|p| p.t < last_t - MAX_FIT_SPAN_S)..]
}

fn fit_and_sample(
    params: &PhysicsParams,
    points: &[Point],
    opts: &PredictOptions,
    warm: &mut PhysicsWarm,
    out: &mut Prediction,
) -> Result<(), PredictError> {
    validate_options(opts)?;
    params.validate()?;
    validate_points(points)?;
    let n = points.len();
    if n < MIN_POINTS {
        out.status = PredictionStatus::WarmingUp;
        return Ok(());
    }
    let last = points[n - 1];
    // Within the trajectory's current segment (a long window cut at a bounce), and the latest
    // `params.window` points of it.
    let from = warm
        .segment_t
        .filter(|_| warm.valid)
        .map_or(0, |t0| points.partition_point(|p| p.t < t0))
        .min(n - 1);
    let window = within_fit_span(&points[(n - n.min(params.window)).max(from)..]);
    if window.len() < MIN_POINTS {
        return Err(PredictError::Degenerate(format!(
            "fewer than {MIN_POINTS} points within the latest {MAX_FIT_SPAN_S} s"
        )));
    }
    let moves = window.iter().any(|p| {
        (p.x - last.x).abs() > 1e-9 || (p.y - last.y).abs() > 1e-9 || (p.z - last.z).abs() > 1e-9
    });
    if !moves {
        return Err(PredictError::Degenerate(
            "the points do not move (all at one position)".into(),
        ));
    }
    let (frame, state) = frame_at(points, n - 1, warm.heading().unwrap_or(0.0))?;
    let ratio = params.position_std / params.magnus_prior_std;
    let drag_ratio = if params.drag_prior_std > 0.0 {
        params.position_std / params.drag_prior_std
    } else {
        0.0
    };
    let problem = Problem {
        points: window,
        frame: &frame,
        params,
        prior_weight: ratio * ratio,
        drag_weight: drag_ratio * drag_ratio,
        gravity: frame.rotate_in(&Vector3::from(opts.gravity)),
        launch_weight: Vector3::new(params.launch_weight, 1.0, params.launch_weight),
        // `window` ends at the latest point: it starts n - len points into the flight.
        launch_count: params.launch_frames.saturating_sub(n - window.len()),
    };
    let mut m = window.len() as f64;
    let mut segment_t = warm.segment_t.filter(|_| warm.valid);
    let warmed = warm_theta(warm, params, Vector3::from(opts.gravity), &frame);
    let warm_run = warmed
        .and_then(|theta| levenberg_marquardt(&problem, theta, warm.lambda))
        .filter(|r| r.converged && r.cost_obs <= m * WARM_MAX_RMS * WARM_MAX_RMS);
    // A window longer than the default that a warm start no longer fits has stopped holding one
    // flight (a bounce, a hit): the segment restarts at the latest DEFAULT_WINDOW points, and a cold
    // fit of those replaces a costly cold fit of the whole window (up to MAX_EVALUATIONS
    // integrations of hundreds of points, for a fit that spans the bounce anyway).
    let problem = if warm_run.is_none() && warmed.is_some() && window.len() > DEFAULT_WINDOW {
        let short = within_fit_span(&points[n - DEFAULT_WINDOW..]);
        segment_t = Some(short[0].t);
        m = short.len() as f64;
        Problem {
            points: short,
            launch_count: problem
                .launch_count
                .saturating_sub(window.len() - short.len()),
            ..problem
        }
    } else {
        problem
    };
    let run = match warm_run {
        Some(r) => r,
        None => {
            let mp = params.magnus_prior_mean;
            let theta = Vec9::from_column_slice(&[
                state.pos.x,
                state.pos.y,
                state.pos.z,
                state.vel.x,
                state.vel.y,
                state.vel.z,
                mp.x,
                mp.y,
                mp.z,
                params.drag_k,
            ]);
            levenberg_marquardt(&problem, theta, LAMBDA_COLD).ok_or_else(|| {
                PredictError::NotConverged("the physics model is not finite at its start".into())
            })?
        }
    };
    if !run.theta.iter().all(|v| v.is_finite()) {
        return Err(PredictError::NotConverged(
            "the physics fit has no finite solution".into(),
        ));
    }
    if !run.converged {
        out.status = PredictionStatus::NotConverged;
    }
    *warm = PhysicsWarm {
        valid: true,
        origin: last,
        heading: frame.heading,
        theta: run.theta.into(),
        lambda: run.lambda,
        evaluations: run.evaluations,
        segment_t,
        normal: run.normal,
        gravity: problem.gravity.into(),
        drag_held: params.drag_prior_std <= 0.0,
    };
    out.constants = FittedConstants {
        heading: frame.heading,
        fit_rms: (run.cost_obs / m).sqrt(),
        ..FittedConstants::default()
    };
    let t = &run.theta;
    let aero = Aero {
        drag_k: t[DRAG],
        magnus_k: 1.0,
        spin_decay: params.spin_decay,
    };
    let start = BallState {
        pos: Vector3::new(t[0], t[1], t[2]),
        vel: Vector3::new(t[3], t[4], t[5]),
        spin: Vector3::new(t[6], t[7], t[8]),
    };
    sample_forward(&aero, &problem.gravity, &start, &frame, opts, out);
    Ok(())
}

/// RK4 forward from `start` (flight frame), samples every `opts.step` (Hermite interpolation inside a
/// step), until the landing on `z = landing_z` (found by regula falsi on the Hermite cubic of its step,
/// and written as the last sample) or the horizon.
fn sample_forward(
    aero: &Aero,
    gravity: &Vector3<f64>,
    start: &BallState,
    frame: &FlightFrame,
    opts: &PredictOptions,
    out: &mut Prediction,
) {
    let zl = opts.landing_z - frame.origin.z;
    let sub = (opts.step / FORWARD_MAX_STEP).ceil().max(1.0);
    let h = opts.step / sub;
    let mut s = *start;
    let mut t = 0.0;
    let mut k = 1.0;
    let max_steps = (opts.horizon / h).ceil() as u64 + 1;
    for _ in 0..max_steps {
        let next = rk4_step_in(aero, gravity, &s, h);
        let tn = t + h;
        if s.pos.z - zl > 0.0 && next.pos.z - zl <= 0.0 {
            let herm = |tau: f64| hermite(&s, &next, h, (tau - t) / h);
            let tl = refine_crossing(|tau| herm(tau).z - zl, t, tn);
            while k * opts.step < tl {
                let ps = herm(k * opts.step);
                out.samples
                    .push(frame.to_world(k * opts.step, ps.x, ps.y, ps.z));
                k += 1.0;
            }
            if tl <= opts.horizon {
                let pl = herm(tl);
                let mut p = frame.to_world(tl, pl.x, pl.y, zl);
                p.z = opts.landing_z;
                out.samples.push(p);
                out.landing = Some(Landing {
                    point: p,
                    time_to_landing: tl,
                    uncertainty: None,
                });
            }
            return;
        }
        while k * opts.step <= tn + 1e-12 && k * opts.step <= opts.horizon * (1.0 + 1e-12) {
            let ps = hermite(&s, &next, h, ((k * opts.step - t) / h).min(1.0));
            out.samples
                .push(frame.to_world(k * opts.step, ps.x, ps.y, ps.z));
            k += 1.0;
        }
        if tn >= opts.horizon || !next.pos.iter().all(|v| v.is_finite()) {
            return;
        }
        s = next;
        t = tn;
    }
}

/// Cubic Hermite interpolation of position on one step from positions and velocities, `u` in [0, 1].
fn hermite(a: &BallState, b: &BallState, h: f64, u: f64) -> Vector3<f64> {
    let u2 = u * u;
    let u3 = u2 * u;
    let h00 = 2.0 * u3 - 3.0 * u2 + 1.0;
    let h10 = u3 - 2.0 * u2 + u;
    let h01 = -2.0 * u3 + 3.0 * u2;
    let h11 = u3 - u2;
    a.pos * h00 + a.vel * (h10 * h) + b.pos * h01 + b.vel * (h11 * h)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The variational Jacobian agrees with central finite differences of the integrated positions to
    /// 1e-3 relative (its midpoint rule is second order; measured 1e-5 to 1e-4 for v0 and w0, 3e-4 for
    /// the drag constant, at 4 ms steps over 0.3 s).
    #[test]
    fn variational_jacobian_matches_finite_differences() {
        let params = PhysicsParams {
            spin_decay: 0.5,
            ..PhysicsParams::with_drag(0.12)
        };
        let theta0 =
            Vec9::from_column_slice(&[0.01, -0.02, 0.03, 7.0, 0.5, -2.0, 0.3, 4.0, -1.0, 0.12]);
        // Positions at three past times: the Jacobian rows there by finite differences.
        let times = [-0.3, -0.137, -0.05];
        let positions = |theta: &Vec9| -> Vec<Vector3<f64>> {
            times
                .iter()
                .map(|&t| {
                    let mut y = Variational::start(theta);
                    let steps = (t / -0.004f64).ceil();
                    for _ in 0..steps as u32 {
                        y.step(
                            theta[DRAG],
                            params.spin_decay,
                            &crate::physics::DOWN,
                            t / steps,
                        );
                    }
                    y.p
                })
                .collect()
        };
        for (i, &t) in times.iter().enumerate() {
            let mut y = Variational::start(&theta0);
            let steps = (t / -0.004f64).ceil();
            for _ in 0..steps as u32 {
                y.step(
                    theta0[DRAG],
                    params.spin_decay,
                    &crate::physics::DOWN,
                    t / steps,
                );
            }
            for j in 3..UNKNOWNS {
                let eps = 1e-6;
                let mut plus = theta0;
                plus[j] += eps;
                let mut minus = theta0;
                minus[j] -= eps;
                let fd = (positions(&plus)[i] - positions(&minus)[i]) / (2.0 * eps);
                let an = y.sp.column(j - 3).into_owned();
                assert!(
                    (fd - an).norm() < 1e-3 * (1.0 + fd.norm()),
                    "t {t}, unknown {j}: finite differences {fd:?}, variational {an:?}"
                );
            }
        }
    }
}
