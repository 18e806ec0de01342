//! The served bounce: continues a prediction (any method) through its first contact with a surface
//! plane of any tilt, to the second contact or the horizon. Owns the surface checks, the first landing
//! on a tilted plane, the state at contact (from the physics fit of the update when there is one, else
//! from the predicted samples and the model's Magnus prior), the bounce (`bounce_predict::
//! bounce_on_plane`: Garwin's impulse in the plane's axes, or the model's learned linear bounce map
//! in the contact's axes when `[bounce.map]` is present) and the post-bounce flight
//! (`physics::rk4_step`: gravity, drag, Magnus, spin decay). Beyond the seed paper (its Sec. 7 stops
//! at the landing). Pure: no I/O, and no allocation once the caller's buffers have their capacity.
use nalgebra::{Rotation3, SVector, Vector3};

use crate::bounce_predict::{
    BounceError, BounceModel, Ridge, SpinState, TablePlane, bounce_on_plane, landing_after,
};
use crate::model::{BounceMap, BounceParams, SeedModel, SpinIn};
use crate::physics::bounce::Surface;
use crate::physics::{Aero, BallState, rk4_step_in};
use crate::rebound_correction::{CorrectionInput, Observed, ReboundCorrection};
use crate::seed::MAX_COORDINATE;
use crate::{Landing, Point, PredictOptions, Prediction, WarmStart};

/// Steepest surface accepted: slope_x^2 + slope_y^2 <= 1 (45 degrees). A steeper "floor" is a wall,
/// and the plane z = f(x, y) cannot describe a vertical one.
pub const MAX_SLOPE: f64 = 1.0;
/// How far below the surface (at the latest point) a method's samples are run when the surface is
/// tilted, metres, plus `SURFACE_REACH` times its slope: so that they cross the plane wherever the ball
/// lands within that horizontal reach. Samples past the crossing are dropped.
pub const SURFACE_MARGIN: f64 = 0.1;
/// Horizontal reach over which a tilted surface is assumed to fall away (metres).
pub const SURFACE_REACH: f64 = 10.0;
/// Largest RK4 step of the post-bounce flight (and of the fit's flight to the first contact),
/// seconds: on the served 5 ms grid one step spans two samples, the one between on the step's
/// Hermite interpolant. Against RK4 at 0.1 ms, RK4 steps of 10 ms stay within 0.2 micrometres over a
/// 2 s flight of hard-hit table-tennis, badminton, tennis and pickleball balls (20 ms: 2.4
/// micrometres); the test `post_bounce_flight_matches_a_fine_integration` holds the served samples to
/// 1 micrometre and the second landing to 1 microsecond.
pub const MAX_STEP: f64 = 0.01;

/// Why a surface plane is refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum SurfaceError {
    #[error("surface.{field} is {value}, not a finite number")]
    NonFinite { field: &'static str, value: f64 },
    #[error("surface.z0 is {0} m, beyond ±{MAX_COORDINATE} m")]
    OutOfRange(f64),
    #[error(
        "surface is tilted more than 45 degrees (slope_x {slope_x}, slope_y {slope_y}: slope_x^2 + slope_y^2 must be <= 1)"
    )]
    TooSteep { slope_x: f64, slope_y: f64 },
}

/// Checks a surface plane: finite, within range, tilted at most 45 degrees.
pub fn validate_surface(plane: &TablePlane) -> Result<(), SurfaceError> {
    for (field, value) in [("z0", plane.a), ("slope_x", plane.b), ("slope_y", plane.c)] {
        if !value.is_finite() {
            return Err(SurfaceError::NonFinite { field, value });
        }
    }
    if plane.a.abs() > MAX_COORDINATE {
        return Err(SurfaceError::OutOfRange(plane.a));
    }
    if plane.b * plane.b + plane.c * plane.c > MAX_SLOPE * MAX_SLOPE {
        return Err(SurfaceError::TooSteep {
            slope_x: plane.b,
            slope_y: plane.c,
        });
    }
    Ok(())
}

/// The landing height to run a method with when `plane` is in force and `last` is the latest point:
/// below the plane wherever the ball can land (see [`SURFACE_MARGIN`]). For a level plane, the plane.
pub fn search_landing_z(plane: &TablePlane, last: &Point) -> f64 {
    let slope = plane.b.hypot(plane.c);
    if slope == 0.0 {
        return plane.a;
    }
    plane.z_at(last.x, last.y) - SURFACE_MARGIN - slope * SURFACE_REACH
}

/// Cuts `pred` (sampled down to [`search_landing_z`] after the latest point `last`) at its first
/// downward crossing of `plane` (from `last` on: a ball less than a step from the plane meets it
/// before the first sample): the samples end with the contact, `landing` is the contact (time from
/// `last`). Without a crossing the landing is `None` and the samples are left as the method wrote
/// them. Returns the velocity at the contact by finite differences of the samples (before they are
/// cut). No allocation.
pub fn land_on_surface(
    plane: &TablePlane,
    last: &Point,
    pred: &mut Prediction,
) -> Option<Vector3<f64>> {
    let Some(contact) = landing_after(last, &pred.samples, plane) else {
        pred.landing = None;
        return None;
    };
    let keep = pred.samples.partition_point(|p| p.t < contact.t);
    pred.samples.truncate(keep);
    let point = Point::new(contact.t, contact.pos.x, contact.pos.y, contact.pos.z);
    pred.samples.push(point);
    pred.landing = Some(Landing {
        point,
        time_to_landing: contact.t - last.t,
        uncertainty: None,
    });
    Some(contact.vel)
}

/// Least vertical speed, m/s, into and out of an observed contact ([`observed_bounce`]): a ball
/// rolling or resting on the surface, whose height only jitters with the cameras' noise, has no
/// bounce.
pub const OBSERVED_BOUNCE_MIN_SPEED: f64 = 0.3;

/// Height above the surface, metres, within which the point nearest an observed contact must lie
/// beyond one frame's fall ([`observed_bounce`]): the surface's own error and the ball's size.
pub const OBSERVED_BOUNCE_MARGIN_M: f64 = 0.03;

/// Whether the latest observed point `b` may be the one nearest a contact with `plane` (the ball
/// came down to it from `a` as [`observed_bounce`] asks): the point before it is the last surely
/// before the contact.
pub fn near_contact(a: &Point, b: &Point, plane: &TablePlane) -> bool {
    let h = |p: &Point| plane.distance(&Vector3::new(p.x, p.y, p.z));
    let dt = b.t - a.t;
    if dt.is_nan() || dt <= 0.0 {
        return false;
    }
    let v_in = (h(b) - h(a)) / dt;
    v_in <= -OBSERVED_BOUNCE_MIN_SPEED && h(b) <= OBSERVED_BOUNCE_MARGIN_M + v_in.abs() * dt
}

/// Whether the ball bounced on `plane` at the middle one of three consecutive observed points: it
/// came down to it (height above the plane falling at `OBSERVED_BOUNCE_MIN_SPEED` or more), the
/// middle point lies within one frame's fall of the plane (plus [`OBSERVED_BOUNCE_MARGIN_M`]), and
/// the ball went up again as fast. The flight after that point is another flight: a prediction
/// fitted across it follows neither.
pub fn observed_bounce(a: &Point, b: &Point, c: &Point, plane: &TablePlane) -> bool {
    let h = |p: &Point| plane.distance(&Vector3::new(p.x, p.y, p.z));
    let (ha, hb, hc) = (h(a), h(b), h(c));
    let (dt_in, dt_out) = (b.t - a.t, c.t - b.t);
    if !(dt_in > 0.0 && dt_out > 0.0) {
        return false;
    }
    let (v_in, v_out) = ((hb - ha) / dt_in, (hc - hb) / dt_out);
    v_in <= -OBSERVED_BOUNCE_MIN_SPEED
        && v_out >= OBSERVED_BOUNCE_MIN_SPEED
        && hb <= OBSERVED_BOUNCE_MARGIN_M + v_in.abs().max(v_out) * dt_in.max(dt_out)
}

/// Whether the ball came down to `plane` at the four consecutive observed points `a`, `b`, `c`, `d`
/// and bounced between `b` and `c`: the bounce seen between two frames, neither of them at the
/// contact, so that the ball moves little between them. `a` to `b` comes down and `c` to `d` goes
/// up at [`OBSERVED_BOUNCE_MIN_SPEED`] or more, and `b` and `c` both lie within one frame's fall of
/// the plane (plus [`OBSERVED_BOUNCE_MARGIN_M`]). The flight after the bounce begins at `c`.
pub fn observed_bounce_between(
    a: &Point,
    b: &Point,
    c: &Point,
    d: &Point,
    plane: &TablePlane,
) -> bool {
    let h = |p: &Point| plane.distance(&Vector3::new(p.x, p.y, p.z));
    let (dt_in, dt_mid, dt_out) = (b.t - a.t, c.t - b.t, d.t - c.t);
    if !(dt_in > 0.0 && dt_mid > 0.0 && dt_out > 0.0) {
        return false;
    }
    let (v_in, v_out) = ((h(b) - h(a)) / dt_in, (h(d) - h(c)) / dt_out);
    let reach = OBSERVED_BOUNCE_MARGIN_M + v_in.abs().max(v_out) * dt_in.max(dt_out).max(dt_mid);
    v_in <= -OBSERVED_BOUNCE_MIN_SPEED
        && v_out >= OBSERVED_BOUNCE_MIN_SPEED
        && h(b) <= reach
        && h(c) <= reach
}

/// A bounce on the surface that a trajectory's latest observed point completes
/// ([`bounce_completed_by`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeenBounce {
    /// When the flight after it begins: halfway between the last point before the contact and the
    /// first after it.
    pub flight_start_t: f64,
    /// The time of the first of the points that show it.
    pub window_start_t: f64,
}

/// The bounce on `plane` that the latest of `recent` (accepted points, oldest first) completes, if
/// any: three points through a contact at the middle one ([`observed_bounce`]: the flight after it
/// begins at the latest point), else four with the contact between the middle two
/// ([`observed_bounce_between`]: it begins at the one before the latest).
pub fn bounce_completed_by(recent: &[Point], plane: &TablePlane) -> Option<SeenBounce> {
    let mid = |p: &Point, q: &Point| 0.5 * (p.t + q.t);
    if let [.., a, b, c] = recent
        && observed_bounce(a, b, c, plane)
    {
        return Some(SeenBounce {
            flight_start_t: mid(b, c),
            window_start_t: a.t,
        });
    }
    if let [.., a, b, c, d] = recent
        && observed_bounce_between(a, b, c, d, plane)
    {
        return Some(SeenBounce {
            flight_start_t: mid(b, c),
            window_start_t: a.t,
        });
    }
    None
}

/// Whether the latest of `recent` (a flight's accepted points, oldest first) may lie on either side
/// of a contact with `plane`, so that a fit through it may follow neither the flight before the
/// contact nor the one after it: the ball came down to it ([`near_contact`]), or came down to the
/// point before it and it lies as near the plane, within one more frame's fall or
/// [`OBSERVED_BOUNCE_MARGIN_M`] of that point (the two points at the bottom of a bounce seen between
/// frames, [`observed_bounce_between`]).
pub fn contact_pending(recent: &[Point], plane: &TablePlane) -> bool {
    let h = |p: &Point| plane.distance(&Vector3::new(p.x, p.y, p.z));
    match recent {
        [.., a, b, c] => {
            near_contact(b, c, plane)
                || (near_contact(a, b, plane) && {
                    let v_in = (h(b) - h(a)) / (b.t - a.t);
                    let fall = OBSERVED_BOUNCE_MARGIN_M + v_in.abs() * (c.t - b.t);
                    h(c) <= fall.max(h(b).max(0.0) + OBSERVED_BOUNCE_MARGIN_M)
                })
        }
        [.., b, c] => near_contact(b, c, plane),
        _ => false,
    }
}

/// Whether `candidate`, a point after the accepted `recent` ones (oldest first) that the flight
/// before does not explain, is the ball going up again from `plane`, and if so when the flight
/// after the bounce begins (as [`bounce_completed_by`] says: before `candidate`, or before the
/// latest of `recent` when the two at the bottom straddle the contact). The latest of `recent` is
/// near a contact ([`contact_pending`]), `candidate` completes a bounce there, and it is no higher
/// above the plane than the ball, rebounding no faster than it came down, can be by then (plus
/// [`OBSERVED_BOUNCE_MARGIN_M`]). A frame lost just after the contact leaves the next one well
/// above the plane, far from where the flight before would be.
pub fn rebound_after_contact(
    recent: &[Point],
    candidate: &Point,
    plane: &TablePlane,
) -> Option<f64> {
    let h = |p: &Point| plane.distance(&Vector3::new(p.x, p.y, p.z));
    let n = recent.len();
    let last = recent.last()?;
    if n < 2 || !contact_pending(&recent[n.saturating_sub(3)..], plane) {
        return None;
    }
    let mut window = [*last; 4];
    let tail = &recent[n.saturating_sub(3)..];
    window[..tail.len()].copy_from_slice(tail);
    window[tail.len()] = *candidate;
    let window = &window[..=tail.len()];
    let seen = bounce_completed_by(window, plane)?;
    // The fastest fall into the contact among the latest points.
    let v_down = tail
        .windows(2)
        .map(|w| (h(&w[0]) - h(&w[1])) / (w[1].t - w[0].t))
        .fold(0.0_f64, f64::max);
    (h(candidate) <= OBSERVED_BOUNCE_MARGIN_M + v_down * (candidate.t - last.t))
        .then_some(seen.flight_start_t)
}

/// `samples` (a prediction's, or a continuation's, on a grid `step` apart) sampled anew every
/// `step` after `now`, in place: linearly between them, within their span and the `horizon`. The
/// samples' grid must be at most as late as the new one (it is made from an earlier point, or its
/// first is the contact the new grid starts after); where it is not, the samples end early rather
/// than read one already overwritten.
fn resample_after(samples: &mut Vec<Point>, now: f64, step: f64, horizon: f64) {
    let (Some(first), Some(end)) = (samples.first().copied(), samples.last().copied()) else {
        return;
    };
    let n = samples.len();
    let (mut written, mut i, mut k) = (0usize, 0usize, 1.0);
    loop {
        let t = now + k * step;
        if t > end.t + 1e-12 || k * step > horizon + 1e-12 {
            break;
        }
        k += 1.0;
        if t < first.t {
            continue;
        }
        // The last sample at or before t: never one already overwritten (written <= i).
        while i + 1 < n && samples[i + 1].t <= t {
            i += 1;
        }
        if i < written {
            break;
        }
        let a = samples[i];
        let p = match samples.get(i + 1) {
            Some(b) if b.t > a.t => {
                let w = (t - a.t) / (b.t - a.t);
                Point::new(
                    t,
                    a.x + w * (b.x - a.x),
                    a.y + w * (b.y - a.y),
                    a.z + w * (b.z - a.z),
                )
            }
            // On the last sample (to rounding).
            _ if (t - a.t).abs() <= 1e-12 => Point::new(t, a.x, a.y, a.z),
            _ => break,
        };
        samples[written] = p;
        written += 1;
    }
    samples.truncate(written);
}

/// What the flight after a bounce becomes when the prediction that continued it is seen from the
/// later point at `now`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Advanced {
    /// The contact is still ahead (or the prediction has none): the samples are the flight to it.
    BeforeContact,
    /// The contact is past: the samples are the flight after it, up to its second contact.
    AfterContact,
}

/// `out` and its continuation `cont`, predicted from the points up to an earlier one, as the answer
/// at the later point at `now` (a point near a contact, left out of the fit until the next point
/// says on which side of the contact it lies): the samples sampled anew every `step` after `now`,
/// the times to the landings from `now`. When the predicted contact is at or before `now`, the
/// answer is the flight after it ([`carry_continuation`]) and `cont` is emptied; when that flight
/// does not reach a step past `now` either, the answer is warming up, with no samples. No
/// allocation.
pub fn advance_to(
    out: &mut Prediction,
    cont: &mut Continuation,
    now: f64,
    step: f64,
    horizon: f64,
) -> Advanced {
    if out.status == crate::PredictionStatus::WarmingUp || step.is_nan() || step <= 0.0 {
        return Advanced::BeforeContact;
    }
    match out.landing {
        Some(landing) if landing.point.t <= now => {
            carry_continuation(cont, now, step, horizon, out.method, out);
            // Left as it was when the flight after the contact does not reach a step past `now`.
            let carried = out.landing.is_none_or(|l| l.point.t > now)
                && out.samples.first().is_some_and(|s| s.t > now);
            if !carried {
                out.status = crate::PredictionStatus::WarmingUp;
                out.samples.clear();
                out.landing = None;
            }
            cont.clear();
            Advanced::AfterContact
        }
        landing => {
            // The samples end with the contact that ends the flight; it stays their end.
            let end = out.samples.last().copied();
            resample_after(&mut out.samples, now, step, horizon);
            if let (Some(l), Some(end)) = (landing, end)
                && out.samples.last().is_none_or(|s| s.t < end.t)
                && (end.t - l.point.t).abs() <= 1e-9
                && end.t - now <= horizon
            {
                out.samples.push(end);
            }
            if let Some(l) = out.landing.as_mut() {
                l.time_to_landing = l.point.t - now;
            }
            if let Some(l) = cont.second_landing.as_mut() {
                l.time_to_landing = l.point.t - now;
            }
            // The continuation bounces on the surface, which may lie above the landing plane the
            // request asked for (its landing_z): its contact, and a second one, can then come
            // before the prediction's landing. A second contact at or before `now` is past, not
            // a landing to come.
            if cont.second_landing.is_some_and(|l| l.point.t <= now) {
                cont.second_landing = None;
            }
            Advanced::BeforeContact
        }
    }
}

/// The prediction while the flight after an observed bounce warms up (too few of its points to fit
/// yet): the flight after the bounce as the last prediction before it continued it, `carried` (its
/// contact, then its samples to the second contact), sampled anew every `step` after the latest
/// point `last_t` (linearly between its samples, within its span and the `horizon`), with its
/// second landing as the landing, from `method`; returns whether it wrote `out`. `out` is left as it is when the
/// carried flight reaches past `last_t` by less than a step, or when it begins (its contact) more
/// than a step after `last_t`: the bounce then came before the contact that prediction expected,
/// so it says nothing of the flight from `last_t` to there (its samples would start late, and a
/// crossing would be looked for on the chord across the gap). No allocation when `out.samples`
/// has room.
pub fn carry_continuation(
    carried: &Continuation,
    last_t: f64,
    step: f64,
    horizon: f64,
    method: crate::Method,
    out: &mut Prediction,
) -> bool {
    let (Some(first), Some(end)) = (carried.samples.first(), carried.samples.last()) else {
        return false;
    };
    if step.is_nan() || step <= 0.0 || end.t < last_t + step || first.t > last_t + step + 1e-12 {
        return false;
    }
    out.samples.clear();
    let mut k = 1.0;
    let mut i = 0;
    loop {
        let t = last_t + k * step;
        if t > end.t + 1e-12 || k * step > horizon + 1e-12 {
            break;
        }
        k += 1.0;
        if t < first.t {
            continue;
        }
        while carried.samples.get(i + 1).is_some_and(|b| b.t < t) {
            i += 1;
        }
        let (Some(a), Some(b)) = (carried.samples.get(i), carried.samples.get(i + 1)) else {
            break;
        };
        let w = if b.t > a.t {
            (t - a.t) / (b.t - a.t)
        } else {
            1.0
        };
        out.samples.push(Point::new(
            t,
            a.x + w * (b.x - a.x),
            a.y + w * (b.y - a.y),
            a.z + w * (b.z - a.z),
        ));
    }
    // Ending, as a prediction's samples do, with the contact that ends the flight.
    if carried.second_landing.is_some()
        && out.samples.last().is_some_and(|l| l.t < end.t)
        && end.t - last_t <= horizon
    {
        out.samples.push(*end);
    }
    if out.samples.is_empty() {
        return false;
    }
    out.status = crate::PredictionStatus::Ok;
    out.method = method;
    out.constants = crate::FittedConstants::default();
    out.landing = carried
        .second_landing
        .filter(|l| l.point.t > last_t && l.point.t - last_t <= horizon)
        .map(|l| Landing {
            time_to_landing: l.point.t - last_t,
            ..l
        });
    true
}

/// What one trajectory (or Predict call) serves of the bounce: the surface in force (the request's,
/// the court's or the model's; `None`: the plane z = landing_z, as before) and the bounce model when
/// the bounce is on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BounceSetup {
    pub surface: Option<TablePlane>,
    pub bounce: Option<BounceParams>,
    /// Gravity in world axes, m/s^2 ([`gravity_of_frame`]): what the method and the flight after
    /// the bounce are run with.
    pub gravity: [f64; 3],
    /// The bounce is on the model's own surface, so its learned rebound correction serves it
    /// (true); false: on another kind of surface (`[surfaces.<name>]`, [`BounceSetup::on_kind`]),
    /// bounced by the physical impulse with that kind's constants alone.
    pub own_surface: bool,
}

/// Gravity in a camera frame whose `level` plane is level in reality (a table or court surface as
/// the frame sees it, tilted when the frame is): along the plane's downward normal; without one,
/// straight down.
pub fn gravity_of_frame(level: Option<&TablePlane>) -> [f64; 3] {
    match level {
        Some(plane) if plane.b != 0.0 || plane.c != 0.0 => {
            (-crate::units::G * plane.normal()).into()
        }
        _ => crate::physics::DOWN.into(),
    }
}

impl Default for BounceSetup {
    /// No surface, no bounce, gravity straight down.
    fn default() -> Self {
        Self {
            surface: None,
            bounce: None,
            gravity: crate::physics::DOWN.into(),
            own_surface: true,
        }
    }
}

impl BounceSetup {
    /// This setup on another kind of surface: the bounce (when on) takes that kind's restitution
    /// and friction and the physical impulse (no learned bounce map), and no learned rebound
    /// correction serves it. The surface plane and gravity are kept.
    pub fn on_kind(self, kind: &crate::physics::bounce::Surface) -> Self {
        Self {
            bounce: self.bounce.map(|b| BounceParams {
                restitution: kind.restitution,
                friction: kind.friction,
                map: None,
                ..b
            }),
            own_surface: false,
            ..self
        }
    }

    /// The options to run the method with: with a tilted surface, the landing height lowered below
    /// it (`search_landing_z`) so that [`BounceSetup::finish`] can find the crossing of the plane;
    /// gravity from [`BounceSetup::gravity`].
    pub fn run_options(&self, opts: &PredictOptions, points: &[Point]) -> PredictOptions {
        let gravity = self.gravity;
        match (&self.surface, points.last()) {
            (Some(plane), Some(last)) => PredictOptions {
                landing_z: search_landing_z(plane, last),
                gravity,
                ..*opts
            },
            _ => PredictOptions { gravity, ..*opts },
        }
    }

    /// After a successful prediction (run with [`BounceSetup::run_options`]) of `points`: the first
    /// landing put on the surface, and, when the bounce is on, the continuation through it into `out`
    /// (cleared otherwise). `warm` is the warm start the prediction used (its physics fit, if any).
    /// The continuation starts at the prediction's landing, except for auto when it ran physics:
    /// then at the physics component's own contact ([`WarmStart::auto_physics`]), or, when that
    /// flight never reaches the surface, at the contact of auto's other component nearest the landing.
    pub fn finish(
        &self,
        model: &SeedModel,
        opts: &PredictOptions,
        points: &[Point],
        warm: &WarmStart,
        pred: &mut Prediction,
        out: &mut Continuation,
    ) {
        out.clear();
        let Some(last) = points.last() else {
            return;
        };
        let plane = self.surface.unwrap_or(TablePlane::level(opts.landing_z));
        let sample_vel = if self.surface.is_some() {
            let vel = land_on_surface(&plane, last, pred);
            // The landing moved onto the surface: its spread too.
            if let Some(l) = pred.landing.as_mut() {
                l.uncertainty =
                    warm.landing_uncertainty(model, opts.method, l.point.t, &plane.normal());
            }
            vel
        } else if self.bounce.is_some() && pred.landing.is_some() {
            landing_after(last, &pred.samples, &plane).map(|c| c.vel)
        } else {
            None
        };
        let (Some(params), Some(mut sample_vel)) = (&self.bounce, sample_vel) else {
            return;
        };
        let Some(mut landing) = pred.landing else {
            return;
        };
        // Auto's flight after the bounce goes on from the physics fit's own contact, as the physics
        // method's does: the contact state (time, place, velocity and spin of one fitted flight) is
        // what the bounce map and the rebound correction were learned on. Auto's composed landing
        // (`landing`) stays the first contact it answers.
        let mut fitted = warm.physics_flight();
        if opts.method == crate::Method::Auto {
            let physics_contact = warm
                .auto_physics()
                .map(|p| landing_after(last, &p.samples, &plane));
            let contact = match physics_contact {
                Some(Some(c)) => Some(c),
                // The physics component ran but its flight never comes down to the surface (a fit
                // of frames that curve upward harder than any spin can): its state is no contact
                // state, and auto's composed samples may step between methods at the landing. The
                // contact is then that of the other component nearest to auto's landing in time,
                // its velocity from that component's samples and the spin from the prior (with none,
                // as before: the fitted state at auto's landing).
                Some(None) => {
                    let other = nearest_component_contact(warm, &plane, last, landing.point.t);
                    if other.is_some() {
                        fitted = None;
                    }
                    other
                }
                None => None,
            };
            if let Some(contact) = contact {
                landing = Landing {
                    point: Point::new(contact.t, contact.pos.x, contact.pos.y, contact.pos.z),
                    time_to_landing: contact.t - last.t,
                    uncertainty: None,
                };
                sample_vel = contact.vel;
            }
        }
        let input = ContinuationInput {
            params,
            plane: &plane,
            last_t: last.t,
            step: opts.step,
            horizon: opts.horizon,
            sample_vel,
            fitted,
            fitted_cov: fitted
                .filter(|f| f.t == last.t)
                .and_then(|_| warm.state_covariance(model, opts.method, landing.point.t)),
            fitted_spin_decay: model.physics.spin_decay,
            magnus_prior: model.physics.magnus_prior_mean,
            gravity: Vector3::from(self.gravity),
            corrections: if self.own_surface {
                &model.rebound_correction
            } else {
                &[]
            },
            observed: Observed {
                seconds: last.t - points[0].t,
                points: points.len(),
            },
        };
        continue_from_landing(&input, landing, out);
    }
}

/// The first contact with `plane` of auto's components other than physics (those that ran and
/// succeeded in the latest update, after the latest point `last`) nearest in time to `t`.
fn nearest_component_contact(
    warm: &WarmStart,
    plane: &TablePlane,
    last: &Point,
    t: f64,
) -> Option<crate::bounce_predict::Contact> {
    crate::auto::AUTO_METHODS
        .iter()
        .filter(|&&m| m != crate::Method::Physics)
        .filter_map(|&m| warm.auto_component(m))
        .filter_map(|p| landing_after(last, &p.samples, plane))
        .min_by(|a, b| (a.t - t).abs().total_cmp(&(b.t - t).abs()))
}

/// Where the state going into the bounce came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ContactSource {
    /// The physics fit of this update, integrated to the contact.
    #[default]
    PhysicsFit,
    /// Finite differences of the predicted samples; spin from the model's Magnus prior.
    Samples,
}

impl ContactSource {
    pub const fn as_str(self) -> &'static str {
        match self {
            ContactSource::PhysicsFit => "physics_fit",
            ContactSource::Samples => "samples",
        }
    }
}

/// The first bounce as modelled: contact, velocity and spin before and after (world frame, SI).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BounceContact {
    pub point: Point,
    pub vel_in: Vector3<f64>,
    pub vel_out: Vector3<f64>,
    pub spin_in: Vector3<f64>,
    pub spin_out: Vector3<f64>,
    pub source: ContactSource,
    pub plane: TablePlane,
    /// The rebound's spread, when the state going in came from a physics fit with a posterior
    /// (`ContinuationInput::fitted_cov`).
    pub uncertainty: Option<ReboundUncertainty>,
}

/// The spread of the served rebound, to first order: the covariance of the rebound's state at the
/// contact's time, position `p` (the post-bounce flight extrapolated back along its velocity to the
/// contact time, gravity included: a later or earlier contact moves it) and velocity `v` there,
/// world axes, SI. The position `tau` seconds after the contact then has covariance
/// `C_pp + tau (C_pv + C_vp) + tau^2 C_vv` (drag and Magnus over `tau` neglected:
/// [`ReboundUncertainty::position_cov`]). It carries the pre-bounce fit's posterior
/// ([`crate::physics::fit::PhysicsWarm::state_covariance`], the model's `uncertainty_scale` and
/// `model_error_accel`) through the contact (its time and place move with the state) and the bounce model (its Jacobian), times
/// the serving correction stage's `fit_scale` (1 without one), plus the rebound velocity's residual
/// spread that the model learned (`[bounce] rebound_velocity_std`, or the serving correction
/// stage's `residual_std`, contact axes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReboundUncertainty {
    /// Upper triangle of the 6 x 6 covariance of (x, y, z, vx, vy, vz), row by row: (0,0), (0,1),
    /// ..., (0,5), (1,1), ..., (5,5). m^2, m^2/s, m^2/s^2.
    pub cov: [f64; 21],
    /// Factor on every time spread carried from `cov` (a crossing's time after the bounce, the
    /// second landing's): the serving correction stage's `time_spread_scale`, 1 without one.
    /// Places are carried from `cov` as it is.
    pub time_scale: f64,
}

impl ReboundUncertainty {
    /// Packs a symmetric matrix (its upper triangle).
    pub fn from_matrix(m: &nalgebra::Matrix6<f64>) -> Self {
        let mut cov = [0.0; 21];
        let mut k = 0;
        for i in 0..6 {
            for j in i..6 {
                cov[k] = 0.5 * (m[(i, j)] + m[(j, i)]);
                k += 1;
            }
        }
        Self {
            cov,
            time_scale: 1.0,
        }
    }

    /// The full symmetric matrix.
    pub fn matrix(&self) -> nalgebra::Matrix6<f64> {
        let mut m = nalgebra::Matrix6::zeros();
        let mut k = 0;
        for i in 0..6 {
            for j in i..6 {
                m[(i, j)] = self.cov[k];
                m[(j, i)] = self.cov[k];
                k += 1;
            }
        }
        m
    }

    /// Covariance of the position `tau` seconds after the contact (straight-line propagation).
    pub fn position_cov(&self, tau: f64) -> nalgebra::Matrix3<f64> {
        let m = self.matrix();
        let pp = m.fixed_view::<3, 3>(0, 0);
        let pv = m.fixed_view::<3, 3>(0, 3);
        let vv = m.fixed_view::<3, 3>(3, 3);
        let c = pp + (pv + pv.transpose()) * tau + vv * (tau * tau);
        (c + c.transpose()) * 0.5
    }

    /// The horizontal spread (m^2: xx, xy, yy) of where the post-bounce `samples` (the contact
    /// first, at `contact_t`) cross a level plane at `crossing` (a point of theirs on it, from
    /// `bounce_predict::rising_crossing`): [`ReboundUncertainty::crossing_cov`] with the
    /// velocity of the samples either side of it. `None` when `crossing` is outside them or the
    /// flight grazes the plane.
    pub fn level_crossing_spread(
        &self,
        samples: &[Point],
        contact_t: f64,
        crossing: &Point,
    ) -> Option<[f64; 3]> {
        self.level_crossing(samples, contact_t, crossing)
            .map(|(m, _, _)| [m[(0, 0)], 0.5 * (m[(0, 1)] + m[(1, 0)]), m[(1, 1)]])
    }

    /// [`ReboundUncertainty::level_crossing_spread`]'s crossing time: its variance (s^2), as the
    /// intercepts after the bounce state it (`intercept::spread_on_plane`), and the flight's speed
    /// up through the plane there (m/s).
    pub fn level_crossing_time(
        &self,
        samples: &[Point],
        contact_t: f64,
        crossing: &Point,
    ) -> Option<(f64, f64)> {
        self.level_crossing(samples, contact_t, crossing)
            .map(|(_, time_var, vz)| (time_var, vz))
    }

    fn level_crossing(
        &self,
        samples: &[Point],
        contact_t: f64,
        crossing: &Point,
    ) -> Option<(nalgebra::Matrix3<f64>, f64, f64)> {
        let i = samples.iter().position(|p| p.t >= crossing.t)?;
        let (a, b) = (samples.get(i.checked_sub(1)?)?, samples.get(i)?);
        let vel = Vector3::new(b.x - a.x, b.y - a.y, b.z - a.z) / (b.t - a.t);
        crate::intercept::spread_on_plane(
            &self.position_cov(crossing.t - contact_t),
            &vel,
            &Vector3::z(),
        )
        .map(|(m, time_var)| (m, time_var * self.time_scale * self.time_scale, vel.z))
    }

    /// Covariance of where the flight crosses a plane of unit normal `normal` `tau` seconds after
    /// the contact, moving with velocity `vel` there: the position's spread projected along the
    /// flight onto the plane (`dX = dx - vel (n . dx) / (n . vel)`). `None` when the flight grazes
    /// the plane.
    pub fn crossing_cov(
        &self,
        tau: f64,
        vel: &Vector3<f64>,
        normal: &Vector3<f64>,
    ) -> Option<nalgebra::Matrix3<f64>> {
        crate::intercept::spread_on_plane(&self.position_cov(tau), vel, normal).map(|(c, _)| c)
    }
}

/// The prediction after the first bounce. Reused between updates: `samples` keeps its capacity.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Continuation {
    pub contact: Option<BounceContact>,
    /// The contact, then positions on the prediction's time grid, to the second contact (inclusive)
    /// or the horizon.
    pub samples: Vec<Point>,
    pub second_landing: Option<Landing>,
    /// What the learned correction sees of this bounce (kept whenever there is a contact, whether
    /// or not the model has a correction: its trainer reads it) and the change the correction made
    /// to the rebound velocity (world axes, m/s; `None` without a correction).
    pub correction_input: Option<CorrectionInput>,
    pub velocity_correction: Option<Vector3<f64>>,
    /// Room for the samples while they are moved in time (`shift_along_path`); empty between
    /// updates.
    pub scratch: Vec<Point>,
}

impl Continuation {
    /// A continuation whose buffer holds `samples` points without growing.
    pub fn with_capacity(samples: usize) -> Self {
        Self {
            contact: None,
            samples: Vec::with_capacity(samples),
            second_landing: None,
            correction_input: None,
            velocity_correction: None,
            scratch: Vec::with_capacity(samples),
        }
    }

    /// Becomes a copy of `other`, in this buffer (no allocation when it has room).
    pub fn copy_from(&mut self, other: &Continuation) {
        self.contact = other.contact;
        self.samples.clear();
        self.samples.extend_from_slice(&other.samples);
        self.second_landing = other.second_landing;
        self.correction_input = other.correction_input;
        self.velocity_correction = other.velocity_correction;
    }

    pub fn clear(&mut self) {
        self.contact = None;
        self.samples.clear();
        self.second_landing = None;
        self.correction_input = None;
        self.velocity_correction = None;
    }
}

/// What the continuation needs beyond the prediction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContinuationInput<'a> {
    pub params: &'a BounceParams,
    pub plane: &'a TablePlane,
    /// Time of the latest observed point (the samples' grid origin).
    pub last_t: f64,
    pub step: f64,
    pub horizon: f64,
    /// Velocity at the first landing from the samples ([`land_on_surface`]).
    pub sample_vel: Vector3<f64>,
    /// The physics fit of this update (world axes, at `last_t`), when the method had one.
    pub fitted: Option<SpinState>,
    /// The posterior covariance of the fitted state (position, velocity, Magnus vector; world axes)
    /// at the first landing's time (`PhysicsWarm::state_covariance`), when the fit has one: the
    /// rebound's spread starts from it. `None`: the continuation states no spread.
    pub fitted_cov: Option<nalgebra::SMatrix<f64, 9, 9>>,
    /// Spin decay of the fitted Magnus vector before the bounce, 1/s (the model's physics constant).
    pub fitted_spin_decay: f64,
    /// The model's Magnus prior mean in the flight frame (x along the horizontal direction of
    /// flight, y to its left, z up), 1/s: the spin going in when there is no fit.
    pub magnus_prior: [f64; 3],
    /// Gravity in world axes, m/s^2 (of the fit advanced to the contact and of the flight after it).
    pub gravity: Vector3<f64>,
    /// The model's learned corrections of the rebound velocity (none: empty); the one whose ranges
    /// hold `observed` applies (`rebound_correction::select`).
    pub corrections: &'a [ReboundCorrection],
    /// How much of its flight this update has observed.
    pub observed: Observed,
}

/// Continues `pred` through its first landing (which must already be on `input.plane`): the bounce,
/// then the flight to the second contact or the horizon, into `out`. `out` is cleared first and left
/// empty when `pred` has no landing; it holds only the contact when the ball does not rebound. No
/// allocation when `out.samples` has room for `horizon / step + 2` points.
pub fn continue_through_bounce(
    input: &ContinuationInput<'_>,
    pred: &Prediction,
    out: &mut Continuation,
) {
    out.clear();
    if let Some(landing) = pred.landing {
        continue_from_landing(input, landing, out);
    }
}

/// [`continue_through_bounce`] from the first contact `landing` (on `input.plane`).
pub fn continue_from_landing(
    input: &ContinuationInput<'_>,
    landing: Landing,
    out: &mut Continuation,
) {
    out.clear();
    let (params, plane) = (input.params, input.plane);
    let contact_t = landing.point.t;
    let pos = Vector3::new(landing.point.x, landing.point.y, landing.point.z);
    let fitted = input
        .fitted
        .filter(|f| f.t == input.last_t && f.t <= contact_t);
    // The prior is in the flight frame: rotated to the heading of the velocity at contact.
    let prior = |v: &Vector3<f64>| {
        let heading = v.y.atan2(v.x);
        let (sin, cos) = if heading.is_finite() {
            heading.sin_cos()
        } else {
            (0.0, 1.0)
        };
        let m = input.magnus_prior;
        Vector3::new(cos * m[0] - sin * m[1], sin * m[0] + cos * m[1], m[2])
    };
    let (vel_in, magnus_in, drag_k, source) = match fitted {
        Some(f) => {
            let dt = contact_t - f.t;
            let vel = fitted_velocity_after(&f, dt, &input.gravity);
            let magnus = match params.spin_in {
                SpinIn::Fit => f.magnus * (-input.fitted_spin_decay * dt).exp(),
                SpinIn::Prior => prior(&vel),
            };
            (vel, magnus, f.drag_k, ContactSource::PhysicsFit)
        }
        None => {
            let v = input.sample_vel;
            (v, prior(&v), params.drag_k, ContactSource::Samples)
        }
    };
    let spin_in = if params.magnus_k > 0.0 {
        magnus_in / params.magnus_k
    } else {
        Vector3::zeros()
    };
    let model = BounceModel {
        surface: Surface {
            restitution: params.restitution,
            friction: params.friction,
        },
        radius: params.radius,
        inertia_factor: params.inertia_factor,
        aero: Aero {
            drag_k,
            magnus_k: params.magnus_k,
            spin_decay: params.spin_decay,
        },
    };
    let before = BallState {
        pos,
        vel: vel_in,
        spin: spin_in,
    };
    let mut after = match &params.map {
        Some(map) => mapped_bounce(map, &before, magnus_in, params.magnus_k),
        None => bounce_on_plane(&before, plane, &model),
    };
    let correction_input = CorrectionInput {
        contact: pos,
        vel_in,
        magnus_in,
        vel_out: after.vel,
        drag_k,
        lead_s: contact_t - input.last_t,
    };
    out.correction_input = Some(correction_input);
    let mut spread = Spread {
        fit_scale: params.rebound_fit_scale,
        residual_std: params.rebound_velocity_std,
        time_scale: params.rebound_time_spread_scale,
    };
    // The learned change of the crossing's time, and the height of that crossing.
    let mut time_shift = None;
    if let Some(c) = crate::rebound_correction::select(input.corrections, input.observed) {
        let (dv, dt) = c.changes(&correction_input);
        after.vel += dv;
        out.velocity_correction = Some(dv);
        time_shift = dt.map(|dt| (dt, c.crossing_z));
        if let Some(r) = c.residual_std {
            spread.residual_std = r;
        }
        if let Some(f) = c.fit_scale {
            spread.fit_scale = f;
        }
        if let Some(f) = c.time_spread_scale {
            spread.time_scale = f;
        }
    }
    let finite = |v: &Vector3<f64>| v.iter().all(|c| c.is_finite());
    if !(finite(&vel_in) && finite(&spin_in) && finite(&after.vel) && finite(&after.spin)) {
        return;
    }
    let spread_out = match (source, input.fitted_cov) {
        (ContactSource::PhysicsFit, Some(cov)) => rebound_uncertainty(
            &RoundTrip {
                params,
                plane,
                model: &model,
            },
            &before,
            magnus_in,
            &after,
            &input.gravity,
            &cov,
            spread,
        ),
        _ => None,
    };
    let uncertainty = spread_out.map(|(u, _)| u);
    out.contact = Some(BounceContact {
        point: landing.point,
        vel_in,
        vel_out: after.vel,
        spin_in,
        spin_out: after.spin,
        source,
        plane: *plane,
        uncertainty,
    });
    let normal = plane.normal();
    if normal.dot(&vel_in) >= 0.0 || normal.dot(&after.vel) <= 0.0 {
        // Not moving into the surface, or no rebound (restitution 0): nothing after the contact.
        return;
    }
    out.samples.push(landing.point);
    fly_after_bounce(input, &model.aero, after, contact_t, out);
    if let Some((dt, z)) = time_shift {
        shift_along_path(input, contact_t, z, dt, out);
    }
    if let (Some((u, full)), Some(second)) = (spread_out, out.second_landing.as_mut()) {
        second.uncertainty = second_landing_spread(
            &full,
            &model.aero,
            &after,
            contact_t,
            second.point.t,
            plane,
            &input.gravity,
        )
        .map(|s| crate::LandingUncertainty {
            time_std: s.time_std * u.time_scale,
            ..s
        });
    }
}

/// The spread of the second landing at client time `t` on `plane` from the rebound's full spread
/// `full` (position, velocity and Magnus vector; its state `after` at the contact's time
/// `contact_t`): the position's covariance there through the post-bounce flight's sensitivities
/// to the rebound velocity and Magnus vector (drag included, `physics::fit::carried_sensitivity`),
/// projected along the flight onto the plane as for the first landing. The Magnus vector's part
/// matters here: a topspin's spread, felt for half a second, moves the second contact's time (its
/// std as carried, before [`ReboundUncertainty::time_scale`]). `None` when the flight grazes the
/// plane or the result is not finite.
fn second_landing_spread(
    full: &nalgebra::SMatrix<f64, 9, 9>,
    aero: &Aero,
    after: &BallState,
    contact_t: f64,
    t: f64,
    plane: &TablePlane,
    gravity: &Vector3<f64>,
) -> Option<crate::LandingUncertainty> {
    let (_, vel, s) = crate::physics::fit::carried_sensitivity(
        &after.pos,
        &after.vel,
        &(after.spin * aero.magnus_k),
        aero.drag_k,
        aero.spin_decay,
        gravity,
        t - contact_t,
    );
    // d(position at t) / d(p~, v~, w_out) = [I | dp/dv | dp/dw].
    let mut j = nalgebra::SMatrix::<f64, 3, 9>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).fill_with_identity();
    j.fixed_view_mut::<3, 6>(0, 3).copy_from(&s);
    let c = j * full * j.transpose();
    let n = plane.normal();
    let nv = n.dot(&vel);
    if nv.is_nan() || nv >= -1e-3 * vel.norm() {
        return None;
    }
    let g = nalgebra::Matrix3::identity() - vel * (n.transpose() / nv);
    let cl = g * c * g.transpose();
    let time_var = (n.transpose() * c * n)[(0, 0)] / (nv * nv);
    let out = crate::LandingUncertainty {
        cov_xy: [cl[(0, 0)], 0.5 * (cl[(0, 1)] + cl[(1, 0)]), cl[(1, 1)]],
        time_std: time_var.max(0.0).sqrt(),
    };
    (out.cov_xy.iter().all(|v| v.is_finite()) && out.time_std.is_finite()).then_some(out)
}

/// What the rebound's Jacobian needs: the bounce as served, without the learned correction.
struct RoundTrip<'a> {
    params: &'a BounceParams,
    plane: &'a TablePlane,
    model: &'a BounceModel,
}

impl RoundTrip<'_> {
    /// The rebound velocity and Magnus vector of the state `before` with Magnus vector
    /// `magnus_in` (the bounce map, or the physical bounce).
    fn rebound(&self, before: &BallState, magnus_in: Vector3<f64>) -> SVector<f64, 6> {
        let after = match &self.params.map {
            Some(map) => mapped_bounce(map, before, magnus_in, self.params.magnus_k),
            None => {
                let mut b = *before;
                b.spin = if self.params.magnus_k > 0.0 {
                    magnus_in / self.params.magnus_k
                } else {
                    Vector3::zeros()
                };
                bounce_on_plane(&b, self.plane, self.model)
            }
        };
        let m = after.spin * self.params.magnus_k;
        SVector::<f64, 6>::new(after.vel.x, after.vel.y, after.vel.z, m.x, m.y, m.z)
    }
}

/// What the model adds to the fit's spread after the bounce: a factor on the fit's part, and the
/// rebound velocity's residual spread in the contact's axes (side, forward, up), m/s.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Spread {
    fit_scale: f64,
    residual_std: [f64; 3],
    /// Factor on the time spreads carried from it ([`ReboundUncertainty::time_scale`]).
    time_scale: f64,
}

/// Relative step of the rebound's finite-difference Jacobian ([`rebound_uncertainty`]), of each
/// input's scale (1 m/s for velocities, 1 1/s for Magnus components).
const JACOBIAN_STEP: f64 = 1e-5;

/// The rebound's spread ([`ReboundUncertainty`]) from the fitted state's covariance `cov` (p, v, w
/// at the contact's time, world axes). First order in the fit's errors: the contact's time moves
/// by `-n.dp / n.v`, and with it its place and the velocity going in (by the acceleration there);
/// the rebound velocity follows through the bounce's Jacobian (central differences; the learned
/// correction is taken as a constant shift, its own error is in `residual_std`); the position is
/// the rebound's extrapolated back to the nominal contact time. `residual_std` (contact axes: side,
/// forward, up) adds to the velocity's covariance, after the fit's part is scaled by `fit_scale`.
/// No allocation.
fn rebound_uncertainty(
    trip: &RoundTrip<'_>,
    before: &BallState,
    magnus_in: Vector3<f64>,
    after: &BallState,
    gravity: &Vector3<f64>,
    cov: &nalgebra::SMatrix<f64, 9, 9>,
    spread: Spread,
) -> Option<(ReboundUncertainty, nalgebra::SMatrix<f64, 9, 9>)> {
    use nalgebra::{Matrix3, SMatrix};
    use std::ops::SubAssign;
    let n = trip.plane.normal();
    let v = before.vel;
    let nv = n.dot(&v);
    if nv.is_nan() || nv >= -1e-3 * v.norm() {
        return None;
    }
    let k = trip.model.aero.drag_k;
    let acc = gravity - v * (k * v.norm()) + magnus_in.cross(&v);
    // dt_c / d(p, v, w) = [-n^T / (n.v), 0, 0].
    let dt_dp = -n.transpose() / nv;
    // The rebound's (velocity, Magnus vector) Jacobian in the velocity and Magnus vector going in.
    let mut jv = SMatrix::<f64, 6, 3>::zeros();
    let mut jw = SMatrix::<f64, 6, 3>::zeros();
    for i in 0..3 {
        let mut e = Vector3::zeros();
        e[i] = JACOBIAN_STEP;
        let (mut up, mut down) = (*before, *before);
        up.vel += e;
        down.vel -= e;
        let d =
            (trip.rebound(&up, magnus_in) - trip.rebound(&down, magnus_in)) / (2.0 * JACOBIAN_STEP);
        jv.set_column(i, &d);
        let d = (trip.rebound(before, magnus_in + e) - trip.rebound(before, magnus_in - e))
            / (2.0 * JACOBIAN_STEP);
        jw.set_column(i, &d);
    }
    // The rebound flight's acceleration just after the contact.
    let (vel_out, magnus_out) = (after.vel, after.spin * trip.params.magnus_k);
    let acc_out = gravity - vel_out * (k * vel_out.norm()) + magnus_out.cross(&vel_out);
    // K = d(p~, v~, w_out) / d(p, v, w), the rebound's state carried back from the contact to the
    // nominal contact time: p_c = p + v dt_c, v_c = v + acc dt_c, p~ = p_c - v_out dt_c,
    // v~ = v_out(v_c, w) - acc_out dt_c, w_out(v_c, w). So a contact later by dt_c moves the
    // position tau after the nominal contact by -v(tau) dt_c, the rebound's velocity there
    // (gravity included).
    let mut kmat = SMatrix::<f64, 9, 9>::zeros();
    let p_row = Matrix3::identity() + (v - vel_out) * dt_dp;
    kmat.fixed_view_mut::<3, 3>(0, 0).copy_from(&p_row);
    let mut by_time = jv * acc;
    by_time.fixed_rows_mut::<3>(0).sub_assign(&acc_out);
    kmat.fixed_view_mut::<6, 3>(3, 0)
        .copy_from(&(by_time * dt_dp));
    kmat.fixed_view_mut::<6, 3>(3, 3).copy_from(&jv);
    kmat.fixed_view_mut::<6, 3>(3, 6).copy_from(&jw);
    let mut c = kmat * cov * kmat.transpose() * (spread.fit_scale * spread.fit_scale);
    if spread.residual_std.iter().any(|&s| s > 0.0) {
        let back = contact_axes(&v).inverse();
        let q = Matrix3::from_diagonal(&Vector3::from(spread.residual_std.map(|s| s * s)));
        let q = back.matrix() * q * back.matrix().transpose();
        let mut vv = c.fixed_view_mut::<3, 3>(3, 3);
        vv += q;
    }
    let c = (c + c.transpose()) * 0.5;
    let out = ReboundUncertainty {
        time_scale: spread.time_scale,
        ..ReboundUncertainty::from_matrix(&c.fixed_view::<6, 6>(0, 0).into_owned())
    };
    (out.cov.iter().all(|x| x.is_finite()) && c.iter().all(|x| x.is_finite())).then_some((out, c))
}

/// Moves the flight after the contact `contact_t` (`out.samples`, the contact first, and the
/// second landing) in time along its own path, so that it rises through the world height `z`
/// `dt` seconds later than it did (earlier when negative): what the learned time correction
/// changes (`ReboundCorrection::time_change`). The path, and so every place the flight passes
/// through, stays; a point `u tau` after the contact (`tau` the time to that crossing) moves by
/// `dt (2u - u^2)`, so smoothly from none at the contact to `dt` at the crossing, and by `dt` from
/// there on. Most of a late crossing after the bounce is a late flight before it: on the
/// table-tennis training folds the ball going down through 0.1 m before the bounce, up through it
/// after and up through 0.25 m were all late by about the same 6-9 ms after 20 points, so from
/// the crossing on the time shift is the same. The samples are taken again on the prediction's grid (linear between the flown
/// ones, 5 ms apart; they are on the path to tens of micrometres), up to the horizon; a flight
/// moved earlier ends `dt` before it. Nothing changes when the flight does not rise through `z`
/// or `dt` is not above `-tau / 2`. No allocation once `out.scratch` has room for the samples.
fn shift_along_path(
    input: &ContinuationInput<'_>,
    contact_t: f64,
    z: f64,
    dt: f64,
    out: &mut Continuation,
) {
    let Some(crossing) = crate::bounce_predict::rising_crossing(&out.samples, z, contact_t) else {
        return;
    };
    let tau = crossing.t - contact_t;
    if !(dt.is_finite() && tau > 0.0 && dt > -0.5 * tau) || dt == 0.0 {
        return;
    }
    let (step, last_t) = (input.step, input.last_t);
    let end = last_t + input.horizon;
    // A time u tau after the contact moves by dt (2u - u^2) up to the crossing (u = 1), by dt
    // after it: smooth there, and increasing while dt > -tau / 2. The flown time of the point at
    // (moved) time g inverts it: the smaller root of dt u^2 - (tau + 2 dt) u + (g - c) = 0.
    let shifted = |t: f64| {
        let u = ((t - contact_t) / tau).min(1.0);
        t + dt * u * (2.0 - u)
    };
    let flown = |g: f64| {
        let d = g - contact_t;
        if d >= tau + dt {
            return g - dt;
        }
        let b = tau + 2.0 * dt;
        let u = 2.0 * d / (b + (b * b - 4.0 * dt * d).max(0.0).sqrt());
        contact_t + u * tau
    };
    out.scratch.clear();
    out.scratch.extend_from_slice(&out.samples);
    let flown_end = out.scratch.last().map_or(contact_t, |p| p.t);
    out.samples.truncate(1);
    // The grid as `fly_after_bounce` starts it.
    let mut k = ((contact_t - last_t) / step).floor() + 1.0;
    if last_t + k * step <= contact_t {
        k += 1.0;
    }
    let mut j = 1;
    loop {
        let g = last_t + k * step;
        if g > end * (1.0 + f64::EPSILON) + 1e-12 {
            break;
        }
        let t = flown(g);
        if t > flown_end {
            break;
        }
        while j + 1 < out.scratch.len() && out.scratch[j].t < t {
            j += 1;
        }
        let (a, b) = (out.scratch[j - 1], out.scratch[j]);
        if b.t < t {
            break;
        }
        let f = if b.t > a.t {
            (t - a.t) / (b.t - a.t)
        } else {
            0.0
        };
        out.samples.push(Point::new(
            g,
            a.x + (b.x - a.x) * f,
            a.y + (b.y - a.y) * f,
            a.z + (b.z - a.z) * f,
        ));
        k += 1.0;
    }
    if let Some(second) = out.second_landing.as_mut() {
        let t = shifted(second.point.t);
        // Beyond the horizon now, or at the time of the sample before it (to rounding): none.
        if t > end || out.samples.last().is_some_and(|p| t <= p.t) {
            out.second_landing = None;
        } else {
            second.point.t = t;
            second.time_to_landing = t - last_t;
            out.samples.push(second.point);
        }
    }
    out.scratch.clear();
}

/// The velocity of the fitted flight `f` (gravity, drag, its constant Magnus vector: the model of
/// `SpinState::advanced`) `dt >= 0` seconds on, in equal RK4 steps of at most [`MAX_STEP`] (the
/// fit's own 2 ms steps are five times more than that accuracy needs on the hot path).
fn fitted_velocity_after(f: &SpinState, dt: f64, gravity: &Vector3<f64>) -> Vector3<f64> {
    let aero = Aero {
        drag_k: f.drag_k,
        magnus_k: 1.0,
        spin_decay: 0.0,
    };
    let mut s = BallState {
        pos: f.pos,
        vel: f.vel,
        spin: f.magnus,
    };
    if !(dt > 0.0 && dt.is_finite()) {
        return s.vel;
    }
    let n = (dt / MAX_STEP).ceil();
    let h = dt / n;
    for _ in 0..n as usize {
        s = rk4_step_in(&aero, gravity, &s, h);
    }
    s.vel
}

/// World to the contact's own axes: x to the side, y along the horizontal direction of `vel`, z up
/// (the identity when `vel` has no horizontal part).
pub fn contact_axes(vel: &Vector3<f64>) -> Rotation3<f64> {
    let angle = vel.y.atan2(vel.x);
    let angle = if angle.is_finite() && vel.x.hypot(vel.y) > 0.0 {
        angle
    } else {
        std::f64::consts::FRAC_PI_2
    };
    Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2 - angle)
}

/// The learned bounce: `map` applied in the contact's axes to the velocity and Magnus vector going
/// in; the Magnus vector out becomes the spin out through `magnus_k` (zero spin when it is 0).
fn mapped_bounce(
    map: &BounceMap,
    before: &BallState,
    magnus_in: Vector3<f64>,
    magnus_k: f64,
) -> BallState {
    let r = contact_axes(&before.vel);
    let (v, m) = (r * before.vel, r * magnus_in);
    let (v, m) = map.apply(&[v.x, v.y, v.z], &[m.x, m.y, m.z]);
    let back = r.inverse();
    let magnus_out = back * Vector3::from(m);
    BallState {
        pos: before.pos,
        vel: back * Vector3::from(v),
        spin: if magnus_k > 0.0 {
            magnus_out / magnus_k
        } else {
            Vector3::zeros()
        },
    }
}

/// One training bounce for [`fit_bounce_map`]: the state going in and the rebound coming out (world
/// axes; velocities m/s, Magnus vectors 1/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapSample {
    pub vel_in: Vector3<f64>,
    pub magnus_in: Vector3<f64>,
    pub vel_out: Vector3<f64>,
    pub magnus_out: Vector3<f64>,
}

/// Least squares (ridge, `lambda` on standardised inputs, the bias not penalised:
/// `bounce_predict::Ridge`) of the rebound on the state going in, both in each sample's contact
/// axes ([`contact_axes`] of its velocity in), as a [`BounceMap`]. Training-path code: it allocates.
/// Needs 8 samples.
pub fn fit_bounce_map(samples: &[MapSample], lambda: f64) -> Result<BounceMap, BounceError> {
    if samples.len() < 8 {
        return Err(BounceError::InvalidParameter(format!(
            "a bounce map needs at least 8 bounces, got {}",
            samples.len()
        )));
    }
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for s in samples {
        let r = contact_axes(&s.vel_in);
        let (vi, mi, vo, mo) = (
            r * s.vel_in,
            r * s.magnus_in,
            r * s.vel_out,
            r * s.magnus_out,
        );
        x.push(vec![vi.x, vi.y, vi.z, mi.x, mi.y, mi.z]);
        y.push(vec![vo.x, vo.y, vo.z, mo.x, mo.y, mo.z]);
    }
    let ridge = Ridge::fit(&x, &y, lambda)?;
    // y_o = intercept_o + sum_j w_oj (x_j - mean_j) / scale_j, as one affine row per output.
    let mut rows = [[0.0; 7]; 6];
    for (o, row) in rows.iter_mut().enumerate() {
        let mut bias = ridge.intercept[o];
        for (j, c) in row.iter_mut().take(6).enumerate() {
            *c = ridge.weights[(o, j)] / ridge.scale[j];
            bias -= *c * ridge.mean[j];
        }
        row[6] = bias;
    }
    let map = BounceMap { rows };
    map.validate()
        .map_err(|e| BounceError::InvalidParameter(e.to_string()))?;
    Ok(map)
}

/// The post-bounce flight from `state` at `t0`, sampled on the grid `last_t + k step`, to the next
/// contact with the plane or the horizon. RK4 steps of at most [`MAX_STEP`] that end on the grid:
/// one per `floor(MAX_STEP / step)` samples (the samples inside a step on the cubic Hermite
/// interpolant of its end states), or several per sample when `step > MAX_STEP`. The contact is the
/// first zero of the height's Hermite interpolant in its step ([`first_crossing`]), the state there
/// one RK4 step from the step's start. No allocation.
fn fly_after_bounce(
    input: &ContinuationInput<'_>,
    aero: &Aero,
    state: BallState,
    t0: f64,
    out: &mut Continuation,
) {
    let (plane, step, last_t) = (input.plane, input.step, input.last_t);
    let end = last_t + input.horizon;
    if !(step > 0.0 && step.is_finite() && end.is_finite()) {
        return;
    }
    let beyond = |t: f64| t > end * (1.0 + f64::EPSILON) + 1e-12;
    // Height above the plane along z and its rate: the plane's distance times sqrt(1 + b^2 + c^2),
    // so the same signs and crossing times without a square root per step.
    let height = |s: &BallState| s.pos.z - plane.z_at(s.pos.x, s.pos.y);
    let rate = |s: &BallState| s.vel.z - plane.b * s.vel.x - plane.c * s.vel.y;
    let to_point = |t: f64, p: &Vector3<f64>| Point::new(t, p.x, p.y, p.z);
    // Grid intervals per RK4 step. The first step, from the contact (off the grid) to the
    // span-th grid point after it, is shorter than span * step too.
    let span = (MAX_STEP / step).floor().max(1.0);
    let mut s = state;
    let mut y0 = height(&s);
    let mut t = t0;
    let mut k = ((t0 - last_t) / step).floor() + 1.0;
    // A contact on a grid point (to rounding) starts the grid one point later: the contact is the
    // first sample, and the samples' times increase strictly.
    if last_t + k * step <= t0 {
        k += 1.0;
        if last_t + k * step <= t0 {
            // The grid is finer than the clock's resolution this far from its origin.
            return;
        }
    }
    loop {
        if beyond(last_t + k * step) {
            return;
        }
        // The grid points k .. k + j - 1 this run of steps ends on, within the horizon.
        let mut j = 1.0;
        while j < span && !beyond(last_t + (k + j) * step) {
            j += 1.0;
        }
        let target = last_t + (k + j - 1.0) * step;
        // 1 when step <= MAX_STEP (the tolerance keeps a step of exactly MAX_STEP whole).
        let n = ((target - t) / MAX_STEP * (1.0 - 1e-9)).ceil().max(1.0);
        let h = (target - t) / n;
        for _ in 0..n as usize {
            let next = rk4_step_in(aero, &input.gravity, &s, h);
            let y1 = height(&next);
            if !(y1.is_finite() && next.vel.iter().all(|v| v.is_finite())) {
                return;
            }
            let contact = first_crossing(y0, rate(&s), y1, rate(&next), h);
            // Grid points inside the step (only when it spans several), before the contact.
            let until = contact.unwrap_or(h);
            let mut g = k;
            while g < k + j - 1.0 {
                let tau = last_t + g * step - t;
                if tau >= until {
                    break;
                }
                let p = hermite_position(&s, &next, h, tau);
                out.samples.push(to_point(t + tau, &p));
                g += 1.0;
            }
            if let Some(tau) = contact {
                let tc = t + tau;
                // Beyond the horizon; or at the time of the sample before it, to rounding (a
                // flight that meets the surface again at once: absurd states only): no second
                // landing.
                if tc > end || out.samples.last().is_some_and(|p| tc <= p.t) {
                    return;
                }
                let at = rk4_step_in(aero, &input.gravity, &s, tau);
                let mut p = to_point(tc, &at.pos);
                p.z = plane.z_at(p.x, p.y);
                out.samples.push(p);
                out.second_landing = Some(Landing {
                    point: p,
                    time_to_landing: tc - last_t,
                    uncertainty: None,
                });
                return;
            }
            s = next;
            y0 = y1;
            t += h;
        }
        t = target;
        out.samples.push(to_point(target, &s.pos));
        k += j;
    }
}

/// The position `tau` into an RK4 step of `h` from `a` to `b` on the cubic Hermite interpolant of
/// their positions and velocities (error h^4 max|x''''| / 384).
fn hermite_position(a: &BallState, b: &BallState, h: f64, tau: f64) -> Vector3<f64> {
    let u = tau / h;
    let (u2, u3) = (u * u, u * u * u);
    let h00 = 2.0 * u3 - 3.0 * u2 + 1.0;
    let h10 = (u3 - 2.0 * u2 + u) * h;
    let h01 = 1.0 - h00;
    let h11 = (u3 - u2) * h;
    a.pos * h00 + a.vel * h10 + b.pos * h01 + b.vel * h11
}

/// The first downward zero in `(0, h]` of the cubic Hermite interpolant of a height that is `y0`
/// with rate `m0` at 0 and `y1` with rate `m1` at `h` (an RK4 step's end states give both), if
/// `y0 > 0` and the interpolant reaches zero in the step (`y1 <= 0`, or a dip inside it). Its
/// Bernstein coefficients bound it from below, so a step well above the plane costs two
/// multiply-adds. Otherwise the interpolant is cut at its turning points into monotone pieces and
/// the first piece that ends at or below zero is solved by Newton's method kept inside its bracket.
fn first_crossing(y0: f64, m0: f64, y1: f64, m1: f64, h: f64) -> Option<f64> {
    let (d0, d1) = (h * m0, h * m1);
    if !(y0 > 0.0 && h > 0.0) || y1 > 0.0 && y0 + d0 / 3.0 > 0.0 && y1 - d1 / 3.0 > 0.0 {
        return None;
    }
    // In u = tau / h: c0 + c1 u + c2 u^2 + c3 u^3.
    let c = [
        y0,
        d0,
        -3.0 * y0 - 2.0 * d0 + 3.0 * y1 - d1,
        2.0 * y0 + d0 - 2.0 * y1 + d1,
    ];
    if !c.iter().all(|v| v.is_finite()) {
        return None;
    }
    let f = |u: f64| c[0] + u * (c[1] + u * (c[2] + u * c[3]));
    let df = |u: f64| c[1] + u * (2.0 * c[2] + u * 3.0 * c[3]);
    // Turning points: roots of 3 c3 u^2 + 2 c2 u + c1 (in order; those outside (0, 1) are
    // skipped), then the end of the step.
    let mut cuts = [2.0, 2.0, 1.0];
    let (qa, qb, qc) = (3.0 * c[3], 2.0 * c[2], c[1]);
    if qa != 0.0 {
        let disc = qb * qb - 4.0 * qa * qc;
        if disc > 0.0 {
            // The numerically stable pair of roots.
            let q = -0.5 * (qb + qb.signum() * disc.sqrt());
            let (r1, r2) = (q / qa, if q != 0.0 { qc / q } else { 2.0 });
            cuts[0] = r1.min(r2);
            cuts[1] = r1.max(r2);
        }
    } else if qb != 0.0 {
        cuts[0] = -qc / qb;
    }
    let mut lo = 0.0;
    let mut hi = None;
    for cut in cuts {
        if cut > lo && cut <= 1.0 {
            if f(cut) > 0.0 {
                lo = cut;
            } else {
                hi = Some(cut);
                break;
            }
        }
    }
    let mut hi = hi?;
    // f(lo) > 0 >= f(hi), f monotone between them: a secant start, then Newton kept in the bracket.
    let (flo, fhi) = (f(lo), f(hi));
    let mut u = lo + (hi - lo) * flo / (flo - fhi);
    if !(u > lo && u <= hi) {
        u = 0.5 * (lo + hi);
    }
    for _ in 0..60 {
        let fu = f(u);
        if fu == 0.0 {
            break;
        }
        if fu > 0.0 {
            lo = u;
        } else {
            hi = u;
        }
        let mut next = u - fu / df(u);
        if !(next > lo && next < hi) {
            next = 0.5 * (lo + hi);
        }
        if (next - u).abs() <= 1e-15 || hi - lo <= 1e-15 {
            u = next;
            break;
        }
        u = next;
    }
    Some(h * u.clamp(0.0, 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::balls::TABLE_TENNIS;
    use crate::physics::rk4_step;

    fn params() -> BounceParams {
        BounceParams::from_spec(&TABLE_TENNIS)
    }

    #[test]
    fn a_carried_continuation_is_sampled_anew_on_the_latest_points_grid() {
        // A flight after a bounce at t = 1.0: x = t - 1, z = 2 (t - 1) - 4.9 (t - 1)^2, 5 ms
        // samples to its second contact at about 1.408 s.
        let mut carried = Continuation::with_capacity(100);
        let z = |s: f64| 2.0 * s - 4.9 * s * s;
        for k in 0..=81 {
            let s = f64::from(k) * 0.005;
            carried.samples.push(Point::new(1.0 + s, s, 0.0, z(s)));
        }
        let end = *carried.samples.last().unwrap();
        carried.second_landing = Some(Landing {
            point: end,
            time_to_landing: 0.9,
            uncertainty: None,
        });
        let mut out = Prediction {
            status: crate::PredictionStatus::WarmingUp,
            ..Prediction::default()
        };
        carry_continuation(
            &carried,
            1.0123,
            0.005,
            2.0,
            crate::Method::Physics,
            &mut out,
        );
        assert_eq!(out.status, crate::PredictionStatus::Ok);
        assert_eq!(out.method, crate::Method::Physics);
        // On the new grid: 1.0173, 1.0223, ...; linear between the carried samples.
        let first = out.samples[0];
        assert!((first.t - 1.0173).abs() < 1e-12, "{first:?}");
        assert!((first.x - 0.0173).abs() < 1e-9);
        assert!((first.z - z(0.0173)).abs() < 1e-4, "{first:?}");
        // Ending with the second contact; the landing is it, timed from the latest point.
        assert_eq!(*out.samples.last().unwrap(), end);
        let l = out.landing.unwrap();
        assert!((l.time_to_landing - (end.t - 1.0123)).abs() < 1e-12);
        // A carried contact less than a step ahead: the samples start at the first grid point
        // after it; more than a step ahead: left warming up (the flight to it is not carried).
        let mut near = Prediction::default();
        carry_continuation(
            &carried,
            0.997,
            0.005,
            2.0,
            crate::Method::Physics,
            &mut near,
        );
        assert!(
            (near.samples[0].t - 1.002).abs() < 1e-12,
            "{:?}",
            near.samples[0]
        );
        let mut early = Prediction::default();
        carry_continuation(
            &carried,
            0.99,
            0.005,
            2.0,
            crate::Method::Physics,
            &mut early,
        );
        assert!(early.samples.is_empty() && early.landing.is_none());
        // Past the carried flight, or with nothing carried: left warming up.
        let mut late = Prediction::default();
        carry_continuation(&carried, 1.5, 0.005, 2.0, crate::Method::Physics, &mut late);
        assert!(late.samples.is_empty() && late.landing.is_none());
        carry_continuation(
            &Continuation::default(),
            1.0,
            0.005,
            2.0,
            crate::Method::Physics,
            &mut late,
        );
        assert!(late.samples.is_empty());
        // The horizon bounds it.
        let mut short = Prediction::default();
        carry_continuation(&carried, 1.0, 0.005, 0.1, crate::Method::Auto, &mut short);
        assert!(
            short.samples.last().unwrap().t <= 1.1 + 1e-9,
            "{:?}",
            short.samples.last()
        );
        assert!(
            short.landing.is_none(),
            "beyond the horizon: {:?}",
            short.landing
        );
    }

    /// The tilted plane z = 0.02 + 0.04 x of the observed-bounce tests.
    fn tilted_table() -> TablePlane {
        TablePlane {
            a: 0.02,
            b: 0.04,
            c: 0.0,
        }
    }

    /// The point `h` above [`tilted_table`] at (`x`, 0), time `t`.
    fn above_tilted(t: f64, x: f64, h: f64) -> Point {
        Point::new(t, x, 0.0, 0.02 + 0.04 * x + h)
    }

    #[test]
    fn a_bounce_is_seen_where_the_ball_comes_down_to_the_plane_and_goes_up_again() {
        // The plane z = 0.02 + 0.04 x, tilted; 125 Hz.
        let (plane, on) = (tilted_table(), above_tilted);
        let dt = 0.008;
        // Down at 3 m/s, the middle point 5 mm above the plane, up at 2.5 m/s.
        let (a, b, c) = (
            on(0.0, 0.0, 0.029),
            on(dt, 0.04, 0.005),
            on(2.0 * dt, 0.08, 0.025),
        );
        assert!(observed_bounce(&a, &b, &c, &plane));
        // Still falling, or still rising: no bounce.
        assert!(!observed_bounce(&a, &b, &on(2.0 * dt, 0.08, -0.01), &plane));
        assert!(!observed_bounce(&on(0.0, 0.0, 0.0), &b, &c, &plane));
        // A turn far above the plane (an apex upside down cannot happen; a hit near the apex can).
        let high = |p: Point| Point { z: p.z + 0.5, ..p };
        assert!(!observed_bounce(&high(a), &high(b), &high(c), &plane));
        // A ball resting on the plane with 2 mm of camera noise.
        let (r0, r1, r2) = (
            on(0.0, 0.0, 0.002),
            on(dt, 0.0, 0.0),
            on(2.0 * dt, 0.0, 0.002),
        );
        assert!(!observed_bounce(&r0, &r1, &r2, &plane));
        // Times that do not increase.
        assert!(!observed_bounce(&a, &b, &Point { t: b.t, ..c }, &plane));
    }

    #[test]
    fn a_bounce_between_two_frames_and_the_points_on_either_side_of_a_contact_are_seen() {
        // The plane z = 0.02 + 0.04 x, tilted; 125 Hz (the frames of tt-aarinkhadpe's shot 14:
        // 41, 14, 12, 30 mm above its table).
        let (plane, on) = (tilted_table(), above_tilted);
        let dt = 0.008;
        let p = [
            on(0.0, 0.0, 0.041),
            on(dt, 0.04, 0.014),
            on(2.0 * dt, 0.08, 0.012),
            on(3.0 * dt, 0.12, 0.030),
        ];
        // Neither triple shows it: 14 -> 12 mm is no fall, 12 -> 30 no rise after one.
        assert!(!observed_bounce(&p[0], &p[1], &p[2], &plane));
        assert!(!observed_bounce(&p[1], &p[2], &p[3], &plane));
        assert!(observed_bounce_between(&p[0], &p[1], &p[2], &p[3], &plane));
        let seen = bounce_completed_by(&p, &plane).expect("seen");
        assert!((seen.flight_start_t - 1.5 * dt).abs() < 1e-12, "{seen:?}");
        assert_eq!(seen.window_start_t, 0.0);
        // Three points through the contact: the flight after it begins at the latest.
        let three = [p[0], on(dt, 0.04, 0.005), on(2.0 * dt, 0.08, 0.025)];
        let seen = bounce_completed_by(&three, &plane).expect("seen");
        assert!((seen.flight_start_t - 1.5 * dt).abs() < 1e-12, "{seen:?}");
        // Far above the plane, or still falling at the end: none.
        let high = p.map(|q| Point { z: q.z + 0.3, ..q });
        assert!(bounce_completed_by(&high, &plane).is_none());
        assert!(bounce_completed_by(&p[..3], &plane).is_none());
        assert!(bounce_completed_by(&p[..1], &plane).is_none());

        // Where a fit may follow neither flight: the point the ball came down to, and the one
        // after it at the bottom.
        assert!(!contact_pending(&p[..1], &plane));
        assert!(contact_pending(&p[..2], &plane));
        assert!(contact_pending(&p[..3], &plane));
        // The first one up again from the bottom, 18 mm over one frame: a new flight, not pending
        // (it completes the bounce).
        assert!(!contact_pending(&p[1..4], &plane));
        // A frame 4 cm above the plane after the one that came down to it is no longer near it.
        assert!(!contact_pending(
            &[p[0], p[1], on(2.0 * dt, 0.08, 0.06)],
            &plane
        ));
        // High above the plane: never.
        assert!(!contact_pending(&high[..2], &plane));
        // Coming down slowly (a ball that only jitters near the plane): never.
        let resting = [
            on(0.0, 0.0, 0.003),
            on(dt, 0.0, 0.001),
            on(2.0 * dt, 0.0, 0.002),
        ];
        assert!(!contact_pending(&resting, &plane));
    }

    #[test]
    fn the_first_frame_up_after_a_lost_one_is_the_rebound() {
        let (plane, on) = (tilted_table(), above_tilted);
        let dt = 0.008;
        // tt-aarinkhadpe's shot 76: 62, 40, 14 mm above its table, a frame lost, then 50 mm.
        let recent = [
            on(0.0, 0.0, 0.062),
            on(dt, 0.04, 0.040),
            on(2.0 * dt, 0.08, 0.014),
        ];
        let next = on(4.0 * dt, 0.16, 0.050);
        let start = rebound_after_contact(&recent, &next, &plane);
        assert!(
            start.is_some_and(|t| (t - 3.0 * dt).abs() < 1e-12),
            "{start:?}"
        );
        // Higher than a rebound no faster than the fall (3.25 m/s for 16 ms, plus 3 cm) reaches.
        assert!(rebound_after_contact(&recent, &on(4.0 * dt, 0.16, 0.09), &plane).is_none());
        // Still coming down, or the latest point far from the plane: no rebound.
        assert!(rebound_after_contact(&recent, &on(4.0 * dt, 0.16, 0.005), &plane).is_none());
        let high = recent.map(|p| Point { z: p.z + 0.3, ..p });
        assert!(
            rebound_after_contact(
                &high,
                &Point {
                    z: next.z + 0.3,
                    ..next
                },
                &plane
            )
            .is_none()
        );
        // Two frames at the bottom (shot 14's 41, 14, 12 mm), then one lost: from the second.
        let flat = [
            on(0.0, 0.0, 0.041),
            on(dt, 0.04, 0.014),
            on(2.0 * dt, 0.08, 0.012),
        ];
        let start = rebound_after_contact(&flat, &on(4.0 * dt, 0.16, 0.05), &plane);
        assert!(
            start.is_some_and(|t| (t - 1.5 * dt).abs() < 1e-12),
            "{start:?}"
        );
        assert!(rebound_after_contact(&flat[..1], &next, &plane).is_none());
    }

    /// A prediction on a 5 ms grid after `last_t`, falling at 3 m/s onto z = 0 from `z0`: its
    /// samples end with the contact, which its landing is; the continuation goes up at 2 m/s from
    /// the contact to a second one at 0.4 s after it.
    fn falling_prediction(last_t: f64, z0: f64) -> (Prediction, Continuation) {
        let contact_t = last_t + z0 / 3.0;
        let mut pred = Prediction::default();
        let mut k = 1.0;
        while last_t + k * 0.005 < contact_t {
            let t = last_t + k * 0.005;
            pred.samples
                .push(Point::new(t, t, 0.0, z0 - 3.0 * (t - last_t)));
            k += 1.0;
        }
        let contact = Point::new(contact_t, contact_t, 0.0, 0.0);
        pred.samples.push(contact);
        pred.landing = Some(Landing {
            point: contact,
            time_to_landing: contact_t - last_t,
            uncertainty: None,
        });
        let mut cont = Continuation::with_capacity(200);
        cont.samples.push(contact);
        let up = |s: f64| 2.0 * s - 5.0 * s * s;
        let mut t = last_t + k * 0.005;
        while t < contact_t + 0.4 {
            cont.samples.push(Point::new(t, t, 0.0, up(t - contact_t)));
            k += 1.0;
            t = last_t + k * 0.005;
        }
        let second = Point::new(contact_t + 0.4, contact_t + 0.4, 0.0, 0.0);
        cont.samples.push(second);
        cont.second_landing = Some(Landing {
            point: second,
            time_to_landing: second.t - last_t,
            uncertainty: None,
        });
        (pred, cont)
    }

    #[test]
    fn a_ball_less_than_a_step_from_the_surface_lands_before_the_first_sample() {
        let plane = TablePlane::level(0.02);
        // 9 mm above the plane, falling at 3 m/s: the method's samples (5 ms apart) end at its own
        // landing 3 ms later, the only sample.
        let last = Point::new(1.0, 0.0, 0.0, 0.029);
        let mut pred = Prediction {
            samples: vec![Point::new(1.003, 0.009, 0.0, 0.02)],
            ..Prediction::default()
        };
        assert!(crate::bounce_predict::landing_on_plane(&pred.samples, &plane).is_none());
        let vel = land_on_surface(&plane, &last, &mut pred).expect("lands");
        let l = pred.landing.expect("the landing");
        assert!((l.point.t - 1.003).abs() < 1e-12 && (l.time_to_landing - 0.003).abs() < 1e-12);
        assert!(
            (vel - Vector3::new(3.0, 0.0, -3.0)).norm() < 1e-9,
            "{vel:?}"
        );
        assert_eq!(pred.samples, vec![l.point]);
    }

    #[test]
    fn a_prediction_is_seen_from_a_later_point_before_and_after_its_contact() {
        let (mut pred, mut cont) = falling_prediction(1.0, 0.05);
        let contact = pred.landing.unwrap().point;
        let second = cont.second_landing.unwrap().point;
        // 8 ms later, the contact still 8.7 ms ahead: the same flight on the new grid.
        let now = 1.008;
        assert_eq!(
            advance_to(&mut pred, &mut cont, now, 0.005, 2.0),
            Advanced::BeforeContact
        );
        assert!(
            (pred.samples[0].t - 1.013).abs() < 1e-12,
            "{:?}",
            pred.samples[0]
        );
        for s in &pred.samples[..pred.samples.len() - 1] {
            assert!((s.z - (0.05 - 3.0 * (s.t - 1.0))).abs() < 1e-9, "{s:?}");
            assert!((s.x - s.t).abs() < 1e-9);
        }
        assert_eq!(*pred.samples.last().unwrap(), contact);
        assert_eq!(pred.samples.len(), 2, "1.013, then the contact at 1.0167");
        let l = pred.landing.unwrap();
        assert!((l.time_to_landing - (contact.t - now)).abs() < 1e-12);
        let l2 = cont.second_landing.unwrap();
        assert!((l2.time_to_landing - (second.t - now)).abs() < 1e-12);

        // 24 ms later, the contact 7 ms past: the flight after it, on the new grid.
        let (mut pred, mut cont) = falling_prediction(1.0, 0.05);
        let now = 1.024;
        assert_eq!(
            advance_to(&mut pred, &mut cont, now, 0.005, 2.0),
            Advanced::AfterContact
        );
        assert!(cont.samples.is_empty() && cont.second_landing.is_none());
        assert!((pred.samples[0].t - 1.029).abs() < 1e-12);
        let up = |s: f64| 2.0 * s - 5.0 * s * s;
        for s in &pred.samples[..pred.samples.len() - 1] {
            // Linear between samples 5 ms apart: within 0.005^2 / 8 * 10 m/s^2 of the parabola.
            assert!((s.z - up(s.t - contact.t)).abs() < 4e-5, "{s:?}");
        }
        assert_eq!(*pred.samples.last().unwrap(), second);
        let l = pred.landing.unwrap();
        assert_eq!(l.point, second);
        assert!((l.time_to_landing - (second.t - now)).abs() < 1e-12);

        // Past the flight after the contact too: warming up, no samples.
        let (mut pred, mut cont) = falling_prediction(1.0, 0.05);
        assert_eq!(
            advance_to(&mut pred, &mut cont, 1.6, 0.005, 2.0),
            Advanced::AfterContact
        );
        assert_eq!(pred.status, crate::PredictionStatus::WarmingUp);
        assert!(pred.samples.is_empty() && pred.landing.is_none());
    }

    #[test]
    fn resampling_in_place_agrees_with_interpolating_a_copy() {
        // Grids of every phase against the original's, including samples that end off the grid.
        for case in 0..200u32 {
            let phase = f64::from(case % 20) * 0.00025;
            let n = 5 + (case as usize * 7) % 60;
            let src: Vec<Point> = (0..n)
                .map(|k| {
                    let t = 1.0 + 0.005 * (k + 1) as f64 + if k + 1 == n { -0.0013 } else { 0.0 };
                    Point::new(t, t.sin(), (3.0 * t).cos(), t * t)
                })
                .collect();
            let now = 1.0 + phase + f64::from(case % 3) * 0.005;
            let mut got = src.clone();
            resample_after(&mut got, now, 0.005, 2.0);
            let mut k = 1.0;
            let mut want = Vec::new();
            loop {
                let t = now + k * 0.005;
                k += 1.0;
                if t > src[n - 1].t + 1e-12 {
                    break;
                }
                if t < src[0].t {
                    continue;
                }
                let i = src.iter().rposition(|p| p.t <= t).unwrap();
                let (a, b) = (src[i], src[(i + 1).min(n - 1)]);
                let w = if b.t > a.t {
                    (t - a.t) / (b.t - a.t)
                } else {
                    0.0
                };
                want.push(Point::new(
                    t,
                    a.x + w * (b.x - a.x),
                    a.y + w * (b.y - a.y),
                    a.z + w * (b.z - a.z),
                ));
            }
            assert_eq!(got.len(), want.len(), "case {case}");
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g.t - w.t).abs() < 1e-12
                        && (g.x - w.x).abs() < 1e-12
                        && (g.y - w.y).abs() < 1e-12
                        && (g.z - w.z).abs() < 1e-12,
                    "case {case}: {g:?} {w:?}"
                );
            }
        }
    }

    #[test]
    fn surfaces_are_checked() {
        assert!(
            validate_surface(&TablePlane {
                a: 0.76,
                b: 0.02,
                c: -0.01
            })
            .is_ok()
        );
        assert_eq!(
            validate_surface(&TablePlane {
                a: f64::NAN,
                b: 0.0,
                c: 0.0
            })
            .map_err(|e| e.to_string()),
            Err("surface.z0 is NaN, not a finite number".to_string())
        );
        assert!(matches!(
            validate_surface(&TablePlane {
                a: 0.0,
                b: 0.9,
                c: 0.5
            }),
            Err(SurfaceError::TooSteep { .. })
        ));
        assert!(matches!(
            validate_surface(&TablePlane {
                a: 0.0,
                b: f64::INFINITY,
                c: 0.0
            }),
            Err(SurfaceError::NonFinite {
                field: "slope_x",
                ..
            })
        ));
    }

    /// A flight sampled from `start` by the shared integrator, bounced on `plane` with the same
    /// constants the continuation uses: the continuation of its pre-bounce samples must land where
    /// the integrator's second contact is.
    #[test]
    fn continuation_of_a_simulated_flight_lands_where_the_simulator_does() {
        let p = params();
        let plane = TablePlane {
            a: 0.05,
            b: -0.04,
            c: 0.03,
        };
        let aero = Aero {
            drag_k: p.drag_k,
            magnus_k: p.magnus_k,
            spin_decay: p.spin_decay,
        };
        let spin = Vector3::new(-150.0, 40.0, 10.0);
        let start = BallState {
            pos: Vector3::new(0.1, -1.2, 0.35),
            vel: Vector3::new(0.3, 4.0, 0.8),
            spin,
        };
        // Ground truth: RK4 at 0.1 ms, bounce on the plane at the bisected contact, RK4 again.
        let dt = 1e-4;
        let mut s = start;
        let mut t = 0.0;
        let mut bounced = 0;
        let mut truth = Vec::new();
        let model = BounceModel {
            surface: Surface {
                restitution: p.restitution,
                friction: p.friction,
            },
            radius: p.radius,
            inertia_factor: p.inertia_factor,
            aero,
        };
        while bounced < 2 && t < 3.0 {
            let next = rk4_step(&aero, &s, dt);
            if plane.distance(&s.pos) > 0.0 && plane.distance(&next.pos) <= 0.0 {
                let f =
                    plane.distance(&s.pos) / (plane.distance(&s.pos) - plane.distance(&next.pos));
                let at = rk4_step(&aero, &s, f * dt);
                truth.push((t + f * dt, at.pos));
                bounced += 1;
                s = bounce_on_plane(&at, &plane, &model);
                s = rk4_step(&aero, &s, (1.0 - f) * dt);
            } else {
                s = next;
            }
            t += dt;
        }
        assert_eq!(truth.len(), 2);
        // The prediction: exact samples of the pre-bounce flight every 5 ms from t = 0, sampled to
        // below the plane, and the exact fitted state (as a physics fit would give it).
        let step = 0.005;
        let mut pred = Prediction::default();
        let mut st = start;
        for k in 1..200 {
            for _ in 0..50 {
                st = rk4_step(&aero, &st, step / 50.0);
            }
            pred.samples
                .push(Point::new(k as f64 * step, st.pos.x, st.pos.y, st.pos.z));
            if plane.distance(&st.pos) < -0.05 {
                break;
            }
        }
        let last = Point::new(0.0, start.pos.x, start.pos.y, start.pos.z);
        let vel = land_on_surface(&plane, &last, &mut pred).expect("lands");
        let landing = pred.landing.expect("landing");
        assert!(
            (landing.point.t - truth[0].0).abs() < 1e-4,
            "{landing:?} vs {:?}",
            truth[0]
        );
        assert!(
            plane
                .distance(&Vector3::new(
                    landing.point.x,
                    landing.point.y,
                    landing.point.z
                ))
                .abs()
                < 1e-4
        );
        assert_eq!(pred.samples.last(), Some(&landing.point));
        let fitted = SpinState {
            t: 0.0,
            pos: start.pos,
            vel: start.vel,
            magnus: spin * p.magnus_k,
            drag_k: p.drag_k,
        };
        let input = ContinuationInput {
            params: &p,
            plane: &plane,
            last_t: 0.0,
            step,
            horizon: 2.0,
            sample_vel: vel,
            fitted: Some(fitted),
            fitted_spin_decay: p.spin_decay,
            fitted_cov: None,
            magnus_prior: [0.0; 3],
            gravity: crate::physics::DOWN,
            corrections: &[],
            observed: Observed::NONE,
        };
        let mut out = Continuation::with_capacity(402);
        continue_through_bounce(&input, &pred, &mut out);
        let second = out.second_landing.expect("second landing");
        let d = (Vector3::new(second.point.x, second.point.y, second.point.z) - truth[1].1).norm();
        // The only differences: the contact from 5 ms samples, constant Magnus before the bounce
        // (spin decay 0.05/s over 0.3 s: 1.5 %).
        assert!(
            d < 0.01,
            "second landing {second:?} vs {:?}: {d} m",
            truth[1]
        );
        assert!((second.point.t - truth[1].0).abs() < 0.003);
        let c = out.contact.expect("contact");
        assert_eq!(c.source, ContactSource::PhysicsFit);
        assert!((c.spin_in - spin).norm() < 0.03 * spin.norm());
        assert!(plane.normal().dot(&c.vel_out) > 0.0);
        // Samples: the contact, then the grid, then the second landing; all above the plane.
        assert_eq!(out.samples[0], landing.point);
        assert_eq!(out.samples.last(), Some(&second.point));
        assert!(out.samples.windows(2).all(|w| w[1].t > w[0].t));
        let grid = out.samples[1].t / step;
        assert!((grid - grid.round()).abs() < 1e-9);
        assert!(
            out.samples[1..out.samples.len() - 1]
                .iter()
                .all(|q| plane.distance(&Vector3::new(q.x, q.y, q.z)) > 0.0)
        );
        assert!(out.samples.len() <= out.samples.capacity() && out.samples.capacity() == 402);

        // spin_in = prior: the fit's velocity, the prior's spin (zero here), not the fitted spin.
        let prior_params = BounceParams {
            spin_in: crate::model::SpinIn::Prior,
            ..p
        };
        let with_prior = ContinuationInput {
            params: &prior_params,
            ..input
        };
        continue_through_bounce(&with_prior, &pred, &mut out);
        let c = out.contact.expect("contact");
        assert_eq!(c.source, ContactSource::PhysicsFit);
        assert_eq!(c.spin_in, Vector3::zeros());
        let d = (c.vel_in - fitted.advanced(landing.point.t).vel).norm();
        assert!(d < 1e-9, "{d} m/s");

        // Without the fit: velocity from the samples, spin from the prior (zero here): still a
        // bounce and a second landing, farther from the truth (topspin ignored).
        let no_fit = ContinuationInput {
            fitted: None,
            ..input
        };
        continue_through_bounce(&no_fit, &pred, &mut out);
        let c = out.contact.expect("contact");
        assert_eq!(c.source, ContactSource::Samples);
        assert_eq!(c.spin_in, Vector3::zeros());
        assert!((c.vel_in - fitted.advanced(landing.point.t).vel).norm() < 0.05);
        assert!(out.second_landing.is_some());
    }

    /// The post-bounce flight (one RK4 step per 5 ms sample, the second contact on the step's
    /// Hermite interpolant) against RK4 at 0.1 ms from the same rebound, for hard-hit balls of four
    /// sports: every sample within 1 micrometre, the second landing within 1 microsecond.
    #[test]
    fn gravity_of_a_frame_is_along_the_level_surfaces_downward_normal() {
        let down: [f64; 3] = crate::physics::DOWN.into();
        assert_eq!(gravity_of_frame(None), down);
        assert_eq!(gravity_of_frame(Some(&TablePlane::level(0.7))), down);
        let plane = TablePlane {
            a: 0.04,
            b: -0.041,
            c: -0.017,
        };
        let g = Vector3::from(gravity_of_frame(Some(&plane)));
        assert!((g.norm() - crate::units::G).abs() < 1e-12);
        // Perpendicular to the plane (to any vector in it) and pointing down.
        let along_x = Vector3::new(1.0, 0.0, plane.b);
        let along_y = Vector3::new(0.0, 1.0, plane.c);
        assert!(g.dot(&along_x).abs() < 1e-12 && g.dot(&along_y).abs() < 1e-12);
        assert!(g.z < 0.0 && g.x < 0.0 && g.y < 0.0, "{g:?}");
        assert_eq!(BounceSetup::default().gravity, down);
    }

    #[test]
    fn post_bounce_flight_matches_a_fine_integration() {
        use crate::physics::balls::{BADMINTON, PICKLEBALL, TENNIS};
        let tilted = TablePlane {
            a: 0.039,
            b: -0.041,
            c: -0.017,
        };
        let cases = [
            (TABLE_TENNIS, tilted, [0.4, 4.5, -2.5], [-150.0, 20.0, 10.0]),
            (
                TABLE_TENNIS,
                tilted,
                [1.0, 11.0, -4.0],
                [-600.0, 50.0, 80.0],
            ),
            (
                BADMINTON,
                TablePlane::level(0.0),
                [1.0, 12.0, -8.0],
                [0.0; 3],
            ),
            (
                TENNIS,
                TablePlane::level(0.03),
                [1.0, 25.0, -6.0],
                [-300.0, 40.0, 30.0],
            ),
            (
                PICKLEBALL,
                TablePlane::level(0.04),
                [0.5, 10.0, -4.0],
                [-150.0, 10.0, 10.0],
            ),
        ];
        for (spec, plane, vel, spin) in cases {
            let p = BounceParams::from_spec(&spec);
            // The contact 3.7 ms after the latest point (off the 5 ms grid).
            let (last_t, contact_t, step, horizon) = (10.0, 10.0037, 0.005, 2.0);
            let (x, y) = (0.2, 0.5);
            let point = Point::new(contact_t, x, y, plane.z_at(x, y));
            let pos = Vector3::new(point.x, point.y, point.z);
            let pred = Prediction {
                samples: vec![point],
                landing: Some(Landing {
                    point,
                    time_to_landing: contact_t - last_t,
                    uncertainty: None,
                }),
                ..Prediction::default()
            };
            // The physics fit at the latest point, 3.7 ms before the contact (off the 5 ms grid).
            let fitted = SpinState {
                t: last_t,
                pos,
                vel: Vector3::from(vel),
                magnus: Vector3::from(spin) * p.magnus_k,
                drag_k: p.drag_k,
            };
            let input = ContinuationInput {
                params: &p,
                plane: &plane,
                last_t,
                step,
                horizon,
                sample_vel: fitted.vel,
                fitted: Some(fitted),
                fitted_spin_decay: p.spin_decay,
                fitted_cov: None,
                magnus_prior: [0.0; 3],
                gravity: crate::physics::DOWN,
                corrections: &[],
                observed: Observed::NONE,
            };
            let mut out = Continuation::with_capacity(402);
            continue_through_bounce(&input, &pred, &mut out);
            let c = out.contact.expect("contact");
            assert_eq!(c.source, ContactSource::PhysicsFit);
            let second = out.second_landing.expect("second landing");
            // The reference: RK4 at 0.1 ms from the same rebound, on the same grid.
            let aero = Aero {
                drag_k: p.drag_k,
                magnus_k: p.magnus_k,
                spin_decay: p.spin_decay,
            };
            let mut s = BallState {
                pos,
                vel: c.vel_out,
                spin: c.spin_out,
            };
            let mut t = contact_t;
            let mut worst: f64 = 0.0;
            let mut landing = None;
            'grid: for q in &out.samples[1..out.samples.len() - 1] {
                let n = ((q.t - t) / 1e-4).ceil().max(1.0);
                let dt = (q.t - t) / n;
                for _ in 0..n as usize {
                    let next = rk4_step(&aero, &s, dt);
                    if plane.distance(&next.pos) <= 0.0 {
                        landing = Some((t, s, dt));
                        break 'grid;
                    }
                    s = next;
                    t += dt;
                }
                t = q.t;
                worst = worst.max((s.pos - Vector3::new(q.x, q.y, q.z)).norm());
            }
            assert!(
                landing.is_none(),
                "{}: reference landed first",
                spec.ball_type
            );
            // Past the last grid sample to the contact, then bisected to 1e-12 s.
            while landing.is_none() {
                let next = rk4_step(&aero, &s, 1e-4);
                if plane.distance(&next.pos) <= 0.0 {
                    landing = Some((t, s, 1e-4));
                } else {
                    s = next;
                    t += 1e-4;
                }
            }
            let (t_ref, s_ref, dt) = landing.expect("reference landing");
            let (mut lo, mut hi) = (0.0, dt);
            while hi - lo > 1e-12 {
                let mid = 0.5 * (lo + hi);
                if plane.distance(&rk4_step(&aero, &s_ref, mid).pos) > 0.0 {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            let at = rk4_step(&aero, &s_ref, hi);
            let name = spec.ball_type;
            assert!(
                out.samples.len() > 20,
                "{name}: {} samples",
                out.samples.len()
            );
            let dt_landing = second.point.t - (t_ref + hi);
            assert!(worst < 1e-6, "{name}: samples {worst} m from the reference");
            assert!(
                dt_landing.abs() < 1e-6,
                "{name}: second landing {dt_landing} s off"
            );
            let dp = Vector3::new(second.point.x, second.point.y, second.point.z) - at.pos;
            assert!(
                dp.norm() < 1e-5,
                "{name}: second landing {} m off",
                dp.norm()
            );
        }
    }

    /// The crossing of exactly cubic heights is their first root in the step; a step that stays
    /// above the plane has none, one that dips below it inside has one.
    #[test]
    fn first_crossing_finds_the_first_root() {
        // y(u) = -(u - 0.3)(u - 0.5)(u - 0.9) on [0, 1]: down at 0.3, up at 0.5, down at 0.9.
        let y = |u: f64| -(u - 0.3) * (u - 0.5) * (u - 0.9);
        let dy = |u: f64| -((u - 0.5) * (u - 0.9) + (u - 0.3) * (u - 0.9) + (u - 0.3) * (u - 0.5));
        let tau = first_crossing(y(0.0), dy(0.0), y(1.0), dy(1.0), 1.0).expect("crossing");
        assert!((tau - 0.3).abs() < 1e-12, "{tau}");
        // Scaled to a 5 ms step: tau scales with h.
        let h = 0.005;
        let tau = first_crossing(y(0.0), dy(0.0) / h, y(1.0), dy(1.0) / h, h).expect("crossing");
        assert!((tau - 0.3 * h).abs() < 1e-14, "{tau}");
        // Ending above the plane after dipping through it (on [0, 0.7]: down at 0.3, up at 0.5).
        let tau = first_crossing(y(0.0), dy(0.0), y(0.7), dy(0.7), 0.7).expect("dip");
        assert!((tau - 0.3).abs() < 1e-12, "{tau}");
        // A straight fall: the linear root.
        let tau = first_crossing(0.01, -2.0, -0.02, -2.0, 0.015).expect("crossing");
        assert!((tau - 0.005).abs() < 1e-15, "{tau}");
        // Above the plane throughout (a rise, a fall that stops short, a hump), or starting on or
        // below it.
        assert_eq!(first_crossing(0.01, 2.0, 0.03, 2.0, 0.01), None);
        assert_eq!(first_crossing(0.03, -2.0, 0.001, -1.0, 0.01), None);
        assert_eq!(first_crossing(0.001, 1.0, 0.001, -1.0, 0.01), None);
        assert_eq!(first_crossing(-0.01, -2.0, -0.02, -2.0, 0.015), None);
        assert_eq!(first_crossing(0.0, -2.0, -0.02, -2.0, 0.015), None);
    }

    /// Random steps (heights and rates of a 5 ms step, mostly near the plane): the crossing is the
    /// first zero of the interpolant found by a dense scan, and none is found where the scan finds
    /// the interpolant above the plane throughout.
    #[test]
    fn first_crossing_agrees_with_a_dense_scan() {
        let mut seed: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut uniform = |lo: f64, hi: f64| {
            seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            lo + (hi - lo) * ((seed >> 11) as f64 / (1u64 << 53) as f64)
        };
        let h = 0.005;
        let (mut found, mut none) = (0, 0);
        for _ in 0..3000 {
            let (y0, y1) = (uniform(0.0, 0.01), uniform(-0.01, 0.01));
            let (m0, m1) = (uniform(-4.0, 4.0), uniform(-4.0, 4.0));
            if y0 == 0.0 {
                continue;
            }
            let (d0, d1) = (h * m0, h * m1);
            let c = [
                y0,
                d0,
                -3.0 * y0 - 2.0 * d0 + 3.0 * y1 - d1,
                2.0 * y0 + d0 - 2.0 * y1 + d1,
            ];
            let f = |u: f64| c[0] + u * (c[1] + u * (c[2] + u * c[3]));
            let n = 20_000;
            let scan = (1..=n).map(|i| i as f64 / n as f64).find(|&u| f(u) <= 0.0);
            let got = first_crossing(y0, m0, y1, m1, h);
            match (scan, got) {
                (Some(u), Some(tau)) => {
                    found += 1;
                    // The zero lies in the scan's last interval, and the interpolant is at zero.
                    let v = tau / h;
                    assert!(
                        v > u - 1.5 / n as f64 && v <= u + 1e-12,
                        "{c:?}: {v} vs scan {u}"
                    );
                    assert!(f(v).abs() < 1e-12, "{c:?}: f({v}) = {}", f(v));
                }
                (None, None) => none += 1,
                // A dip too shallow or short for the scan: the interpolant touches zero there.
                (None, Some(tau)) => assert!(f(tau / h).abs() < 1e-12, "{c:?}: {tau}"),
                (Some(u), None) => panic!("{c:?}: missed the zero near u = {u}"),
            }
        }
        assert!(
            found > 1000 && none > 300,
            "{found} crossings, {none} without"
        );
    }

    #[test]
    fn no_landing_or_no_rebound_gives_no_samples() {
        let p = BounceParams {
            restitution: 0.0,
            friction: 0.0,
            ..params()
        };
        let plane = TablePlane::level(0.0);
        let mut pred = Prediction {
            samples: vec![
                Point::new(0.005, 0.0, 0.0, 0.01),
                Point::new(0.01, 0.0, 0.0, 0.0),
            ],
            ..Prediction::default()
        };
        let input = ContinuationInput {
            params: &p,
            plane: &plane,
            last_t: 0.0,
            step: 0.005,
            horizon: 1.0,
            sample_vel: Vector3::new(0.0, 0.0, -2.0),
            fitted: None,
            fitted_spin_decay: 0.0,
            fitted_cov: None,
            magnus_prior: [0.0; 3],
            gravity: crate::physics::DOWN,
            corrections: &[],
            observed: Observed::NONE,
        };
        let mut out = Continuation::with_capacity(300);
        continue_through_bounce(&input, &pred, &mut out);
        assert_eq!(out, Continuation::with_capacity(0), "no landing: nothing");
        land_on_surface(&plane, &Point::new(0.0, 0.0, 0.0, 0.02), &mut pred).expect("lands");
        continue_through_bounce(&input, &pred, &mut out);
        assert!(out.contact.is_some());
        assert!(
            out.samples.is_empty() && out.second_landing.is_none(),
            "{out:?}"
        );
    }

    /// A learned rebound correction adds its velocity change to the rebound, the flight after the
    /// bounce follows it, and what it saw of the bounce is kept (with or without a correction).
    #[test]
    fn a_rebound_correction_changes_the_rebound_velocity_and_the_flight_after_it() {
        use crate::rebound_correction::{FEATURE_NAMES, FEATURES, ReboundCorrection, features};
        let p = params();
        let plane = TablePlane::level(0.0);
        let mut pred = Prediction {
            samples: vec![
                Point::new(0.005, 0.0, 0.02, 0.01),
                Point::new(0.01, 0.0, 0.04, 0.0),
            ],
            ..Prediction::default()
        };
        land_on_surface(&plane, &Point::new(0.0, 0.0, 0.0, 0.02), &mut pred).expect("lands");
        let plain = ContinuationInput {
            params: &p,
            plane: &plane,
            last_t: 0.0,
            step: 0.005,
            horizon: 1.0,
            sample_vel: Vector3::new(0.0, 4.0, -2.0),
            fitted: None,
            fitted_spin_decay: 0.0,
            fitted_cov: None,
            magnus_prior: [0.0; 3],
            gravity: crate::physics::DOWN,
            corrections: &[],
            observed: Observed::NONE,
        };
        let mut before = Continuation::with_capacity(300);
        continue_through_bounce(&plain, &pred, &mut before);
        let seen = before.correction_input.expect("kept without a correction");
        assert_eq!(before.velocity_correction, None);
        // One training row at this very bounce: the regression gives intercept + alpha there.
        let c = ReboundCorrection {
            crossing_z: 0.25,
            features: FEATURE_NAMES.iter().map(|s| s.to_string()).collect(),
            mean: [0.0; FEATURES],
            scale: [1.0; FEATURES],
            intercept: [0.0, 0.0],
            length: 1.0,
            linear: 0.0,
            max_norm: 1.0,
            rows: vec![features(&seen)],
            alpha: vec![[0.2, -0.3]],
            observed_from_s: None,
            observed_below_s: None,
            points_from: None,
            points_below: None,
            residual_std: None,
            fit_scale: None,
            time_intercept: None,
            time_length: None,
            time_linear: None,
            time_max_s: None,
            time_alpha: None,
            time_spread_scale: None,
        };
        let corrected = ContinuationInput {
            corrections: std::slice::from_ref(&c),
            ..plain
        };
        let mut after = Continuation::with_capacity(300);
        continue_through_bounce(&corrected, &pred, &mut after);
        let dv = after.velocity_correction.expect("applied");
        assert!((dv - c.velocity_change(&seen)).norm() < 1e-15 && dv.norm() > 0.3);
        let (b, a) = (
            before.contact.expect("contact"),
            after.contact.expect("contact"),
        );
        assert!(
            (a.vel_out - b.vel_out - dv).norm() < 1e-12,
            "{a:?} vs {b:?}"
        );
        assert_eq!(a.vel_in, b.vel_in);
        // Horizontal only: the flight after the bounce keeps its heights and moves sideways by
        // about dv times the time since the contact.
        let (qb, qa) = (before.samples[20], after.samples[20]);
        assert!((qa.z - qb.z).abs() < 1e-3, "{qa:?} vs {qb:?}");
        let moved = Vector3::new(qa.x - qb.x, qa.y - qb.y, 0.0);
        let dt = qa.t - before.samples[0].t;
        assert!(
            (moved - dv * dt).norm() < 0.1 * dv.norm() * dt,
            "{moved:?} vs {dv:?} x {dt}"
        );
    }

    /// A correction's time part moves the flight after the bounce in time along its path: the
    /// rise through its height `dt` earlier, every sample on the path flown without it and on the
    /// prediction's grid, the second landing at the same place `dt` earlier; a step of more than
    /// half the time to that rise changes nothing.
    #[test]
    fn a_time_correction_moves_the_flight_after_the_bounce_along_its_path() {
        use crate::bounce_predict::rising_crossing;
        use crate::rebound_correction::{FEATURE_NAMES, FEATURES, ReboundCorrection, features};
        let p = params();
        let plane = TablePlane::level(0.0);
        let mut pred = Prediction {
            samples: vec![
                Point::new(0.005, 0.0, 0.02, 0.01),
                Point::new(0.01, 0.0, 0.04, 0.0),
            ],
            ..Prediction::default()
        };
        land_on_surface(&plane, &Point::new(0.0, 0.0, 0.0, 0.02), &mut pred).expect("lands");
        let plain = ContinuationInput {
            params: &p,
            plane: &plane,
            last_t: 0.0,
            step: 0.005,
            horizon: 1.0,
            sample_vel: Vector3::new(0.0, 4.0, -2.0),
            fitted: None,
            fitted_spin_decay: 0.0,
            fitted_cov: None,
            magnus_prior: [0.0; 3],
            gravity: crate::physics::DOWN,
            corrections: &[],
            observed: Observed::NONE,
        };
        let mut before = Continuation::with_capacity(300);
        continue_through_bounce(&plain, &pred, &mut before);
        let seen = before.correction_input.expect("a contact");
        let z = 0.08;
        let correction = |dt: f64| ReboundCorrection {
            crossing_z: z,
            features: FEATURE_NAMES.iter().map(|s| s.to_string()).collect(),
            mean: [0.0; FEATURES],
            scale: [1.0; FEATURES],
            intercept: [0.0, 0.0],
            length: 1.0,
            linear: 0.0,
            max_norm: 1.0,
            rows: vec![features(&seen)],
            alpha: vec![[0.0, 0.0]],
            observed_from_s: None,
            observed_below_s: None,
            points_from: None,
            points_below: None,
            residual_std: None,
            fit_scale: None,
            time_intercept: Some(dt),
            time_length: Some(1.0),
            time_linear: Some(0.0),
            time_max_s: Some(0.5),
            time_alpha: Some(vec![0.0]),
            time_spread_scale: None,
        };
        let vec3 = |p: &Point| Vector3::new(p.x, p.y, p.z);
        let contact_t = before.samples[0].t;
        let rise = |c: &Continuation| rising_crossing(&c.samples, z, contact_t).expect("rises");
        let t_before = rise(&before).t;
        assert!(before.second_landing.is_some());
        for dt in [-0.02, 0.015] {
            let c = correction(dt);
            let input = ContinuationInput {
                corrections: std::slice::from_ref(&c),
                ..plain
            };
            let mut after = Continuation::with_capacity(300);
            continue_through_bounce(&input, &pred, &mut after);
            assert!(
                ((rise(&after).t - t_before) - dt).abs() < 2e-4,
                "dt {dt}: moved {}",
                rise(&after).t - t_before
            );
            assert_eq!(after.samples[0], before.samples[0]);
            assert!(after.scratch.is_empty());
            let (sb, sa) = (
                before.second_landing.expect("a second landing"),
                after.second_landing.expect("a second landing"),
            );
            assert!(
                ((sa.point.t - sb.point.t) - dt).abs() < 1e-12,
                "{sa:?} vs {sb:?}"
            );
            assert_eq!(
                (sa.point.x, sa.point.y, sa.point.z),
                (sb.point.x, sb.point.y, sb.point.z)
            );
            assert_eq!(after.samples.last(), Some(&sa.point));
            // On the grid, in order, on the path flown without the change.
            let inner = &after.samples[1..after.samples.len() - 1];
            for w in after.samples.windows(2) {
                assert!(w[1].t > w[0].t);
            }
            for q in inner {
                let k = q.t / plain.step;
                assert!((k - k.round()).abs() < 1e-9, "{q:?} off the grid");
                let off = before
                    .samples
                    .windows(2)
                    .map(|w| {
                        let (a, b) = (vec3(&w[0]), vec3(&w[1]));
                        let f =
                            ((vec3(q) - a).dot(&(b - a)) / (b - a).norm_squared()).clamp(0.0, 1.0);
                        (a + (b - a) * f - vec3(q)).norm()
                    })
                    .fold(f64::INFINITY, f64::min);
                assert!(off < 1e-4, "{q:?} is {off} m off the path");
            }
        }
        // Too large a step: nothing moves.
        let c = correction(-0.4);
        let input = ContinuationInput {
            corrections: std::slice::from_ref(&c),
            ..plain
        };
        let mut after = Continuation::with_capacity(300);
        continue_through_bounce(&input, &pred, &mut after);
        assert_eq!(after.samples, before.samples);
    }

    /// Garwin bounces (the physical bounce of these params) of balls coming in from every direction
    /// of play, learned as a linear map in the contact's axes: the continuation with the map must
    /// rebound and land where the continuation with the physical bounce does, for new bounces.
    #[test]
    fn a_bounce_map_learned_on_simulated_garwin_bounces_reproduces_them() {
        let physical = BounceParams {
            restitution: 0.925,
            friction: 0.09,
            ..params()
        };
        let plane = TablePlane::level(0.02);
        let bounce = |f: f64| {
            // Heading anywhere on the circle; forward speed, descent and topspin varying; a little
            // sidespin and sideways velocity (the slip stays forward: one friction regime).
            let heading = 2.4 * f;
            let (sin, cos) = heading.sin_cos();
            let fwd = 3.2 + 0.4 * (1.3 * f).cos();
            let side = 0.1 * (0.7 * f).sin();
            let vel = Vector3::new(
                cos * fwd - sin * side,
                sin * fwd + cos * side,
                -1.9 - 0.3 * (0.4 * f).sin(),
            );
            // Magnus vector in the flight frame (x forward, y left, z up; mostly about the side
            // axis), then in world axes.
            let (m_fwd, m_left, m_up) = (
                0.05 * (0.9 * f).cos(),
                -0.3 - 0.2 * (1.1 * f).sin(),
                0.05 * (0.5 * f).sin(),
            );
            let magnus = Vector3::new(cos * m_fwd - sin * m_left, sin * m_fwd + cos * m_left, m_up);
            let state = BallState {
                pos: Vector3::new(0.3 * f.sin(), 0.2 * f.cos(), 0.02),
                vel,
                spin: magnus / physical.magnus_k,
            };
            (state, magnus)
        };
        let model = BounceModel {
            surface: Surface {
                restitution: physical.restitution,
                friction: physical.friction,
            },
            radius: physical.radius,
            inertia_factor: physical.inertia_factor,
            aero: Aero {
                drag_k: physical.drag_k,
                magnus_k: physical.magnus_k,
                spin_decay: physical.spin_decay,
            },
        };
        let samples: Vec<MapSample> = (0..60)
            .map(|k| {
                let (s, magnus_in) = bounce(k as f64);
                let after = bounce_on_plane(&s, &plane, &model);
                MapSample {
                    vel_in: s.vel,
                    magnus_in,
                    vel_out: after.vel,
                    magnus_out: after.spin * physical.magnus_k,
                }
            })
            .collect();
        let map = fit_bounce_map(&samples, 1e-6).expect("60 bounces");
        let learned = BounceParams {
            map: Some(map),
            ..physical
        };
        assert!(learned.validate().is_ok());
        assert!(fit_bounce_map(&samples[..7], 1e-6).is_err());
        let mut worst: f64 = 0.0;
        for k in 0..40 {
            // New bounces between the training ones.
            let (s, magnus) = bounce(k as f64 + 0.37);
            let point = Point::new(0.0, s.pos.x, s.pos.y, s.pos.z);
            let pred = Prediction {
                samples: vec![point],
                landing: Some(Landing {
                    point,
                    time_to_landing: 0.0,
                    uncertainty: None,
                }),
                ..Prediction::default()
            };
            let fitted = SpinState {
                t: 0.0,
                pos: s.pos,
                vel: s.vel,
                magnus,
                drag_k: physical.drag_k,
            };
            let run = |p: &BounceParams| {
                let input = ContinuationInput {
                    params: p,
                    plane: &plane,
                    last_t: 0.0,
                    step: 0.005,
                    horizon: 1.5,
                    sample_vel: s.vel,
                    fitted: Some(fitted),
                    fitted_spin_decay: p.spin_decay,
                    fitted_cov: None,
                    magnus_prior: [0.0; 3],
                    gravity: crate::physics::DOWN,
                    corrections: &[],
                    observed: Observed::NONE,
                };
                let mut out = Continuation::with_capacity(302);
                continue_through_bounce(&input, &pred, &mut out);
                out
            };
            let (want, got) = (run(&physical), run(&learned));
            let (cw, cg) = (
                want.contact.expect("contact"),
                got.contact.expect("contact"),
            );
            assert!((cw.vel_out - cg.vel_out).norm() < 0.01, "{cw:?} vs {cg:?}");
            // Garwin's sliding bounce is nearly, not exactly, linear (the friction follows the slip's
            // direction): within 1 cm/s and 0.5 rad/s (of 7-66 rad/s) here.
            assert!((cw.spin_out - cg.spin_out).norm() < 0.5, "{cw:?} vs {cg:?}");
            let (a, b) = (
                want.second_landing.expect("second landing").point,
                got.second_landing.expect("second landing").point,
            );
            let d = Vector3::new(a.x - b.x, a.y - b.y, a.z - b.z).norm();
            worst = worst.max(d);
        }
        assert!(worst < 0.01, "second landings {worst} m apart");
        // A map is refused with a non-finite or huge coefficient.
        let mut bad = map;
        bad.rows[2][6] = f64::NAN;
        assert!(
            BounceParams {
                map: Some(bad),
                ..physical
            }
            .validate()
            .is_err()
        );
        bad.rows[2][6] = 1e4;
        assert!(
            BounceParams {
                map: Some(bad),
                ..physical
            }
            .validate()
            .is_err()
        );
    }
}
