//! Sessions: one per open trajectory, keyed by (court_id, trajectory_id), owned by the one stream task
//! that created them. Each stream holds its own [`StreamSessions`], so courts are isolated and the
//! per-point path takes no lock; the only state shared between streams is the atomic count of
//! sessions in all ([`SessionCounter`]) and the metrics. Time is tokio's clock, so expiry can be
//! tested under `tokio::time::pause()`.
use std::collections::{HashMap, VecDeque};
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use balltraj_predictor::bounce_predict::TablePlane;
use balltraj_predictor::intercept::Intercepts;
use balltraj_predictor::model::SeedModel;
use balltraj_predictor::rebound::{
    Advanced, BounceSetup, Continuation, advance_to, bounce_completed_by, carry_continuation,
    contact_pending, rebound_after_contact,
};
use balltraj_predictor::robust::{InputConditioner, InputError, Verdict};
use balltraj_predictor::{PredictError, PredictOptions, Prediction, WarmStart};
use balltraj_proto::v1;
use prost::bytes::BytesMut;
use tokio::time::Instant;

use crate::config::{Config, sample_count};
use crate::courts::Courts;
use crate::metrics::{CloseReason, Metrics};
use crate::registry::{RegistryError, RegistryHandle};
use crate::wire::{
    OptionDefaults, RobustFields, bounce_from_wire, encode_prediction_response,
    intercepts_from_wire, micros, options_from_wire, point_from_wire, prediction_to_wire,
    surface_from_wire,
};

/// Longest court or trajectory id accepted, bytes.
pub const MAX_ID_BYTES: usize = 256;
/// Closed trajectories one stream remembers (to answer ENDED / EXPIRED); the oldest are forgotten.
pub const REMEMBERED_CLOSED: usize = 4096;
/// Points a new session's buffer is sized for up front (it grows up to the per-trajectory limit).
pub const INITIAL_POINTS: usize = 512;

/// Why one request could not be used. Answered inline; the stream goes on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SessionError {
    #[error("{field} is {value}, not a finite number")]
    NonFinite { field: &'static str, value: f64 },
    #[error("t = {t} does not increase on the previous point's t = {previous}")]
    TimeNotIncreasing { t: f64, previous: f64 },
    #[error(transparent)]
    Unknown(#[from] RegistryError),
    #[error("the first point of trajectory `{trajectory_id}` has no ball_type")]
    MissingBallType { trajectory_id: String },
    #[error("trajectory `{trajectory_id}` was already ended on this stream")]
    Ended { trajectory_id: String },
    #[error("trajectory `{trajectory_id}` expired after more than {idle:?} without a request")]
    Expired {
        trajectory_id: String,
        idle: Duration,
    },
    #[error("court `{court_id}` already has {limit} open trajectories (--max-sessions-per-court)")]
    SessionsPerCourt { court_id: String, limit: usize },
    #[error("the server already has {limit} open trajectories (--max-sessions)")]
    SessionsInAll { limit: usize },
    #[error(
        "trajectory `{trajectory_id}` already has {limit} points (--max-points-per-trajectory)"
    )]
    PointsPerTrajectory { trajectory_id: String, limit: usize },
    #[error("{0}")]
    InvalidArgument(String),
    #[error("prediction failed: {0}")]
    PredictionFailed(#[from] PredictError),
}

/// Limits and defaults of sessions, taken from the [`Config`] once.
#[derive(Debug, Clone)]
pub struct SessionSettings {
    pub idle: Option<Duration>,
    pub max_per_court: usize,
    pub max_points: usize,
    pub options: OptionDefaults,
    /// Per-court bounce surfaces (`--courts`).
    pub courts: Arc<Courts>,
}

impl SessionSettings {
    /// The settings of `config` with the courts file already read.
    pub fn new(c: &Config, courts: Arc<Courts>) -> Self {
        Self {
            courts,
            ..Self::from(c)
        }
    }
}

impl From<&Config> for SessionSettings {
    fn from(c: &Config) -> Self {
        Self {
            courts: Arc::new(Courts::default()),
            idle: (!c.session_idle.is_zero()).then_some(c.session_idle),
            max_per_court: c.max_sessions_per_court,
            max_points: c.max_points_per_trajectory,
            options: OptionDefaults {
                method: c.default_method.method(),
                step: c.default_step,
                horizon: c.default_horizon,
                max_samples: c.max_samples,
            },
        }
    }
}

/// The fields of a trajectory's first request that hold for the whole trajectory.
#[derive(Debug, Clone, PartialEq)]
struct Fixed {
    landing_z: Option<f64>,
    model_version: String,
    options: Option<v1::PredictionOptions>,
    surface: Option<v1::Surface>,
}

impl Fixed {
    fn of(req: &v1::TrackRequest) -> Self {
        Self {
            landing_z: req.landing_z,
            model_version: req.model_version.clone(),
            options: req.options.clone(),
            surface: req.surface,
        }
    }

    /// The first field a later request sets to something else than the first request did (the
    /// version may also name the model the first one resolved to).
    fn differs(&self, req: &v1::TrackRequest, model: &SeedModel) -> Option<&'static str> {
        if req.landing_z.is_some() && req.landing_z != self.landing_z {
            Some("landing_z")
        } else if !req.model_version.is_empty()
            && req.model_version != self.model_version
            && req.model_version != model.version
        {
            Some("model_version")
        } else if req.options.is_some() && req.options != self.options {
            Some("options")
        } else if req.surface.is_some() && req.surface != self.surface {
            Some("surface")
        } else {
            None
        }
    }
}

/// The count of open sessions in all streams, bounded by `--max-sessions`.
#[derive(Debug)]
pub struct SessionCounter {
    open: AtomicUsize,
    max: usize,
}

impl SessionCounter {
    pub fn new(max: usize) -> Self {
        Self {
            open: AtomicUsize::new(0),
            max,
        }
    }

    pub fn open(&self) -> usize {
        self.open.load(Ordering::Relaxed)
    }

    fn try_acquire(self: &Arc<Self>, metrics: &Arc<Metrics>) -> Option<SessionPermit> {
        self.open
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < self.max).then_some(n + 1)
            })
            .ok()?;
        metrics.active_sessions.inc();
        Some(SessionPermit {
            counter: self.clone(),
            metrics: metrics.clone(),
        })
    }
}

/// One slot of [`SessionCounter`]; freed when its session is dropped, however that happens.
#[derive(Debug)]
struct SessionPermit {
    counter: Arc<SessionCounter>,
    metrics: Arc<Metrics>,
}

impl Drop for SessionPermit {
    fn drop(&mut self) {
        self.counter.open.fetch_sub(1, Ordering::AcqRel);
        self.metrics.active_sessions.dec();
    }
}

/// One open trajectory.
#[derive(Debug)]
pub struct Session {
    model: Arc<SeedModel>,
    ball_type: String,
    /// What the first point asked for, fixed for the trajectory: a later request may repeat it
    /// unchanged or leave it out ([`Fixed::differs`]).
    fixed: Fixed,
    /// Accepted points (outliers held out) on the trajectory's fitted frame clock, oldest first;
    /// pre-sized, bounded by `--max-points-per-trajectory` (`balltraj_predictor::robust`).
    input: InputConditioner,
    /// Whether the latest point was rejected as an outlier, and why (reused: no allocation per point).
    rejected: bool,
    rejection_reason: String,
    /// `prediction` is the successful prediction of the current accepted points.
    predicted: bool,
    warm: WarmStart,
    /// Reused by every update so the predictor's sample buffer keeps its capacity.
    prediction: Prediction,
    /// The surface and bounce model of this trajectory, and the prediction's continuation through the
    /// bounce (pre-sized: no allocation per point).
    bounce: BounceSetup,
    continuation: Continuation,
    /// The planes the first point asked to intercept and where each update's prediction crosses
    /// them (pre-sized: no allocation per point).
    intercepts: Intercepts,
    /// Where the latest prediction's points began (`flight_start`): a change is a flight change.
    segment_start: usize,
    /// How many points the latest prediction was fitted to (`Prediction.segment_points`): its
    /// flight's, less a latest point near a contact that waits out of the fit.
    fitted: usize,
    /// How many of its latest points wait out of that fit next to a contact
    /// (`Prediction.points_waiting`).
    waiting: usize,
    /// The continuation of the last prediction before the latest flight change, and its method:
    /// what serves while the flight after it warms up, and until its fit knows better
    /// ([`carry_over`], [`fit_knows_better`]).
    carried: Continuation,
    carried_method: balltraj_predictor::Method,
    /// The time of the point whose update kept `carried` (before its prediction).
    carried_t: f64,
    /// The latest answer is the carried flight (`Prediction.carried_through_bounce`).
    carrying: bool,
    /// The fit of the current flight after a bounce has answered: it knew better than the carried
    /// flight ([`fit_knows_better`]) and keeps answering for the rest of this flight.
    fit_serves: bool,
    /// The time the flight after the latest bounce observed on the surface begins (halfway
    /// between the point nearest the contact and the one after it), if the points show one.
    flight_start_t: Option<f64>,
    opts: PredictOptions,
    last_activity: Instant,
    _permit: SessionPermit,
}

impl Session {
    /// Validates and appends one point, then predicts from all points so far into `self.prediction`;
    /// returns the compute time so far, microseconds. A point that fails prediction is kept (later
    /// points may succeed).
    fn update(
        &mut self,
        point: &v1::Point,
        frame: Option<u64>,
        trajectory_id: &str,
        settings: &SessionSettings,
        started: Instant,
    ) -> Result<u32, SessionError> {
        let point = point_from_wire(point)?;
        if self.input.len() >= settings.max_points {
            return Err(SessionError::PointsPerTrajectory {
                trajectory_id: trajectory_id.to_owned(),
                limit: settings.max_points,
            });
        }
        self.rejection_reason.clear();
        self.rejected = false;
        let mut rejected = take_verdict(self.input.push(frame, point), &mut self.rejection_reason)?;
        // The first frame up again after a contact, a frame or more after the last one (a lost
        // frame), is far from the flight before: it begins the flight after the bounce.
        if rejected
            && let Some(at) = self.rebound_of_held()
            && self.input.begin_segment_with_held(at)
        {
            rejected = false;
            self.rejection_reason.clear();
        }
        self.rejected = rejected;
        // A rejected point leaves the points as they were: the last prediction stands (predicted again
        // only when there is none, so that a failure is answered as one).
        if !(rejected && self.predicted) {
            // After a flight change (a bounce on the surface, a hit) the prediction is of the
            // flight since: fitted to its points alone, from a cold start.
            if !rejected {
                let plane = self.plane();
                note_bounce(self.input.points(), &plane, &mut self.flight_start_t);
                // The latest point may be the one nearest a contact: what the prediction before it
                // said of the flight after the bounce is kept, to serve until the flight after the
                // bounce has points enough (copied into a buffer of its own: no allocation).
                // A prediction whose flight is about to touch down may have no flight after the
                // bounce any more: the one before it is kept then.
                if self.contact_pending() && self.predicted && !self.continuation.samples.is_empty()
                {
                    self.carried.copy_from(&self.continuation);
                    self.carried_method = self.prediction.method;
                    self.carried_t = self
                        .input
                        .points()
                        .last()
                        .map_or(f64::NEG_INFINITY, |p| p.t);
                }
            }
            let plane = self.plane();
            let flight = follow_flight(&mut self.input, &mut self.flight_start_t);
            let points = self.input.points();
            let start = flight.index;
            if start != self.segment_start {
                self.warm = WarmStart::default();
                self.segment_start = start;
                self.fit_serves = false;
            }
            self.warm.set_after_bounce(flight.after_bounce);
            self.predicted = false;
            self.continuation.clear();
            self.intercepts.bounced = start > 0;
            self.fitted = predict_flight(
                &self.model,
                &points[start..],
                &plane,
                &flight_options(&self.opts, flight.after_bounce),
                &self.bounce,
                &mut self.warm,
                &mut self.prediction,
                &mut self.continuation,
                &mut self.intercepts,
            )?;
            self.waiting = points.len() - start - self.fitted;
            // What was said just before this bounce (at one of the few points before it), not at an
            // earlier one.
            let fresh = points
                .get(start.saturating_sub(4))
                .is_some_and(|p| self.carried_t >= p.t);
            // Until the fit of the flight after the bounce knows better, the carried flight
            // answers; once it does, it answers for the rest of this flight.
            let warming = self.prediction.status == balltraj_predictor::PredictionStatus::WarmingUp;
            self.carrying = false;
            if flight.after_bounce
                && fresh
                && (warming
                    || !self.fit_serves
                        && !fit_knows_better(
                            &self.model,
                            &self.warm,
                            &flight_options(&self.opts, true),
                            points,
                            &self.carried,
                        ))
            {
                self.carrying = carry_over(
                    &self.opts,
                    &points[start..],
                    &self.carried,
                    self.carried_method,
                    &mut self.prediction,
                    &mut self.intercepts,
                );
                // The fit's own continuation through a next bounce is not the carried flight's.
                if self.carrying {
                    self.continuation.clear();
                }
            }
            if flight.after_bounce && !warming && !self.carrying {
                self.fit_serves = true;
            }
            // Every accepted point of the trajectory (`segment_points` says how many of them the
            // prediction was fitted to).
            self.prediction.points_used = self.input.len();
            self.predicted = true;
        }
        Ok(micros(started.elapsed()))
    }
}

impl Session {
    /// The plane a bounce of this trajectory is on: its surface, else its landing height.
    fn plane(&self) -> TablePlane {
        self.bounce
            .surface
            .unwrap_or_else(|| TablePlane::level(self.opts.landing_z))
    }

    /// Whether the point the conditioner just held as a false detection is the ball going up again
    /// from the trajectory's surface after the contact the latest accepted points show, and where
    /// the flight after it begins ([`held_is_rebound`]; the bounce must be on).
    fn rebound_of_held(&self) -> Option<usize> {
        self.bounce
            .bounce
            .and_then(|_| held_is_rebound(&self.input, &self.plane()))
    }

    /// Whether the latest accepted point may lie on either side of a contact with the trajectory's
    /// surface (`rebound::contact_pending`).
    fn contact_pending(&self) -> bool {
        let points = self.input.points();
        contact_pending(&points[points.len().saturating_sub(3)..], &self.plane())
    }
}

/// The options a flight is predicted with: the trajectory's, except that the flight after a bounce
/// seen on the surface (`after_bounce`) is predicted by physics when auto is asked for. Auto's
/// choice of method per look-ahead (the model's `[auto]` priors) was calibrated on flights before
/// their first bounce; after it, the seed's MLP is outside the states it was trained on, and on the
/// training folds of table tennis physics alone was the more accurate there (README, "Auto after
/// the bounce").
fn flight_options(opts: &PredictOptions, after_bounce: bool) -> PredictOptions {
    match opts.method {
        balltraj_predictor::Method::Auto if after_bounce => PredictOptions {
            method: balltraj_predictor::Method::Physics,
            ..*opts
        },
        _ => *opts,
    }
}

/// [`predict_with_bounce`] on the points of one flight (`segment`, since the latest flight change),
/// with a latest point near a contact with `plane` waiting out of the fit: a point there may be on
/// either side of the contact, and a fit through it follows neither flight. Until the next point
/// says which side it is on, the answer is the prediction without it, seen from it ([`hold_over`]),
/// when that prediction lands (else there is nothing to wait for, and it is fitted as any other).
/// Returns how many points the prediction was fitted to.
#[allow(clippy::too_many_arguments)]
fn predict_flight(
    model: &SeedModel,
    segment: &[balltraj_predictor::Point],
    plane: &TablePlane,
    opts: &PredictOptions,
    bounce: &BounceSetup,
    warm: &mut WarmStart,
    out: &mut Prediction,
    cont: &mut Continuation,
    intercepts: &mut Intercepts,
) -> Result<usize, SessionError> {
    let n = segment.len();
    if bounce.bounce.is_some() {
        // The latest `held` points wait, each of them near the contact (the second one only when
        // the prediction without the latest alone does not land: the two at the bottom of a
        // bounce seen between frames).
        for held in 1..=MAX_HELD {
            let pending = n >= held + HELD_FIT_MIN_POINTS
                && (n - held..n)
                    .all(|end| contact_pending(&segment[end.saturating_sub(2)..=end], plane));
            if !pending {
                break;
            }
            let before = &segment[..n - held];
            let predicted =
                predict_with_bounce(model, before, opts, bounce, warm, out, cont, intercepts);
            if predicted.is_ok() && out.landing.is_some() {
                hold_over(model, opts, segment, warm, out, cont, intercepts);
                return Ok(before.len());
            }
        }
    }
    predict_with_bounce(model, segment, opts, bounce, warm, out, cont, intercepts)?;
    Ok(segment.len())
}

/// Fewest points of a flight a prediction may be fitted to while its latest points wait out of the
/// fit near a contact ([`predict_flight`]).
const HELD_FIT_MIN_POINTS: usize = 2;
/// Most points near a contact that wait out of the fit at once ([`predict_flight`]).
const MAX_HELD: usize = 2;
/// How many of the latest accepted points are each looked at as the one completing a bounce
/// ([`note_bounce`]): the conditioner puts back at most 3 held points with the one that
/// makes them a new flight.
const BOUNCE_LOOKBACK: usize = 4;

/// The answer at a point near a contact that waits out of the fit (`segment`'s latest; `out` and
/// `cont` are the prediction from the points before it): that prediction seen from it
/// (`rebound::advance_to`), the intercepts found on it. When the predicted contact is already past,
/// the answer is the flight after it as that prediction continued it, with the spread of that
/// prediction's rebound, as while the flight after an observed bounce warms up.
fn hold_over(
    model: &SeedModel,
    opts: &PredictOptions,
    segment: &[balltraj_predictor::Point],
    warm: &WarmStart,
    out: &mut Prediction,
    cont: &mut Continuation,
    intercepts: &mut Intercepts,
) {
    let Some(last) = segment.last() else {
        return;
    };
    let contact = cont.contact;
    let advanced = advance_to(out, cont, last.t, opts.step, opts.horizon);
    if intercepts.planes.is_empty() {
        return;
    }
    match advanced {
        Advanced::BeforeContact => {
            intercepts.update(model, opts.method, segment, out, cont, warm);
        }
        Advanced::AfterContact => {
            intercepts.bounced = true;
            intercepts.update_carried(segment, out, contact.as_ref());
        }
    }
}

/// How far past the latest point the answer after a bounce compares the spreads of the fit of the
/// flight after it and of the carried flight ([`fit_knows_better`]), seconds: about the time from
/// a bounce to a strike on the rise after it. Chosen on the training flights (table tennis folds
/// 0-3, the simulated balls' training sets) among 0.1, 0.2, 0.3, 0.5 and 1 s (README, "The carried
/// flight after the bounce").
pub const FIT_COMPARED_AHEAD_S: f64 = 0.3;

/// Whether the fit of the flight after a bounce (`warm`'s, its method `opts.method`, latest point
/// `points`'s last) answers rather than the flight the prediction before the bounce carried
/// through it (`carried`, [`carry_over`]): once the position it states [`FIT_COMPARED_AHEAD_S`]
/// after the latest point is no less certain than the carried flight's there (the traces of their
/// position covariances; the carried one the rebound's spread in a straight line from the
/// contact). The first points after a bounce tell where the ball is better than the carried flight
/// does, but not yet where it is going. Both spreads are calibrated on the model's training
/// flights (`uncertainty_scale_after_bounce`; the rebound's spread). A fit or a carried flight that
/// states no spread: the fit answers.
fn fit_knows_better(
    model: &SeedModel,
    warm: &WarmStart,
    opts: &PredictOptions,
    points: &[balltraj_predictor::Point],
    carried: &Continuation,
) -> bool {
    let (Some(contact), Some(last)) = (carried.contact, points.last()) else {
        return true;
    };
    let Some(rebound) = contact.uncertainty else {
        return true;
    };
    let t = last.t + FIT_COMPARED_AHEAD_S;
    let Some(fit) = warm.state_covariance(model, opts.method, t) else {
        return true;
    };
    let carried_p = rebound.position_cov(t - contact.point.t).trace();
    let fit_p = fit[(0, 0)] + fit[(1, 1)] + fit[(2, 2)];
    // NaN on either side: the fit answers.
    fit_p.partial_cmp(&carried_p) != Some(std::cmp::Ordering::Greater)
}

/// While the flight after a bounce warms up (`segment`: its points, too few to fit), or while its
/// fit knows less than the flight before it did ([`fit_knows_better`]), the prediction is the
/// flight after the bounce as the last prediction before it continued it (`carried`,
/// `rebound::carry_continuation`), and the intercepts are found on it, with the spread of the
/// rebound that prediction stated (`Intercepts::update_carried`). Returns whether it answered so
/// (else `out` and `intercepts` are as they were).
fn carry_over(
    opts: &PredictOptions,
    segment: &[balltraj_predictor::Point],
    carried: &Continuation,
    method: balltraj_predictor::Method,
    out: &mut Prediction,
    intercepts: &mut Intercepts,
) -> bool {
    let Some(last) = segment.last() else {
        return false;
    };
    let carried_now = carry_continuation(carried, last.t, opts.step, opts.horizon, method, out);
    if carried_now && !intercepts.planes.is_empty() {
        intercepts.update_carried(segment, out, carried.contact.as_ref());
    }
    carried_now
}

/// Whether the point `input` just held as a false detection is the ball going up again from `plane`
/// after a contact its latest accepted points show (`rebound::rebound_after_contact`), and if so
/// where the flight after the bounce begins (an index into the accepted points; their count: at
/// the held point).
fn held_is_rebound(input: &InputConditioner, plane: &TablePlane) -> Option<usize> {
    let points = input.points();
    let held = input.held()?;
    let start_t = rebound_after_contact(&points[points.len().saturating_sub(3)..], &held, plane)?;
    Some(points.partition_point(|p| p.t < start_t))
}

/// Notes a bounce on `plane` that the latest accepted `points` show ([`bounce_completed_by`]):
/// `flight_start_t` becomes the time the flight after it begins, when all the points that show it
/// are on the current flight (begin at or after `flight_start_t`). Each of the latest few is looked
/// at as the one that completes it: points the conditioner held and then put back (a point just
/// after the bounce, a frame or more later, that the flight before did not explain) come in
/// together.
fn note_bounce(
    points: &[balltraj_predictor::Point],
    plane: &TablePlane,
    flight_start_t: &mut Option<f64>,
) {
    let n = points.len();
    for end in n.saturating_sub(BOUNCE_LOOKBACK - 1).max(1)..=n {
        let recent = &points[end.saturating_sub(4)..end];
        if let Some(seen) = bounce_completed_by(recent, plane)
            && flight_start_t.is_none_or(|t| seen.window_start_t >= t)
        {
            *flight_start_t = Some(seen.flight_start_t);
        }
    }
}

/// Where the flight to predict begins ([`flight_start`]); a flight after a bounce observed on the
/// surface begins a new segment of the conditioner's too, so that its outlier test no longer
/// extrapolates the flight before the bounce.
fn follow_flight(input: &mut InputConditioner, flight_start_t: &mut Option<f64>) -> FlightStart {
    let flight = flight_start(input.points(), input.segment_start(), flight_start_t);
    if flight.after_bounce {
        input.begin_segment_at(flight.index);
    }
    flight
}

/// Where the points of the flight to predict begin in a trajectory's accepted `points`: after the
/// latest flight change, the conditioner's (`segment_start`) or a bounce observed on the surface
/// (`bounce_t`, the time that flight begins; forgotten when no point is after it any more, as when
/// the conditioner took the trajectory's first points out again).
fn flight_start(
    points: &[balltraj_predictor::Point],
    segment_start: usize,
    bounce_t: &mut Option<f64>,
) -> FlightStart {
    let after_bounce = match *bounce_t {
        Some(t) => {
            let i = points.partition_point(|p| p.t < t);
            if i >= points.len() {
                *bounce_t = None;
                0
            } else {
                i
            }
        }
        None => 0,
    };
    let index = segment_start
        .max(after_bounce)
        .min(points.len().saturating_sub(1));
    FlightStart {
        index,
        after_bounce: index > 0 && index == after_bounce,
    }
}

/// Where the flight to predict begins ([`flight_start`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct FlightStart {
    /// The index of its first point.
    index: usize,
    /// It begins after a bounce observed on the surface (not the conditioner's flight change): the
    /// prediction before the bounce continued it, and that continuation may serve while it warms
    /// up.
    after_bounce: bool,
}

/// What the conditioner's verdict on a point means for its request: `Ok(true)` rejected as an
/// outlier (why, written to `reason`), `Ok(false)` accepted, or the error that refuses the point.
fn take_verdict(verdict: Verdict, reason: &mut String) -> Result<bool, SessionError> {
    match verdict {
        Verdict::Accepted { .. } => Ok(false),
        Verdict::Outlier {
            reason: why,
            distance,
            threshold,
        } => {
            use std::fmt::Write as _;
            let _ = write!(
                reason,
                "{why}: {distance:.3} m from the flight the recent points predict (threshold {threshold:.3} m)"
            );
            Ok(true)
        }
        Verdict::Invalid(InputError::TimeNotIncreasing { t, previous }) => {
            Err(SessionError::TimeNotIncreasing { t, previous })
        }
        Verdict::Invalid(e) => Err(SessionError::InvalidArgument(e.to_string())),
    }
}

/// A whole list of points (the unary `Predict`) after the input conditioner, as a Track stream's
/// points would be, one by one.
#[derive(Debug)]
pub struct Conditioned {
    /// The points kept, on the fitted clock.
    pub input: InputConditioner,
    /// Whether the last point given was rejected as an outlier, and why.
    pub last_rejected: bool,
    pub rejection_reason: String,
    /// When the flight after the latest bounce on the surface the points show begins, as a stream
    /// notes it point by point (`note_bounce`).
    pub flight_start_t: Option<f64>,
}

/// Conditions `points` (with their camera `frames`: none, or one per point) in order, noting the
/// bounces on `plane` they show and (`bounce_on`) taking the first frame up again after a contact
/// as a stream does; the first point the conditioner refuses refuses the whole list, naming its
/// index.
pub fn condition_points(
    points: &[v1::Point],
    frames: &[u64],
    plane: &TablePlane,
    bounce_on: bool,
) -> Result<Conditioned, SessionError> {
    if !frames.is_empty() && frames.len() != points.len() {
        return Err(SessionError::InvalidArgument(format!(
            "{} frames for {} points: give one frame per point, or none",
            frames.len(),
            points.len()
        )));
    }
    let mut out = Conditioned {
        input: InputConditioner::with_capacity(points.len()),
        last_rejected: false,
        rejection_reason: String::new(),
        flight_start_t: None,
    };
    for (i, p) in points.iter().enumerate() {
        let point = point_from_wire(p)?;
        out.rejection_reason.clear();
        out.last_rejected = take_verdict(
            out.input.push(frames.get(i).copied(), point),
            &mut out.rejection_reason,
        )
        .map_err(|e| match e {
            SessionError::InvalidArgument(m) => {
                SessionError::InvalidArgument(format!("point {i}: {m}"))
            }
            other => other,
        })?;
        if out.last_rejected
            && bounce_on
            && let Some(at) = held_is_rebound(&out.input, plane)
            && out.input.begin_segment_with_held(at)
        {
            out.last_rejected = false;
            out.rejection_reason.clear();
        }
        if !out.last_rejected {
            note_bounce(out.input.points(), plane, &mut out.flight_start_t);
            follow_flight(&mut out.input, &mut out.flight_start_t);
        }
    }
    Ok(out)
}

/// The model a request names (from the registry's current snapshot) and its prediction options:
/// a new trajectory's first point, or a `Predict` call.
fn model_and_options(
    registry: &RegistryHandle,
    ball_type: &str,
    model_version: &str,
    options: Option<&v1::PredictionOptions>,
    landing_z: Option<f64>,
    defaults: &OptionDefaults,
) -> Result<(Arc<SeedModel>, PredictOptions), SessionError> {
    let model = registry
        .current()
        .resolve(ball_type, model_version)?
        .clone();
    let opts = options_from_wire(options, landing_z, &model, defaults)?;
    Ok((model, opts))
}

/// Answers a unary `Predict`: the points conditioned as a Track stream's are
/// ([`condition_points`]), then one cold prediction with the request's options and surface.
/// `started` is when the call came in (its compute time counts from there).
pub fn answer_predict(
    req: &v1::PredictRequest,
    registry: &RegistryHandle,
    settings: &SessionSettings,
    started: Instant,
) -> Result<v1::PredictResponse, SessionError> {
    if req.ball_type.is_empty() {
        return Err(SessionError::MissingBallType {
            trajectory_id: "(Predict)".to_owned(),
        });
    }
    let max_points = settings.max_points;
    if req.points.is_empty() {
        return Err(SessionError::InvalidArgument("no points".to_owned()));
    }
    if req.points.len() > max_points {
        return Err(SessionError::PointsPerTrajectory {
            trajectory_id: "(Predict)".to_owned(),
            limit: max_points,
        });
    }
    let (model, opts) = model_and_options(
        registry,
        &req.ball_type,
        &req.model_version,
        req.options.as_ref(),
        req.landing_z,
        &settings.options,
    )?;
    let bounce = bounce_setup(
        req.surface.as_ref(),
        req.landing_z,
        None,
        req.options.as_ref(),
        &model,
    )?;
    let plane = bounce
        .surface
        .unwrap_or_else(|| TablePlane::level(opts.landing_z));
    // The same conditioner as a Track stream's: false detections left out, the clock steadied,
    // bounces on the surface noted.
    let mut conditioned =
        condition_points(&req.points, &req.frames, &plane, bounce.bounce.is_some())?;
    let points_rejected = req.points.len() - conditioned.input.len();
    // As a stream's: the points since the latest flight change (all of them before one).
    let flight = follow_flight(&mut conditioned.input, &mut conditioned.flight_start_t);
    let all = conditioned.input.points();
    let start = flight.index;
    let points = &all[start..];
    let mut intercepts = Intercepts::new(intercepts_from_wire(
        req.options.as_ref(),
        bounce.bounce.is_some(),
    )?);
    intercepts.bounced = start > 0;
    let mut out = Prediction::default();
    let mut continuation = Continuation::default();
    let mut warm = WarmStart::default();
    warm.set_after_bounce(flight.after_bounce);
    let fitted = predict_flight(
        &model,
        points,
        &plane,
        &flight_options(&opts, flight.after_bounce),
        &bounce,
        &mut warm,
        &mut out,
        &mut continuation,
        &mut intercepts,
    )?;
    let mut carrying = false;
    if flight.after_bounce {
        // As a stream's: the flight after the bounce as the prediction before it said, while
        // the flight after it warms up or its fit knows less ([`fit_knows_better`]).
        let mut before = Prediction::default();
        let mut carried = Continuation::default();
        // The answer at the point before the one nearest the contact (the last of them may be
        // after it), as a stream keeps it; or at the point before that one, when that answer was
        // already the flight after the contact.
        let mut predicted = Ok(0);
        for end in (start.saturating_sub(2)..start)
            .rev()
            .filter(|&end| end > 0)
        {
            predicted = predict_flight(
                &model,
                &all[..end],
                &plane,
                &opts,
                &bounce,
                &mut WarmStart::default(),
                &mut before,
                &mut carried,
                &mut Intercepts::default(),
            );
            if predicted.is_err() || !carried.samples.is_empty() {
                break;
            }
        }
        // A flight before the bounce that cannot be predicted leaves the answer as it is.
        let warming = out.status == balltraj_predictor::PredictionStatus::WarmingUp;
        if predicted.is_ok()
            && (warming
                || !fit_knows_better(
                    &model,
                    &warm,
                    &flight_options(&opts, true),
                    points,
                    &carried,
                ))
        {
            carrying = carry_over(
                &opts,
                points,
                &carried,
                before.method,
                &mut out,
                &mut intercepts,
            );
            if carrying {
                continuation.clear();
            }
        }
    }
    out.points_used = conditioned.input.len();
    let compute_us = micros(started.elapsed());
    let mut prediction =
        prediction_to_wire(&out, &continuation, &intercepts, &model, &opts, compute_us);
    prediction.segment_points = u32::try_from(fitted).unwrap_or(u32::MAX);
    prediction.points_waiting = u32::try_from(points.len() - fitted).unwrap_or(u32::MAX);
    prediction.carried_through_bounce = carrying;
    prediction.point_rejected = conditioned.last_rejected;
    prediction.rejection_reason = conditioned.rejection_reason;
    prediction.clock_period_s = conditioned.input.clock_period().unwrap_or(0.0);
    Ok(v1::PredictResponse {
        prediction: Some(prediction),
        points_rejected: u32::try_from(points_rejected).unwrap_or(u32::MAX),
    })
}

/// [`predict_guarded`] with the trajectory's surface and bounce: the method runs with the landing
/// lowered below a tilted surface, the first landing is put on the surface, the continuation
/// through the bounce is written to `continuation` (`balltraj_predictor::rebound`), and the
/// crossings of the trajectory's intercept planes to `intercepts` (cleared when the prediction
/// fails).
#[allow(clippy::too_many_arguments)]
pub fn predict_with_bounce(
    model: &SeedModel,
    points: &[balltraj_predictor::Point],
    opts: &PredictOptions,
    bounce: &BounceSetup,
    warm: &mut WarmStart,
    out: &mut Prediction,
    continuation: &mut Continuation,
    intercepts: &mut Intercepts,
) -> Result<(), SessionError> {
    intercepts.clear();
    let run = bounce.run_options(opts, points);
    predict_guarded(model, points, &run, warm, out)?;
    let finished = std::panic::catch_unwind(AssertUnwindSafe(|| {
        bounce.finish(model, opts, points, warm, out, continuation);
        if !intercepts.planes.is_empty() {
            intercepts.update(model, opts.method, points, out, continuation, warm);
        }
    }));
    if finished.is_err() {
        continuation.clear();
        intercepts.clear();
        return Err(SessionError::PredictionFailed(PredictError::Degenerate(
            "the bounce continuation panicked (a server bug)".to_owned(),
        )));
    }
    Ok(())
}

/// The surface of a new trajectory and whether its bounce is on. Precedence: the request's surface;
/// else the request's own landing_z (the level plane z = landing_z, exactly as before surfaces
/// existed); else the court's surface; else the model's; else the level plane z = the model's
/// default_landing_z (`None` here).
///
/// The kind of surface: the request's `options.surface_kind` (refused unless the model names it and
/// the bounce is on); else the court's kind where the model names it; else the model's own
/// surface. On another kind the bounce is [`BounceSetup::on_kind`]'s.
pub fn bounce_setup(
    surface: Option<&v1::Surface>,
    landing_z: Option<f64>,
    court: Option<&crate::courts::Court>,
    options: Option<&v1::PredictionOptions>,
    model: &SeedModel,
) -> Result<BounceSetup, SessionError> {
    let requested = surface.map(surface_from_wire).transpose()?;
    let bounce = bounce_from_wire(options, model)?;
    let asked_kind = options
        .map(|o| o.surface_kind.as_str())
        .filter(|k| !k.is_empty());
    let kind = match asked_kind {
        Some(name) => {
            let known = model.surfaces.get(name).ok_or_else(|| {
                let names: Vec<&str> = model.surfaces.keys().map(String::as_str).collect();
                // At most a kind name's length of what the client sent goes back.
                let shown: String = name
                    .chars()
                    .take(balltraj_predictor::model::MAX_SURFACE_KIND_LEN)
                    .collect();
                SessionError::InvalidArgument(format!(
                    "options.surface_kind `{}`{} is not a surface kind of model {}/{} (it names {})",
                    shown.escape_debug(),
                    if shown.len() < name.len() { "..." } else { "" },
                    model.ball_type,
                    model.version,
                    if names.is_empty() {
                        "none".to_owned()
                    } else {
                        names.join(", ")
                    }
                ))
            })?;
            if bounce.is_none() {
                return Err(SessionError::InvalidArgument(format!(
                    "options.surface_kind `{name}` is the surface the ball bounces on, but the bounce is off"
                )));
            }
            Some(*known)
        }
        None => court
            .and_then(|c| c.kind.as_deref())
            .and_then(|k| model.surfaces.get(k))
            .copied(),
    };
    let court = court.and_then(|c| c.plane);
    let default = model.bounce.and_then(|b| b.surface).map(|s| s.plane());
    let surface = match (requested, landing_z) {
        (Some(s), _) => Some(s),
        (None, Some(_)) => None,
        (None, None) => court.or(default),
    };
    // A model whose surface is level in reality takes gravity along the normal of the surface the
    // frame sees: the request's, else the court's, else its own (a request's landing_z alone says
    // where to stop, not how the frame is tilted).
    let level = model.bounce.is_some_and(|b| b.level_surface);
    let frame_plane = requested.or(court).or(default);
    let gravity = if level {
        balltraj_predictor::rebound::gravity_of_frame(frame_plane.as_ref())
    } else {
        PredictOptions::default().gravity
    };
    let setup = BounceSetup {
        surface,
        bounce,
        gravity,
        own_surface: true,
    };
    Ok(match kind {
        Some(k) => setup.on_kind(&k),
        None => setup,
    })
}

/// Runs the predictor; a panic in it (a bug) becomes a failed prediction and resets the warm start
/// instead of ending the stream.
pub fn predict_guarded(
    model: &SeedModel,
    points: &[balltraj_predictor::Point],
    opts: &PredictOptions,
    warm: &mut WarmStart,
    out: &mut Prediction,
) -> Result<(), SessionError> {
    let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| {
        balltraj_predictor::predict(model, points, opts, warm, out)
    }));
    match outcome {
        Ok(result) => result.map_err(SessionError::from),
        Err(_) => {
            *warm = WarmStart::default();
            *out = Prediction::default();
            Err(SessionError::PredictionFailed(PredictError::Degenerate(
                "the predictor panicked (a server bug)".to_owned(),
            )))
        }
    }
}

/// How a request was answered when it was not an error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reply {
    /// The whole response (a `TrackResponse` with this prediction) was appended, encoded, to the
    /// buffer given to [`StreamSessions::handle`]; `compute_us` is in it.
    Prediction {
        compute_us: u32,
    },
    Closed {
        points: u32,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Tomb {
    Ended,
    Expired,
}

/// Trajectories closed on this stream, remembered (bounded, oldest forgotten first) so that a late
/// point is told why its trajectory is gone.
#[derive(Debug, Default)]
struct ClosedTrajectories {
    by_court: HashMap<String, HashMap<String, Tomb>>,
    order: VecDeque<(String, String)>,
}

impl ClosedTrajectories {
    fn get(&self, court: &str, trajectory: &str) -> Option<Tomb> {
        self.by_court.get(court)?.get(trajectory).copied()
    }

    fn insert(&mut self, court: String, trajectory: String, tomb: Tomb) {
        if self.order.len() >= REMEMBERED_CLOSED
            && let Some((old_court, old_trajectory)) = self.order.pop_front()
            && let Some(map) = self.by_court.get_mut(&old_court)
        {
            map.remove(&old_trajectory);
            if map.is_empty() {
                self.by_court.remove(&old_court);
            }
        }
        let previous = self
            .by_court
            .entry(court.clone())
            .or_default()
            .insert(trajectory.clone(), tomb);
        if previous.is_none() {
            self.order.push_back((court, trajectory));
        }
    }
}

/// The sessions of one stream.
#[derive(Debug)]
pub struct StreamSessions {
    courts: HashMap<String, HashMap<String, Session>>,
    closed: ClosedTrajectories,
    settings: Arc<SessionSettings>,
    counter: Arc<SessionCounter>,
    metrics: Arc<Metrics>,
    next_sweep: Option<Instant>,
}

impl StreamSessions {
    pub fn new(
        settings: Arc<SessionSettings>,
        counter: Arc<SessionCounter>,
        metrics: Arc<Metrics>,
    ) -> Self {
        Self {
            courts: HashMap::new(),
            closed: ClosedTrajectories::default(),
            settings,
            counter,
            metrics,
            next_sweep: None,
        }
    }

    /// Open sessions of this stream.
    pub fn len(&self) -> usize {
        self.courts.values().map(HashMap::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.courts.values().all(HashMap::is_empty)
    }

    /// Answers one Track request. `now` is when it was received (its compute time counts from there).
    /// A prediction is appended to `out` as an encoded `TrackResponse` (echoing the request's ids and
    /// seq); other outcomes leave `out` as it was.
    pub fn handle(
        &mut self,
        req: &v1::TrackRequest,
        registry: &RegistryHandle,
        now: Instant,
        out: &mut BytesMut,
    ) -> Result<Reply, SessionError> {
        let court = req.court_id.as_str();
        let trajectory = req.trajectory_id.as_str();
        for (field, id) in [("court_id", court), ("trajectory_id", trajectory)] {
            if id.is_empty() {
                return Err(SessionError::InvalidArgument(format!("{field} is empty")));
            }
            if id.len() > MAX_ID_BYTES {
                return Err(SessionError::InvalidArgument(format!(
                    "{field} is longer than {MAX_ID_BYTES} bytes"
                )));
            }
        }
        self.sweep_if_due(now);

        let idle = self.settings.idle;
        let expired = self
            .get(court, trajectory)
            .is_some_and(|s| is_idle(s, idle, now));
        if expired {
            self.close(court, trajectory, CloseReason::Expired);
        }
        if self.get(court, trajectory).is_none() {
            match self.closed.get(court, trajectory) {
                Some(Tomb::Ended) => {
                    return Err(SessionError::Ended {
                        trajectory_id: trajectory.to_owned(),
                    });
                }
                Some(Tomb::Expired) => {
                    return Err(SessionError::Expired {
                        trajectory_id: trajectory.to_owned(),
                        idle: idle.unwrap_or_default(),
                    });
                }
                None => {}
            }
            let Some(point) = &req.point else {
                return Err(SessionError::InvalidArgument(if req.end {
                    format!("end for trajectory `{trajectory}`, which is not open")
                } else {
                    "request has neither a point nor end".to_owned()
                }));
            };
            self.open(req, point, registry, now)?;
        }

        let settings = &*self.settings;
        let Some(session) = self
            .courts
            .get_mut(court)
            .and_then(|m| m.get_mut(trajectory))
        else {
            // `open` succeeded just above or the session existed; kept as an error, not a panic.
            return Err(SessionError::InvalidArgument(format!(
                "trajectory `{trajectory}` is not open"
            )));
        };
        session.last_activity = now;
        let ball_type = req.ball_type.as_str();
        let result = match &req.point {
            // A request that names another ball than the trajectory's is refused, point or end alone:
            // it belongs to some other flight (a client's bug); `end` still closes below.
            _ if !ball_type.is_empty() && ball_type != session.ball_type => {
                Err(SessionError::InvalidArgument(format!(
                    "ball_type changed from `{}` to `{ball_type}` within trajectory `{trajectory}`",
                    session.ball_type
                )))
            }
            // The same for what the first point fixed: a change would otherwise be ignored.
            _ if let Some(field) = session.fixed.differs(req, &session.model) => {
                Err(SessionError::InvalidArgument(format!(
                    "{field} differs from what the first point of trajectory `{trajectory}` set; it is fixed for the trajectory (start a new one to change it)"
                )))
            }
            Some(point) => session
                .update(point, req.frame, trajectory, settings, now)
                .map(|compute_us| {
                    // False only on a sizing bug, answered correctly through prost all the same.
                    let _ = encode_prediction_response(
                        out,
                        court,
                        trajectory,
                        req.seq,
                        &session.prediction,
                        &session.continuation,
                        &session.intercepts,
                        &session.model,
                        &session.opts,
                        compute_us,
                        RobustFields {
                            point_rejected: session.rejected,
                            rejection_reason: &session.rejection_reason,
                            clock_period_s: session.input.clock_period().unwrap_or(0.0),
                            segment_points: u32::try_from(session.fitted).unwrap_or(u32::MAX),
                            points_waiting: u32::try_from(session.waiting).unwrap_or(u32::MAX),
                            carried_through_bounce: session.carrying,
                        },
                    );
                    Reply::Prediction { compute_us }
                }),
            None if req.end => Ok(Reply::Closed {
                points: u32::try_from(session.input.len() + session.input.rejected())
                    .unwrap_or(u32::MAX),
            }),
            None => Err(SessionError::InvalidArgument(
                "request has neither a point nor end".to_owned(),
            )),
        };
        // `end` closes the trajectory even when its last point was refused.
        if req.end {
            self.close(court, trajectory, CloseReason::Ended);
        }
        result
    }

    fn get(&self, court: &str, trajectory: &str) -> Option<&Session> {
        self.courts.get(court)?.get(trajectory)
    }

    /// Creates the session of a trajectory's first point, after checking everything that would make
    /// the first point useless (so that no session is left behind by a refused first point).
    fn open(
        &mut self,
        req: &v1::TrackRequest,
        point: &v1::Point,
        registry: &RegistryHandle,
        now: Instant,
    ) -> Result<(), SessionError> {
        if req.ball_type.is_empty() {
            return Err(SessionError::MissingBallType {
                trajectory_id: req.trajectory_id.clone(),
            });
        }
        point_from_wire(point)?;
        // The registry snapshot is read once per new trajectory; the session keeps its model.
        let (model, opts) = model_and_options(
            registry,
            &req.ball_type,
            &req.model_version,
            req.options.as_ref(),
            req.landing_z,
            &self.settings.options,
        )?;
        let bounce = bounce_setup(
            req.surface.as_ref(),
            req.landing_z,
            self.settings.courts.court(&req.court_id),
            req.options.as_ref(),
            &model,
        )?;
        let intercepts = Intercepts::new(intercepts_from_wire(
            req.options.as_ref(),
            bounce.bounce.is_some(),
        )?);
        let court_len = self
            .courts
            .get(req.court_id.as_str())
            .map_or(0, HashMap::len);
        if court_len >= self.settings.max_per_court {
            return Err(SessionError::SessionsPerCourt {
                court_id: req.court_id.clone(),
                limit: self.settings.max_per_court,
            });
        }
        let permit =
            self.counter
                .try_acquire(&self.metrics)
                .ok_or(SessionError::SessionsInAll {
                    limit: self.counter.max,
                })?;
        let session = Session {
            model,
            ball_type: req.ball_type.clone(),
            fixed: Fixed::of(req),
            input: InputConditioner::with_capacity(self.settings.max_points.min(INITIAL_POINTS)),
            rejected: false,
            rejection_reason: String::new(),
            predicted: false,
            warm: WarmStart::default(),
            // Sized once for the longest prediction these options allow (bounded by --max-samples),
            // so that a later, longer flight does not grow it on the hot path.
            prediction: Prediction {
                samples: Vec::with_capacity(sample_count(opts.horizon, opts.step) + 1),
                ..Prediction::default()
            },
            continuation: Continuation::with_capacity(if bounce.bounce.is_some() {
                sample_count(opts.horizon, opts.step) + 1
            } else {
                0
            }),
            bounce,
            intercepts,
            segment_start: 0,
            fitted: 0,
            waiting: 0,
            carried: Continuation::with_capacity(if bounce.bounce.is_some() {
                sample_count(opts.horizon, opts.step) + 1
            } else {
                0
            }),
            carried_method: opts.method,
            carried_t: f64::NEG_INFINITY,
            carrying: false,
            fit_serves: false,
            flight_start_t: None,
            opts,
            last_activity: now,
            _permit: permit,
        };
        self.courts
            .entry(req.court_id.clone())
            .or_default()
            .insert(req.trajectory_id.clone(), session);
        if self.next_sweep.is_none() {
            self.next_sweep = self.settings.idle.map(|idle| now + idle);
        }
        Ok(())
    }

    fn close(&mut self, court: &str, trajectory: &str, reason: CloseReason) {
        let Some(map) = self.courts.get_mut(court) else {
            return;
        };
        if map.remove(trajectory).is_none() {
            return;
        }
        if map.is_empty() {
            self.courts.remove(court);
        }
        let tomb = if reason == CloseReason::Expired {
            Tomb::Expired
        } else {
            Tomb::Ended
        };
        self.closed
            .insert(court.to_owned(), trajectory.to_owned(), tomb);
        self.metrics.session_closed(reason);
    }

    /// When the next sweep of idle sessions is due (None: no sessions or expiry off).
    pub fn next_sweep(&self) -> Option<Instant> {
        self.next_sweep
    }

    fn sweep_if_due(&mut self, now: Instant) {
        if self.next_sweep.is_some_and(|due| now >= due) {
            self.sweep(now);
        }
    }

    /// Drops every session idle longer than `--session-idle` (remembering it as expired) and
    /// schedules the next sweep at the earliest time another could expire.
    pub fn sweep(&mut self, now: Instant) {
        let Some(idle) = self.settings.idle else {
            self.next_sweep = None;
            return;
        };
        let mut expired = Vec::new();
        let mut earliest: Option<Instant> = None;
        for (court, map) in &self.courts {
            for (trajectory, session) in map {
                if is_idle(session, Some(idle), now) {
                    expired.push((court.clone(), trajectory.clone()));
                } else {
                    let last = session.last_activity;
                    earliest = Some(earliest.map_or(last, |e| e.min(last)));
                }
            }
        }
        for (court, trajectory) in expired {
            self.close(&court, &trajectory, CloseReason::Expired);
        }
        // A session idle exactly `idle` is not yet expired (strictly longer is); sweep just after.
        self.next_sweep = earliest.map(|e| e + idle + Duration::from_millis(1));
    }
}

impl Drop for StreamSessions {
    fn drop(&mut self) {
        let open = self.len() as u64;
        for _ in 0..open {
            self.metrics.session_closed(CloseReason::StreamClosed);
        }
    }
}

fn is_idle(session: &Session, idle: Option<Duration>, now: Instant) -> bool {
    idle.is_some_and(|idle| now.saturating_duration_since(session.last_activity) > idle)
}

#[cfg(test)]
mod tests {
    use super::*;
    use balltraj_predictor::bounce_predict::TablePlane;
    use balltraj_predictor::rebound::gravity_of_frame;

    fn shipped_table_tennis() -> SeedModel {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/table_tennis/1");
        let toml = std::fs::read_to_string(dir.join("model.toml")).expect("model.toml");
        let weights = std::fs::read(dir.join("weights.safetensors")).expect("weights");
        SeedModel::from_parts(&toml, &weights).expect("the shipped model loads")
    }

    /// The fit of the flight after a bounce answers once the position it states 0.3 s ahead is no
    /// less certain than the carried flight's there: a carried rebound known to a millimetre keeps
    /// answering, one known to a metre does not, and one that states no spread never does.
    #[test]
    fn the_fit_after_a_bounce_answers_once_it_knows_better_than_the_carried_flight() {
        use balltraj_predictor::rebound::{BounceContact, ReboundUncertainty};
        let model = shipped_table_tennis();
        let opts = PredictOptions {
            method: balltraj_predictor::Method::Physics,
            ..PredictOptions::default()
        };
        // Eight noisy frames (4 mm) of a ball rising from a bounce at 125 Hz.
        let points: Vec<balltraj_predictor::Point> = (0..8)
            .map(|i| {
                let t = 1.0 + f64::from(i) * 0.008;
                let wobble = if i % 2 == 0 { 0.004 } else { -0.004 };
                balltraj_predictor::Point::new(
                    t,
                    0.1 + wobble,
                    0.5 + 4.0 * (t - 1.0),
                    0.05 + 2.0 * (t - 1.0) - 4.9 * (t - 1.0).powi(2) + wobble,
                )
            })
            .collect();
        let mut warm = WarmStart::default();
        warm.set_after_bounce(true);
        let mut out = Prediction::default();
        balltraj_predictor::predict(&model, &points, &opts, &mut warm, &mut out).expect("a fit");
        let carried_with = |std: Option<f64>| {
            let zero = nalgebra::Vector3::zeros();
            Continuation {
                contact: Some(BounceContact {
                    point: balltraj_predictor::Point::new(0.99, 0.1, 0.46, 0.03),
                    vel_in: zero,
                    vel_out: zero,
                    spin_in: zero,
                    spin_out: zero,
                    source: balltraj_predictor::rebound::ContactSource::PhysicsFit,
                    plane: TablePlane::level(0.03),
                    uncertainty: std.map(|s| {
                        ReboundUncertainty::from_matrix(&(nalgebra::Matrix6::identity() * s * s))
                    }),
                }),
                ..Continuation::default()
            }
        };
        assert!(!fit_knows_better(
            &model,
            &warm,
            &opts,
            &points,
            &carried_with(Some(1e-3))
        ));
        assert!(fit_knows_better(
            &model,
            &warm,
            &opts,
            &points,
            &carried_with(Some(1.0))
        ));
        assert!(fit_knows_better(
            &model,
            &warm,
            &opts,
            &points,
            &carried_with(None)
        ));
        assert!(fit_knows_better(
            &model,
            &warm,
            &opts,
            &points,
            &Continuation::default()
        ));
        // No fit of its own (another method, or none yet): the fit answers, as before.
        let seed = PredictOptions {
            method: balltraj_predictor::Method::SeedFit,
            ..opts
        };
        assert!(fit_knows_better(
            &model,
            &warm,
            &seed,
            &points,
            &carried_with(Some(1e-3))
        ));
    }

    /// Auto predicts the flight after an observed bounce by physics; every other method, and auto
    /// before the bounce, as asked.
    #[test]
    fn the_flight_after_a_bounce_is_physicss_when_auto_is_asked() {
        use balltraj_predictor::Method;
        let with = |method| PredictOptions {
            method,
            step: 0.004,
            ..PredictOptions::default()
        };
        assert_eq!(
            flight_options(&with(Method::Auto), true),
            with(Method::Physics)
        );
        assert_eq!(
            flight_options(&with(Method::Auto), false),
            with(Method::Auto)
        );
        for m in [
            Method::SeedMlp,
            Method::SeedFit,
            Method::Physics,
            Method::Parabola,
        ] {
            assert_eq!(flight_options(&with(m), true), with(m));
        }
    }

    /// With `level_surface`, gravity follows the surface the frame sees (the request's, else the
    /// court's, else the model's) even where the request's landing_z decides where to stop; without
    /// it, gravity is straight down.
    #[test]
    fn gravity_follows_the_frames_surface_when_the_model_declares_it_level() {
        let model = shipped_table_tennis();
        let b = model.bounce.expect("a [bounce]");
        assert!(b.level_surface, "table_tennis/1 declares its table level");
        let own = b.surface.expect("a surface").plane();
        let court = TablePlane {
            a: 0.0,
            b: 0.02,
            c: 0.0,
        };
        let tilted = v1::Surface {
            z0: 0.1,
            slope_x: 0.0,
            slope_y: -0.03,
        };
        let level = v1::Surface {
            z0: 0.1,
            slope_x: 0.0,
            slope_y: 0.0,
        };
        let g = |s: Option<&v1::Surface>, lz: Option<f64>, c: Option<TablePlane>, m: &SeedModel| {
            let court = c.map(|plane| crate::courts::Court {
                plane: Some(plane),
                kind: None,
            });
            bounce_setup(s, lz, court.as_ref(), None, m)
                .expect("setup")
                .gravity
        };
        assert_eq!(g(None, None, None, &model), gravity_of_frame(Some(&own)));
        assert_eq!(
            g(None, Some(0.02), None, &model),
            gravity_of_frame(Some(&own))
        );
        assert_eq!(
            g(None, Some(0.02), Some(court), &model),
            gravity_of_frame(Some(&court))
        );
        let requested = surface_from_wire(&tilted).unwrap();
        assert_eq!(
            g(Some(&tilted), None, Some(court), &model),
            gravity_of_frame(Some(&requested))
        );
        assert_eq!(
            g(Some(&level), None, Some(court), &model),
            PredictOptions::default().gravity
        );
        // Without level_surface: straight down whatever the surface.
        let mut plain = model.clone();
        if let Some(b) = plain.bounce.as_mut() {
            b.level_surface = false;
        }
        assert_eq!(
            g(None, None, Some(court), &plain),
            PredictOptions::default().gravity
        );
        assert_eq!(
            g(Some(&tilted), None, None, &plain),
            PredictOptions::default().gravity
        );
    }

    fn shipped(ball: &str) -> SeedModel {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../models")
            .join(ball)
            .join("1");
        let toml = std::fs::read_to_string(dir.join("model.toml")).expect("model.toml");
        let weights = std::fs::read(dir.join("weights.safetensors")).expect("weights");
        SeedModel::from_parts(&toml, &weights).expect("the shipped model loads")
    }

    /// A surface kind the model names serves the bounce by the physical impulse with its constants
    /// and no learned correction; asked by the request, or by the court where the model names it.
    /// An unknown kind, or a kind with the bounce off, is refused by name; a court's kind the model
    /// does not name leaves the model's own surface.
    #[test]
    fn a_surface_kind_bounces_with_its_own_constants() {
        let tennis = shipped("tennis");
        let clay = tennis.surfaces["clay"];
        let own = tennis.bounce.expect("a bounce model");
        let options = |kind: &str, bounce: Option<bool>| v1::PredictionOptions {
            surface_kind: kind.to_owned(),
            bounce,
            ..Default::default()
        };
        let plain = bounce_setup(None, None, None, None, &tennis).expect("setup");
        assert!(plain.own_surface);
        assert_eq!(plain.bounce, Some(own));
        let asked =
            bounce_setup(None, None, None, Some(&options("clay", None)), &tennis).expect("setup");
        assert!(!asked.own_surface);
        let b = asked.bounce.expect("the bounce on");
        assert_eq!(
            (b.restitution, b.friction),
            (clay.restitution, clay.friction)
        );
        assert_eq!((b.radius, b.drag_k, b.map), (own.radius, own.drag_k, None));
        // The court's kind, and the request's over it.
        let court = crate::courts::Court {
            plane: None,
            kind: Some("grass".to_owned()),
        };
        let on_court = bounce_setup(None, None, Some(&court), None, &tennis).expect("setup");
        assert_eq!(
            on_court.bounce.map(|b| b.friction),
            Some(tennis.surfaces["grass"].friction)
        );
        let both = bounce_setup(
            None,
            None,
            Some(&court),
            Some(&options("clay", None)),
            &tennis,
        )
        .expect("setup");
        assert_eq!(both.bounce.map(|b| b.friction), Some(clay.friction));
        // Table tennis names no grass: the court's kind leaves its own bounce, map and correction.
        let tt = shipped_table_tennis();
        let tt_court = bounce_setup(None, None, Some(&court), None, &tt).expect("setup");
        assert!(tt_court.own_surface && tt_court.bounce == tt.bounce);
        // Refused by name.
        let e = bounce_setup(None, None, None, Some(&options("ice", None)), &tennis).unwrap_err();
        assert!(
            e.to_string()
                .contains("`ice` is not a surface kind of model tennis/1 (it names clay, grass)"),
            "{e}"
        );
        let long = "x".repeat(100_000);
        let e = bounce_setup(None, None, None, Some(&options(&long, None)), &tennis).unwrap_err();
        assert!(e.to_string().len() < 300, "{} bytes", e.to_string().len());
        let e = bounce_setup(None, None, None, Some(&options("grass", None)), &tt).unwrap_err();
        assert!(e.to_string().contains("(it names none)"), "{e}");
        let e = bounce_setup(
            None,
            None,
            None,
            Some(&options("clay", Some(false))),
            &tennis,
        )
        .unwrap_err();
        assert!(e.to_string().contains("the bounce is off"), "{e}");
    }
}
