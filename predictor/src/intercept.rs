//! Where the predicted flight crosses planes the caller names: a robot's strike plane, the net's
//! plane, a height on the rise after the bounce. A racket robot plans its stroke on that point, its
//! time, the ball's velocity there and how sure the prediction is of them; computing them from the
//! samples and the 6 x 6 rebound covariance was left to every client before.
//!
//! The crossing is found on the prediction's samples (before the first bounce: the latest observed
//! point, then `Prediction::samples`; after it: `Continuation::samples`, which start at the
//! contact), linearly between the bracketing samples, with the velocity of the samples' central
//! differences there (as the landing's, `bounce_predict::landing_on_plane`). At the default 5 ms step
//! the straight chord is within about 0.03 mm of the curved flight (a 10 m/s^2 bend over half a
//! step). The spread is the physics fit's posterior at the crossing before the bounce (as the
//! landing's), the rebound's ([`crate::rebound::ReboundUncertainty`]) after it, projected along the
//! flight onto the plane.
use nalgebra::{Matrix3, Vector3};

use crate::model::SeedModel;
use crate::rebound::{BounceContact, Continuation};
use crate::{Method, Point, Prediction, WarmStart};

/// The most planes one trajectory (or Predict call) may ask for.
pub const MAX_INTERCEPT_PLANES: usize = 8;

/// Which part of the predicted flight a plane's crossing is looked for in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Phase {
    /// The first crossing after the latest observed point, before the first bounce or after it.
    #[default]
    Any,
    /// Before the first bounce only.
    BeforeBounce,
    /// After the first bounce only.
    AfterBounce,
}

/// A plane to intercept: a point on it, its unit normal, which crossings count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InterceptPlane {
    pub point: Vector3<f64>,
    /// Unit length.
    pub normal: Vector3<f64>,
    /// Count crossings both ways; otherwise only the ball moving along the normal (from the side
    /// the normal points away from to the side it points to).
    pub either_way: bool,
    pub phase: Phase,
}

/// Why a plane cannot be intercepted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InterceptError {
    #[error("the plane's {field} is not finite ({x}, {y}, {z})")]
    NonFinite {
        field: &'static str,
        x: f64,
        y: f64,
        z: f64,
    },
    #[error("the plane's normal ({x}, {y}, {z}) has no direction (length {length:e})")]
    ZeroNormal { x: f64, y: f64, z: f64, length: f64 },
}

impl InterceptPlane {
    /// The plane through `point` with normal `normal` (any length above 1e-9: it is normalised).
    pub fn new(
        point: Vector3<f64>,
        normal: Vector3<f64>,
        either_way: bool,
        phase: Phase,
    ) -> Result<Self, InterceptError> {
        for (field, v) in [("point", &point), ("normal", &normal)] {
            if !v.iter().all(|c| c.is_finite()) {
                return Err(InterceptError::NonFinite {
                    field,
                    x: v.x,
                    y: v.y,
                    z: v.z,
                });
            }
        }
        let length = normal.norm();
        if !(length > 1e-9 && length.is_finite()) {
            return Err(InterceptError::ZeroNormal {
                x: normal.x,
                y: normal.y,
                z: normal.z,
                length,
            });
        }
        Ok(Self {
            point,
            normal: normal / length,
            either_way,
            phase,
        })
    }

    /// Signed distance of `p` from the plane, along the normal.
    fn side(&self, p: &Point) -> f64 {
        self.normal.dot(&(vec3(p) - self.point))
    }

    /// Whether going from side `a` to side `b` is a crossing that counts.
    fn counts(&self, a: f64, b: f64) -> bool {
        (a < 0.0 && b >= 0.0) || (self.either_way && a > 0.0 && b <= 0.0)
    }
}

/// The spread of an intercept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InterceptUncertainty {
    /// Upper triangle of the 3 x 3 covariance of the crossing point, world axes, m^2: xx, xy, xz,
    /// yy, yz, zz. It lies in the plane (rank 2).
    pub cov: [f64; 6],
    /// Standard deviation of the crossing time, seconds.
    pub time_std: f64,
}

impl InterceptUncertainty {
    /// From a covariance of the crossing point (its upper triangle) and the variance of its time.
    pub fn from_spread(cov: &Matrix3<f64>, time_var: f64) -> Self {
        Self {
            cov: [
                cov[(0, 0)],
                cov[(0, 1)],
                cov[(0, 2)],
                cov[(1, 1)],
                cov[(1, 2)],
                cov[(2, 2)],
            ],
            time_std: time_var.max(0.0).sqrt(),
        }
    }

    /// The full symmetric matrix.
    pub fn matrix(&self) -> Matrix3<f64> {
        let [xx, xy, xz, yy, yz, zz] = self.cov;
        Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, zz)
    }

    /// The squared Mahalanobis distance of an offset `d` (world axes, metres) from the intercept
    /// within the plane of unit normal `normal`: below 1.386 for half of the crossings and below
    /// 4.605 for 90 % of them when the spread is right (chi-square, 2 degrees of freedom). The part of
    /// `d` along the normal is dropped. `None` when the spread is degenerate in the plane.
    pub fn mahalanobis2(&self, d: &Vector3<f64>, normal: &Vector3<f64>) -> Option<f64> {
        let (u, w) = plane_axes(&normal.normalize());
        let m = self.matrix();
        let (a, b, c) = (u.dot(&(m * u)), u.dot(&(m * w)), w.dot(&(m * w)));
        let (du, dw) = (u.dot(d), w.dot(d));
        let det = a * c - b * b;
        (det > 0.0 && det.is_finite())
            .then(|| (c * du * du - 2.0 * b * du * dw + a * dw * dw) / det)
    }
}

/// Where the predicted flight crosses one plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intercept {
    /// Client clock and world position of the crossing.
    pub point: Point,
    /// Seconds from the latest observed point.
    pub time_to_intercept: f64,
    /// Ball velocity there, world frame, m/s.
    pub velocity: Vector3<f64>,
    /// On the flight after the first bounce.
    pub after_bounce: bool,
    pub uncertainty: Option<InterceptUncertainty>,
}

/// The planes of one trajectory and, after each update, where its prediction crosses them: one
/// entry per plane, in order, `None` where the predicted flight does not cross it. Reused between
/// updates (no allocation per point).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Intercepts {
    pub planes: Vec<InterceptPlane>,
    pub found: Vec<Option<Intercept>>,
    /// Whether the trajectory's points have already shown a bounce (a flight change: the
    /// prediction is of the flight after it). Then the phases count from that bounce: every
    /// crossing is after it, and a plane asking for the flight before it has none.
    pub bounced: bool,
}

impl Intercepts {
    pub fn new(planes: Vec<InterceptPlane>) -> Self {
        let found = Vec::with_capacity(planes.len());
        Self {
            planes,
            found,
            bounced: false,
        }
    }

    /// Forgets the previous answer (one `None` per plane).
    pub fn clear(&mut self) {
        self.found.clear();
        self.found.resize(self.planes.len(), None);
    }

    /// Finds each plane's crossing in the prediction `pred` of `points` (its latest is the samples'
    /// time origin) and its continuation through the bounce `cont`. `method` is the method the
    /// update ran and `warm` its warm start (whose physics fit, when it has one, states the spread
    /// before the bounce). No allocation once [`Intercepts::new`] has sized `found`.
    pub fn update(
        &mut self,
        model: &SeedModel,
        method: Method,
        points: &[Point],
        pred: &Prediction,
        cont: &Continuation,
        warm: &WarmStart,
    ) {
        self.clear();
        let Some(last) = points.last() else {
            return;
        };
        let bounced = self.bounced;
        for (plane, slot) in self.planes.iter().zip(self.found.iter_mut()) {
            // The prediction's own samples come before its bounce; once the trajectory has bounced,
            // they are after the first bounce already.
            let in_samples = match plane.phase {
                Phase::Any => true,
                Phase::BeforeBounce => !bounced,
                Phase::AfterBounce => bounced,
            };
            let before = in_samples
                .then(|| crossing_after(plane, last, &pred.samples))
                .flatten()
                .map(|(point, velocity)| {
                    let uncertainty = warm.state_covariance(model, method, point.t).and_then(|c| {
                        spread_on_plane(
                            &c.fixed_view::<3, 3>(0, 0).into_owned(),
                            &velocity,
                            &plane.normal,
                        )
                        .map(|(cov, time_var)| {
                            let tau = point.t - last.t;
                            let vn = plane.normal.dot(&velocity);
                            (cov, warm.time_spread(model).var(time_var, tau, vn))
                        })
                        .filter(|(_, time_var)| time_var.is_finite())
                    });
                    (point, velocity, bounced, uncertainty)
                });
            let found = before.or_else(|| {
                if plane.phase == Phase::BeforeBounce {
                    return None;
                }
                let contact = cont.contact.as_ref()?;
                let (point, velocity) =
                    crossing(plane, cont.samples.len(), |i| cont.samples.get(i).copied())?;
                let uncertainty = rebound_spread(contact, &point, &velocity, plane);
                Some((point, velocity, true, uncertainty))
            });
            *slot = found.map(|(point, velocity, after_bounce, uncertainty)| Intercept {
                point,
                time_to_intercept: point.t - last.t,
                velocity,
                after_bounce,
                uncertainty: uncertainty
                    .map(|(cov, time_var)| InterceptUncertainty::from_spread(&cov, time_var)),
            });
        }
    }
}

impl Intercepts {
    /// [`Intercepts::update`] for an answer that is the flight after a contact as an earlier
    /// prediction continued it (served while the flight after an observed bounce warms up, or while
    /// a point near the contact waits out of the fit): every crossing is after the bounce (a plane
    /// asking for the flight before it has none), found on `pred`'s samples after the latest of
    /// `points`, its spread the rebound's carried along the flight when that prediction stated one
    /// (`contact`, the contact it continued the flight from). No allocation.
    pub fn update_carried(
        &mut self,
        points: &[Point],
        pred: &Prediction,
        contact: Option<&BounceContact>,
    ) {
        self.clear();
        let Some(last) = points.last() else {
            return;
        };
        for (plane, slot) in self.planes.iter().zip(self.found.iter_mut()) {
            if plane.phase == Phase::BeforeBounce {
                continue;
            }
            let Some((point, velocity)) = crossing_after(plane, last, &pred.samples) else {
                continue;
            };
            let uncertainty = contact.and_then(|c| rebound_spread(c, &point, &velocity, plane));
            *slot = Some(Intercept {
                point,
                time_to_intercept: point.t - last.t,
                velocity,
                after_bounce: true,
                uncertainty: uncertainty
                    .map(|(cov, time_var)| InterceptUncertainty::from_spread(&cov, time_var)),
            });
        }
    }
}

/// The first crossing of `plane` by the flight from the latest observed point `last` through a
/// prediction's `samples`.
fn crossing_after(
    plane: &InterceptPlane,
    last: &Point,
    samples: &[Point],
) -> Option<(Point, Vector3<f64>)> {
    crossing(plane, samples.len() + 1, |i| match i {
        0 => Some(*last),
        _ => samples.get(i - 1).copied(),
    })
}

/// The spread of a crossing (`point`, moving at `velocity`) of `plane` by the flight after
/// `contact`: the rebound's covariance ([`crate::rebound::ReboundUncertainty`]) carried to it, when
/// the contact has one, the time's variance times the square of its `time_scale`.
fn rebound_spread(
    contact: &BounceContact,
    point: &Point,
    velocity: &Vector3<f64>,
    plane: &InterceptPlane,
) -> Option<(Matrix3<f64>, f64)> {
    let u = contact.uncertainty.as_ref()?;
    spread_on_plane(
        &u.position_cov(point.t - contact.point.t),
        velocity,
        &plane.normal,
    )
    .map(|(c, time_var)| (c, time_var * u.time_scale * u.time_scale))
}

/// Two unit axes spanning the plane of unit normal `n` (with it, a right-handed frame).
pub fn plane_axes(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = n.cross(&helper).normalize();
    (u, n.cross(&u))
}

/// The covariance of where a flight with position covariance `pos_cov` (world axes, m^2) crosses a
/// plane of unit normal `normal`, moving with velocity `vel` there: projected along the flight onto
/// the plane, `G C G^T` with `G = I - v n^T / (n . v)`, and the variance of the crossing time,
/// `n^T C n / (n . v)^2`. `None` when the flight grazes the plane (`|n . v|` under 0.1 % of the
/// speed) or the result is not finite.
pub fn spread_on_plane(
    pos_cov: &Matrix3<f64>,
    vel: &Vector3<f64>,
    normal: &Vector3<f64>,
) -> Option<(Matrix3<f64>, f64)> {
    let nv = normal.dot(vel);
    if nv.is_nan() || nv.abs() <= 1e-3 * vel.norm() {
        return None;
    }
    let g = Matrix3::identity() - vel * (normal.transpose() / nv);
    let c = g * pos_cov * g.transpose();
    let c = (c + c.transpose()) * 0.5;
    let time_var = normal.dot(&(pos_cov * normal)) / (nv * nv);
    (c.iter().all(|v| v.is_finite()) && time_var.is_finite()).then_some((c, time_var))
}

/// The first crossing of `plane` that counts by the polyline of `n` points `at(0..n)` (increasing
/// t): its point and the velocity there (central differences of the points either side, blended
/// as the crossing lies between them). `None` without one, or where the points are not finite.
fn crossing(
    plane: &InterceptPlane,
    n: usize,
    at: impl Fn(usize) -> Option<Point>,
) -> Option<(Point, Vector3<f64>)> {
    let vel_at = |i: usize| -> Option<Vector3<f64>> {
        let lo = i.saturating_sub(1);
        let hi = (i + 1).min(n.checked_sub(1)?);
        let (a, b) = (at(lo)?, at(hi)?);
        let dt = b.t - a.t;
        (dt > 0.0).then(|| (vec3(&b) - vec3(&a)) / dt)
    };
    let mut prev = at(0)?;
    let mut s0 = plane.side(&prev);
    for i in 1..n {
        let next = at(i)?;
        let s1 = plane.side(&next);
        if !(s0.is_finite() && s1.is_finite()) {
            return None;
        }
        if next.t > prev.t && plane.counts(s0, s1) {
            let f = s0 / (s0 - s1);
            let t = prev.t + f * (next.t - prev.t);
            let pos = vec3(&prev) + f * (vec3(&next) - vec3(&prev));
            let vel = vel_at(i - 1)? * (1.0 - f) + vel_at(i)? * f;
            let ok = t.is_finite() && pos.iter().chain(vel.iter()).all(|c| c.is_finite());
            return ok.then(|| (Point::new(t, pos.x, pos.y, pos.z), vel));
        }
        prev = next;
        s0 = s1;
    }
    None
}

fn vec3(p: &Point) -> Vector3<f64> {
    Vector3::new(p.x, p.y, p.z)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ballistic flight sampled every `step` from `t0`: x = 4 t, y = 0.5 t, z = 1 + 2 t - 4.9 t^2.
    fn flight(t0: f64, step: f64, n: usize) -> Vec<Point> {
        (0..n)
            .map(|i| {
                let t = t0 + step * i as f64;
                Point::new(t, 4.0 * t, 0.5 * t, 1.0 + 2.0 * t - 4.9 * t * t)
            })
            .collect()
    }

    fn plane(p: [f64; 3], n: [f64; 3], either_way: bool) -> InterceptPlane {
        InterceptPlane::new(p.into(), n.into(), either_way, Phase::Any).unwrap()
    }

    #[test]
    fn a_strike_plane_is_crossed_where_and_when_the_flight_says() {
        let pts = flight(0.0, 0.005, 200);
        // x = 2 m: t = 0.5 s exactly.
        let p = plane([2.0, 0.0, 0.0], [3.0, 0.0, 0.0], false);
        let (hit, vel) = crossing(&p, pts.len(), |i| pts.get(i).copied()).unwrap();
        assert!((hit.t - 0.5).abs() < 1e-12, "{hit:?}");
        assert!((hit.x - 2.0).abs() < 1e-12);
        assert!((hit.y - 0.25).abs() < 1e-12);
        let z = 1.0 + 2.0 * 0.5 - 4.9 * 0.25;
        assert!((hit.z - z).abs() < 1e-12);
        // dz/dt = 2 - 9.8 t = -2.9 at 0.5 s; central differences of a quadratic are exact.
        assert!(
            (vel - Vector3::new(4.0, 0.5, -2.9)).norm() < 1e-9,
            "{vel:?}"
        );
        // The normal's direction decides: against the flight, no crossing counts...
        let back = plane([2.0, 0.0, 0.0], [-1.0, 0.0, 0.0], false);
        assert!(crossing(&back, pts.len(), |i| pts.get(i).copied()).is_none());
        // ...unless either way does.
        let either = plane([2.0, 0.0, 0.0], [-1.0, 0.0, 0.0], true);
        let (hit2, _) = crossing(&either, pts.len(), |i| pts.get(i).copied()).unwrap();
        assert!((hit2.t - 0.5).abs() < 1e-12);
    }

    #[test]
    fn a_height_is_crossed_on_the_way_up_or_down_as_asked() {
        let pts = flight(0.0, 0.005, 200);
        // z = 1.1: rising at t = (2 - sqrt(4 - 1.96)) / 9.8, falling at the other root.
        let disc = (4.0f64 - 4.0 * 4.9 * 0.1).sqrt();
        let (up, down) = ((2.0 - disc) / 9.8, (2.0 + disc) / 9.8);
        let rising = plane([0.0, 0.0, 1.1], [0.0, 0.0, 1.0], false);
        let falling = plane([0.0, 0.0, 1.1], [0.0, 0.0, -1.0], false);
        let at = |i: usize| pts.get(i).copied();
        let (r, _) = crossing(&rising, pts.len(), at).unwrap();
        let (f, vf) = crossing(&falling, pts.len(), at).unwrap();
        // Linear between 5 ms samples: within a few microseconds of the parabola's roots.
        assert!((r.t - up).abs() < 2e-5, "{} vs {up}", r.t);
        assert!((f.t - down).abs() < 2e-5, "{} vs {down}", f.t);
        assert!((f.z - 1.1).abs() < 1e-12 && vf.z < 0.0);
        // A plane the flight never reaches.
        let high = plane([0.0, 0.0, 5.0], [0.0, 0.0, 1.0], true);
        assert!(crossing(&high, pts.len(), at).is_none());
        // Too few points, and a non-finite one.
        assert!(crossing(&rising, 1, at).is_none());
        let mut bad = pts.clone();
        bad[3].z = f64::NAN;
        assert!(crossing(&rising, bad.len(), |i| bad.get(i).copied()).is_none());
    }

    #[test]
    fn a_carried_flight_after_the_bounce_is_crossed_with_the_rebounds_spread() {
        // The flight above as the flight after a contact at t = 0 (its first sample), the answer
        // at t = 0.012 (its samples from 0.015 on).
        let pts = flight(0.0, 0.005, 200);
        let latest = Point::new(0.012, 0.048, 0.006, 1.0 + 0.024 - 4.9 * 0.000144);
        let pred = Prediction {
            samples: pts[3..].to_vec(),
            ..Prediction::default()
        };
        let mut m = nalgebra::Matrix6::<f64>::identity() * 1e-6;
        m[(2, 5)] = 2e-7;
        m[(5, 2)] = 2e-7;
        let contact = crate::rebound::BounceContact {
            point: pts[0],
            vel_in: Vector3::new(4.0, 0.5, -2.0),
            vel_out: Vector3::new(4.0, 0.5, 2.0),
            spin_in: Vector3::zeros(),
            spin_out: Vector3::zeros(),
            source: crate::rebound::ContactSource::PhysicsFit,
            plane: crate::bounce_predict::TablePlane::level(1.0),
            uncertainty: Some(crate::rebound::ReboundUncertainty::from_matrix(&m)),
        };
        let at = |phase| {
            InterceptPlane::new(Vector3::new(2.0, 0.0, 0.0), Vector3::x(), false, phase).unwrap()
        };
        let mut found = Intercepts::new(vec![
            at(Phase::AfterBounce),
            at(Phase::Any),
            at(Phase::BeforeBounce),
        ]);
        found.update_carried(&[latest], &pred, Some(&contact));
        for hit in &found.found[..2] {
            let hit = hit.expect("crossed after the bounce");
            assert!(
                (hit.point.t - 0.5).abs() < 1e-12 && hit.after_bounce,
                "{hit:?}"
            );
            assert!((hit.time_to_intercept - 0.488).abs() < 1e-12);
            // The rebound's covariance 0.5 s after the contact, projected along the flight.
            let want = spread_on_plane(
                &contact.uncertainty.unwrap().position_cov(0.5),
                &hit.velocity,
                &Vector3::x(),
            )
            .unwrap();
            let got = hit.uncertainty.expect("the rebound's spread");
            assert!((got.matrix() - want.0).norm() < 1e-15, "{got:?}");
            assert!((got.time_std - want.1.sqrt()).abs() < 1e-15);
        }
        assert!(found.found[2].is_none(), "no flight before the bounce");
        // Without a spread from the prediction that carried it: the crossing, no spread.
        found.update_carried(&[latest], &pred, None);
        assert!(found.found[0].is_some_and(|h| h.uncertainty.is_none()));
    }

    #[test]
    fn bad_planes_are_refused_by_name() {
        let e = InterceptPlane::new(
            Vector3::new(f64::NAN, 0.0, 0.0),
            Vector3::z(),
            false,
            Phase::Any,
        )
        .unwrap_err();
        assert!(e.to_string().contains("point"), "{e}");
        let e = InterceptPlane::new(
            Vector3::zeros(),
            Vector3::new(0.0, f64::INFINITY, 0.0),
            false,
            Phase::Any,
        )
        .unwrap_err();
        assert!(e.to_string().contains("normal"), "{e}");
        let e =
            InterceptPlane::new(Vector3::zeros(), Vector3::zeros(), false, Phase::Any).unwrap_err();
        assert!(e.to_string().contains("no direction"), "{e}");
        let p = InterceptPlane::new(
            Vector3::zeros(),
            Vector3::new(0.0, 3.0, 4.0),
            true,
            Phase::Any,
        )
        .unwrap();
        assert!((p.normal.norm() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn the_spread_lies_in_the_plane_and_its_time_follows_the_normal_part() {
        // An isotropic 1 mm position spread, a flight at 5 m/s through a plane at 45 degrees.
        let c = Matrix3::identity() * 1e-6;
        let v = Vector3::new(5.0, 0.0, 0.0);
        let n = Vector3::new(1.0, 0.0, 1.0).normalize();
        let (cov, time_var) = spread_on_plane(&c, &v, &n).unwrap();
        // Nothing along the normal.
        assert!((cov * n).norm() < 1e-18, "{cov:?}");
        // The crossing time's spread: 1 mm along the normal at n.v = 5/sqrt(2) m/s.
        let expect = 1e-6 / (12.5);
        assert!((time_var - expect).abs() < 1e-18, "{time_var} vs {expect}");
        // Grazing: refused.
        assert!(spread_on_plane(&c, &Vector3::new(0.0, 5.0, 0.0), &Vector3::x()).is_none());
        // In-plane Mahalanobis: an offset of 1 mm along y (in the plane, a direction the
        // projection leaves alone) is one standard deviation.
        let u = InterceptUncertainty::from_spread(&cov, time_var);
        let m2 = u.mahalanobis2(&Vector3::new(0.0, 1e-3, 0.0), &n).unwrap();
        assert!((m2 - 1.0).abs() < 1e-9, "{m2}");
    }
}
