//! Continues a predicted flight through its bounce: the landing on a (possibly tilted) table plane,
//! the impulse bounce of `physics::bounce` applied in the plane's own axes, and the post-bounce flight
//! integrated with `physics::rk4_step` up to the rising crossing of a height (the strike height of a
//! table-tennis robot). Also the data-driven parts, kept pure: a least-squares plane through observed
//! contact points, the pre/post contact velocities of an observed bounce from cubic fits on both
//! sides, and the least-squares restitution and friction of a set of observed bounces.
//! Beyond the seed paper (its Sec. 7 has no bounce model). No I/O, no allocation on the per-call path
//! except the caller's slices.
use nalgebra::{Matrix3, Matrix4, Matrix4x3, Rotation3, Vector3};

use crate::physics::bounce::{self, Surface};
use crate::physics::{Aero, BallState, rk4_step};
use crate::types::Point;

/// Why a bounce quantity could not be computed. Never a panic.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BounceError {
    #[error("the plane fit needs at least 3 contact points, got {0}")]
    TooFewContacts(usize),
    #[error("the contact points do not determine a plane (collinear or non-finite)")]
    DegeneratePlane,
    #[error("no observed bounces to fit the surface to")]
    NoBounces,
    #[error("invalid bounce parameter: {0}")]
    InvalidParameter(String),
}

/// The surface the ball's centre meets at contact, `z = a + b x + c y` (world frame, metres): the
/// table plane raised by the ball's radius. A level table is `b = c = 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TablePlane {
    pub a: f64,
    pub b: f64,
    pub c: f64,
}

impl TablePlane {
    pub const fn level(z: f64) -> Self {
        Self {
            a: z,
            b: 0.0,
            c: 0.0,
        }
    }

    /// Height of the plane above (x, y).
    #[inline]
    pub fn z_at(&self, x: f64, y: f64) -> f64 {
        self.a + self.b * x + self.c * y
    }

    /// Unit normal pointing up (+z side).
    pub fn normal(&self) -> Vector3<f64> {
        Vector3::new(-self.b, -self.c, 1.0).normalize()
    }

    /// Signed distance of `p` from the plane along its normal (positive above).
    #[inline]
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        let n = (1.0 + self.b * self.b + self.c * self.c).sqrt();
        (p.z - self.z_at(p.x, p.y)) / n
    }

    /// Rotation taking world axes to the plane's axes (its normal becomes +z). For a level plane this
    /// is the identity; otherwise the smallest rotation between the two normals.
    pub fn to_plane_axes(&self) -> Rotation3<f64> {
        Rotation3::rotation_between(&self.normal(), &Vector3::z())
            .unwrap_or_else(Rotation3::identity)
    }

    fn is_finite(&self) -> bool {
        self.a.is_finite() && self.b.is_finite() && self.c.is_finite()
    }
}

/// Least-squares plane `z = a + b x + c y` through `contacts` (ball centres at contact).
pub fn fit_plane(contacts: &[Vector3<f64>]) -> Result<TablePlane, BounceError> {
    if contacts.len() < 3 {
        return Err(BounceError::TooFewContacts(contacts.len()));
    }
    if contacts.iter().any(|p| !p.iter().all(|c| c.is_finite())) {
        return Err(BounceError::DegeneratePlane);
    }
    // Centre x and y so the normal equations stay well conditioned.
    let n = contacts.len() as f64;
    let (mx, my) = contacts
        .iter()
        .fold((0.0, 0.0), |(sx, sy), p| (sx + p.x / n, sy + p.y / n));
    let mut m = Matrix3::<f64>::zeros();
    let mut rhs = Vector3::<f64>::zeros();
    for p in contacts {
        let row = Vector3::new(1.0, p.x - mx, p.y - my);
        m += row * row.transpose();
        rhs += row * p.z;
    }
    // Collinear points leave the 3x3 matrix singular (to rounding): refuse rather than tilt wildly.
    let scale = m.diagonal().max().max(1e-300);
    if m.determinant().abs() <= 1e-12 * scale * scale * scale {
        return Err(BounceError::DegeneratePlane);
    }
    let Some(sol) = m.lu().solve(&rhs) else {
        return Err(BounceError::DegeneratePlane);
    };
    let plane = TablePlane {
        a: sol.x - sol.y * mx - sol.z * my,
        b: sol.y,
        c: sol.z,
    };
    if plane.is_finite() {
        Ok(plane)
    } else {
        Err(BounceError::DegeneratePlane)
    }
}

/// How the ball rebounds and flies after it: the bounce constants, the ball's radius and inertia
/// factor (`I = inertia_factor m r^2`), and its aerodynamics for the post-bounce flight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BounceModel {
    pub surface: Surface,
    pub radius: f64,
    pub inertia_factor: f64,
    pub aero: Aero,
}

impl BounceModel {
    /// The catalogue's constants of a ball (`physics::balls`).
    pub fn from_spec(spec: &crate::physics::balls::BallSpec) -> Self {
        Self {
            surface: spec.surface,
            radius: spec.radius,
            inertia_factor: spec.inertia_factor,
            aero: spec.aero(),
        }
    }

    fn validate(&self) -> Result<(), BounceError> {
        let s = self.surface;
        if !(s.restitution.is_finite() && (0.0..=1.5).contains(&s.restitution)) {
            return Err(BounceError::InvalidParameter(format!(
                "restitution {} must be within [0, 1.5]",
                s.restitution
            )));
        }
        if !(s.friction.is_finite() && (0.0..=10.0).contains(&s.friction)) {
            return Err(BounceError::InvalidParameter(format!(
                "friction {} must be within [0, 10]",
                s.friction
            )));
        }
        if !(self.radius.is_finite() && self.radius > 0.0) {
            return Err(BounceError::InvalidParameter(format!(
                "radius {} must be > 0",
                self.radius
            )));
        }
        if !(self.inertia_factor.is_finite() && self.inertia_factor > 0.0) {
            return Err(BounceError::InvalidParameter(format!(
                "inertia factor {} must be > 0",
                self.inertia_factor
            )));
        }
        let a = self.aero;
        if ![a.drag_k, a.magnus_k, a.spin_decay]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(BounceError::InvalidParameter(
                "aerodynamic constants must be finite".into(),
            ));
        }
        Ok(())
    }
}

/// `physics::bounce::bounce` on a tilted plane: the state is rotated into the plane's axes (normal
/// +z), bounced there, and rotated back. Position is unchanged.
pub fn bounce_on_plane(state: &BallState, plane: &TablePlane, model: &BounceModel) -> BallState {
    let rot = plane.to_plane_axes();
    let local = BallState {
        pos: state.pos,
        vel: rot * state.vel,
        spin: rot * state.spin,
    };
    let out = bounce::bounce(&local, model.radius, model.inertia_factor, &model.surface);
    BallState {
        pos: state.pos,
        vel: rot.inverse() * out.vel,
        spin: rot.inverse() * out.spin,
    }
}

/// Where a sampled flight first meets the plane going down: time, position, and velocity (central
/// finite differences of the samples, interpolated to the contact).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    pub t: f64,
    pub pos: Vector3<f64>,
    pub vel: Vector3<f64>,
}

fn vec3(p: &Point) -> Vector3<f64> {
    Vector3::new(p.x, p.y, p.z)
}

/// The first downward crossing of `plane` by the polyline `samples` (increasing t), or `None` when it
/// never crosses (or the samples are too few or not finite around the crossing).
pub fn landing_on_plane(samples: &[Point], plane: &TablePlane) -> Option<Contact> {
    first_landing(samples.len(), |i| samples[i], plane)
}

/// [`landing_on_plane`] of the polyline from the latest observed point `last` through a
/// prediction's `samples` (every step after it): a ball less than a step from the plane meets it
/// before the first sample.
pub fn landing_after(last: &Point, samples: &[Point], plane: &TablePlane) -> Option<Contact> {
    first_landing(
        samples.len() + 1,
        |i| if i == 0 { *last } else { samples[i - 1] },
        plane,
    )
}

/// The first downward crossing of `plane` by the polyline of the `n` points `at(0)`, `at(1)`, ...
fn first_landing(n: usize, at: impl Fn(usize) -> Point, plane: &TablePlane) -> Option<Contact> {
    if n < 2 {
        return None;
    }
    let height = |p: &Point| plane.distance(&vec3(p));
    // Velocity at point i: central difference where both neighbours exist, one-sided at the ends.
    let vel_at = |i: usize| -> Option<Vector3<f64>> {
        let (lo, hi) = (at(i.saturating_sub(1)), at((i + 1).min(n - 1)));
        let dt = hi.t - lo.t;
        (dt > 0.0).then(|| (vec3(&hi) - vec3(&lo)) / dt)
    };
    for i in 0..n - 1 {
        let (p0, p1) = (at(i), at(i + 1));
        let (h0, h1) = (height(&p0), height(&p1));
        if !(h0.is_finite() && h1.is_finite()) {
            return None;
        }
        if h0 > 0.0 && h1 <= 0.0 {
            let f = h0 / (h0 - h1);
            let t = p0.t + f * (p1.t - p0.t);
            let pos = vec3(&p0) + f * (vec3(&p1) - vec3(&p0));
            let vel = vel_at(i)? * (1.0 - f) + vel_at(i + 1)? * f;
            let ok = t.is_finite() && pos.iter().chain(vel.iter()).all(|c| c.is_finite());
            return ok.then_some(Contact { t, pos, vel });
        }
    }
    None
}

/// The first time after `after_t` that the polyline `points` rises through height `z` (linear
/// interpolation between the bracketing points), as a point with `z` exactly the given height.
pub fn rising_crossing(points: &[Point], z: f64, after_t: f64) -> Option<Point> {
    points.windows(2).find_map(|w| {
        let (p0, p1) = (&w[0], &w[1]);
        if p1.t <= after_t || !(p0.z < z && p1.z >= z) || p1.t <= p0.t {
            return None;
        }
        let f = (z - p0.z) / (p1.z - p0.z);
        let p = Point::new(
            p0.t + f * (p1.t - p0.t),
            p0.x + f * (p1.x - p0.x),
            p0.y + f * (p1.y - p0.y),
            z,
        );
        (p.t > after_t && p.t.is_finite() && p.x.is_finite() && p.y.is_finite()).then_some(p)
    })
}

/// The position of the polyline `points` at time `t` (linear interpolation), `None` outside its span.
pub fn position_at(points: &[Point], t: f64) -> Option<Vector3<f64>> {
    let i = points.partition_point(|p| p.t < t);
    if i == 0 {
        return (points.first()?.t == t).then(|| vec3(&points[0]));
    }
    let (p0, p1) = (points.get(i - 1)?, points.get(i)?);
    let f = (t - p0.t) / (p1.t - p0.t);
    f.is_finite().then(|| vec3(p0) + f * (vec3(p1) - vec3(p0)))
}

/// The predicted post-bounce flight's rising crossing of the strike height.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StrikeCrossing {
    /// Time of the crossing (same clock as the contact's).
    pub t: f64,
    pub pos: Vector3<f64>,
    pub vel: Vector3<f64>,
    /// The state just after the bounce.
    pub rebound: BallState,
    /// False when the rebound peaks below the strike height: then this is its apex (the closest it
    /// comes to the strike height), not a crossing.
    pub reached: bool,
}

/// Bounces `contact` (zero spin in: spin is not observed) on `plane` with `model`, integrates the
/// rebound with RK4 steps of `dt` for at most `max_time` seconds, and returns the first rising crossing
/// of world height `strike_z`; when the rebound peaks below it, the apex (`reached` false). `None` when
/// the ball does not rebound or neither happens within `max_time`.
pub fn predict_strike_crossing(
    contact: &Contact,
    plane: &TablePlane,
    model: &BounceModel,
    strike_z: f64,
    dt: f64,
    max_time: f64,
) -> Result<Option<StrikeCrossing>, BounceError> {
    model.validate()?;
    if !(dt.is_finite() && dt > 0.0 && max_time.is_finite() && max_time >= 0.0) {
        return Err(BounceError::InvalidParameter(format!(
            "dt {dt} must be > 0 and max_time {max_time} >= 0"
        )));
    }
    let before = BallState {
        pos: contact.pos,
        vel: contact.vel,
        spin: Vector3::zeros(),
    };
    let rebound = bounce_on_plane(&before, plane, model);
    let n = plane.normal();
    if n.dot(&contact.vel) >= 0.0 || n.dot(&rebound.vel) <= 0.0 {
        return Ok(None);
    }
    let mut s = rebound;
    let mut t = 0.0;
    let steps = (max_time / dt).ceil() as usize;
    for _ in 0..steps {
        let next = rk4_step(&model.aero, &s, dt);
        if s.pos.z < strike_z && next.pos.z >= strike_z {
            // Linear interpolation inside one short step (dt ~ 1 ms: error ~ g dt^2 / 8).
            let f = (strike_z - s.pos.z) / (next.pos.z - s.pos.z);
            let mut pos = s.pos + f * (next.pos - s.pos);
            pos.z = strike_z;
            return Ok(Some(StrikeCrossing {
                t: contact.t + t + f * dt,
                pos,
                vel: s.vel + f * (next.vel - s.vel),
                rebound,
                reached: true,
            }));
        }
        if s.vel.z > 0.0 && next.vel.z <= 0.0 {
            // The apex, below the strike height: it will not rise through it. Where v_z meets 0.
            let f = s.vel.z / (s.vel.z - next.vel.z);
            return Ok(Some(StrikeCrossing {
                t: contact.t + t + f * dt,
                pos: s.pos + f * (next.pos - s.pos),
                vel: s.vel + f * (next.vel - s.vel),
                rebound,
                reached: false,
            }));
        }
        s = next;
        t += dt;
    }
    Ok(None)
}

/// An observed bounce: the contact (where the pre- and post-bounce fits meet) and the velocities
/// of the two fits there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservedBounce {
    pub t: f64,
    pub pos: Vector3<f64>,
    pub vel_in: Vector3<f64>,
    pub vel_out: Vector3<f64>,
    /// Index of the lowest point (the first bounce's frame).
    pub lowest: usize,
}

/// A quadratic or cubic in time fitted to positions: coefficients of `s = (t - t0) / scale`.
struct PolyFit {
    t0: f64,
    scale: f64,
    coef: Matrix4x3<f64>,
}

impl PolyFit {
    /// Least squares of degree 2 or 3 (a degree-2 fit keeps the cubic row at zero).
    fn new(points: &[Point], t0: f64, degree: usize) -> Option<Self> {
        let terms = degree.clamp(2, 3) + 1;
        if points.len() < terms + 1 {
            return None;
        }
        let scale = points.iter().map(|p| (p.t - t0).abs()).fold(0.0, f64::max);
        if !(scale.is_finite() && scale > 0.0) {
            return None;
        }
        let mut m = Matrix4::<f64>::zeros();
        let mut rhs = Matrix4x3::<f64>::zeros();
        for p in points {
            let s = (p.t - t0) / scale;
            let pw = [1.0, s, s * s, s * s * s];
            for r in 0..terms {
                for c in 0..terms {
                    m[(r, c)] += pw[r] * pw[c];
                }
                rhs[(r, 0)] += pw[r] * p.x;
                rhs[(r, 1)] += pw[r] * p.y;
                rhs[(r, 2)] += pw[r] * p.z;
            }
        }
        for r in terms..4 {
            m[(r, r)] = 1.0;
        }
        let coef = m.cholesky()?.solve(&rhs);
        coef.iter()
            .all(|c| c.is_finite())
            .then_some(Self { t0, scale, coef })
    }

    fn pos(&self, t: f64) -> Vector3<f64> {
        let s = (t - self.t0) / self.scale;
        let pw = [1.0, s, s * s, s * s * s];
        Vector3::from_fn(|a, _| (0..4).map(|k| pw[k] * self.coef[(k, a)]).sum())
    }

    /// The quadratic part's acceleration (exact for a degree-2 fit; the cubic's at `t0` otherwise).
    fn acc(&self) -> Vector3<f64> {
        Vector3::new(self.coef[(2, 0)], self.coef[(2, 1)], self.coef[(2, 2)]) * 2.0
            / (self.scale * self.scale)
    }

    fn vel(&self, t: f64) -> Vector3<f64> {
        let s = (t - self.t0) / self.scale;
        let dpw = [0.0, 1.0, 2.0 * s, 3.0 * s * s];
        Vector3::from_fn(|a, _| {
            (0..4).map(|k| dpw[k] * self.coef[(k, a)]).sum::<f64>() / self.scale
        })
    }
}

/// The first bounce of a recorded flight: its lowest point, polynomial fits of `degree` (2 or 3) to the
/// `window` points before and after it (the lowest point itself excluded: it may lie on either side of the contact), the
/// contact time where the two fits' heights meet (the cusp), and their velocities there. Only points
/// after `skip` are searched; of several bounces, the first is taken. `None` when either side has
/// fewer than 5 points, the lowest point is not a bounce (the ball is not going down before it and up
/// after it), or a fit fails.
pub fn observe_bounce(
    points: &[Point],
    skip: usize,
    window: usize,
    degree: usize,
) -> Option<ObservedBounce> {
    let min_z = points
        .iter()
        .skip(skip)
        .map(|p| p.z)
        .filter(|z| z.is_finite())
        .min_by(f64::total_cmp)?;
    // The first local minimum within 3 cm of the lowest point: the first bounce, not a later one.
    let (lowest, low) = points.iter().enumerate().skip(skip.max(1)).find(|(i, p)| {
        p.z <= min_z + 0.03
            && p.z <= points[i - 1].z
            && points.get(i + 1).is_some_and(|q| q.z > p.z)
    })?;
    let window = window.max(5);
    if lowest < window || lowest + window >= points.len() {
        return None;
    }
    let pre = PolyFit::new(&points[lowest - window..lowest], low.t, degree)?;
    let post = PolyFit::new(&points[lowest + 1..=lowest + window], low.t, degree)?;
    let (t_lo, t_hi) = (points[lowest - 1].t, points[lowest + 1].t);
    let gap = |t: f64| pre.pos(t).z - post.pos(t).z;
    // Going down into the contact and up out of it, else it is not a bounce.
    if pre.vel(low.t).z >= 0.0 || post.vel(low.t).z <= 0.0 {
        return None;
    }
    let t = if gap(t_lo) > 0.0 && gap(t_hi) < 0.0 {
        let (mut a, mut b) = (t_lo, t_hi);
        for _ in 0..60 {
            let mid = 0.5 * (a + b);
            if gap(mid) > 0.0 { a = mid } else { b = mid }
        }
        0.5 * (a + b)
    } else {
        low.t
    };
    let pos = 0.5 * (pre.pos(t) + post.pos(t));
    let (vel_in, vel_out) = (pre.vel(t), post.vel(t));
    let ok = t.is_finite()
        && pos
            .iter()
            .chain(vel_in.iter())
            .chain(vel_out.iter())
            .all(|c| c.is_finite());
    ok.then_some(ObservedBounce {
        t,
        pos,
        vel_in,
        vel_out,
        lowest,
    })
}

/// Mean squared error (m^2/s^2) of `model`'s rebound velocity against the observed ones (zero spin in).
pub fn bounce_mse(bounces: &[ObservedBounce], plane: &TablePlane, model: &BounceModel) -> f64 {
    bounce_mse_with_spin(bounces, &[], plane, model)
}

/// [`bounce_mse`] with each bounce's spin going in (rad/s, world axes; `spins[i]` for
/// `bounces[i]`, zero where `spins` is shorter).
pub fn bounce_mse_with_spin(
    bounces: &[ObservedBounce],
    spins: &[Vector3<f64>],
    plane: &TablePlane,
    model: &BounceModel,
) -> f64 {
    let n = bounces.len().max(1) as f64;
    bounces
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let s = BallState {
                pos: b.pos,
                vel: b.vel_in,
                spin: spins.get(i).copied().unwrap_or_else(Vector3::zeros),
            };
            (bounce_on_plane(&s, plane, model).vel - b.vel_out).norm_squared() / n
        })
        .sum()
}

/// Least-squares restitution and friction of `start`'s model over `bounces` (rebound velocity error,
/// zero spin in): a grid over restitution [0.5, 1.05] x friction [0, 1] in steps of 0.005, then the
/// best cell refined by a finer grid. Radius, inertia and aerodynamics are kept.
pub fn fit_bounce_surface(
    bounces: &[ObservedBounce],
    plane: &TablePlane,
    start: &BounceModel,
) -> Result<BounceModel, BounceError> {
    fit_bounce_surface_with_spin(bounces, &[], plane, start)
}

/// [`fit_bounce_surface`] with each bounce's spin going in ([`bounce_mse_with_spin`]): the friction
/// of a spinning ball's bounce acts on its contact point's slip, which the spin is part of.
pub fn fit_bounce_surface_with_spin(
    bounces: &[ObservedBounce],
    spins: &[Vector3<f64>],
    plane: &TablePlane,
    start: &BounceModel,
) -> Result<BounceModel, BounceError> {
    if bounces.is_empty() {
        return Err(BounceError::NoBounces);
    }
    start.validate()?;
    let with = |e: f64, mu: f64| BounceModel {
        surface: Surface {
            restitution: e,
            friction: mu,
        },
        ..*start
    };
    let mut best = (
        bounce_mse_with_spin(bounces, spins, plane, start),
        start.surface.restitution,
        start.surface.friction,
    );
    let search = |e0: f64, e1: f64, m0: f64, m1: f64, step: f64, best: &mut (f64, f64, f64)| {
        let ne = ((e1 - e0) / step).round() as usize;
        let nm = ((m1 - m0) / step).round() as usize;
        for i in 0..=ne {
            for j in 0..=nm {
                let (e, mu) = (e0 + i as f64 * step, (m0 + j as f64 * step).max(0.0));
                let mse = bounce_mse_with_spin(bounces, spins, plane, &with(e, mu));
                if mse < best.0 {
                    *best = (mse, e, mu);
                }
            }
        }
    };
    search(0.5, 1.05, 0.0, 1.0, 0.005, &mut best);
    let (e, mu) = (best.1, best.2);
    search(
        e - 0.005,
        e + 0.005,
        mu - 0.005,
        mu + 0.005,
        0.0005,
        &mut best,
    );
    Ok(with(best.1, best.2))
}

/// Restitution and friction that minimise the mean distance of the predicted strike crossing (the
/// apex when the rebound peaks below `strike_z`, a 1 m miss when there is none) from the observed
/// crossing, over `pairs` of (a pre-bounce method's predicted contact, the observed crossing point).
/// Fitted per method, this absorbs the method's own bias at the contact (a landing predicted too
/// fast wants more friction), which a fit on observed rebounds cannot. Grid e 0.6..1.0 x mu 0..0.48
/// in steps of 0.04, then 0.01 around the best; integration steps of 2 ms.
pub fn fit_bounce_to_crossings(
    pairs: &[(Contact, Vector3<f64>)],
    plane: &TablePlane,
    start: &BounceModel,
    strike_z: f64,
) -> Result<(BounceModel, f64), BounceError> {
    if pairs.is_empty() {
        return Err(BounceError::NoBounces);
    }
    start.validate()?;
    let with = |e: f64, mu: f64| BounceModel {
        surface: Surface {
            restitution: e.clamp(0.0, 1.5),
            friction: mu.max(0.0),
        },
        ..*start
    };
    let cost = |m: &BounceModel| -> f64 {
        let n = pairs.len() as f64;
        pairs
            .iter()
            .map(|(c, observed)| {
                predict_strike_crossing(c, plane, m, strike_z, 0.002, 1.5)
                    .ok()
                    .flatten()
                    .map_or(1.0, |x| (x.pos - observed).norm())
                    / n
            })
            .sum()
    };
    let mut best = (cost(start), *start);
    let search = |best: &mut (f64, BounceModel), e0: f64, m0: f64, step: f64, n: [usize; 2]| {
        for i in 0..=n[0] {
            for j in 0..=n[1] {
                let m = with(e0 + i as f64 * step, m0 + j as f64 * step);
                let c = cost(&m);
                if c < best.0 {
                    *best = (c, m);
                }
            }
        }
    };
    search(&mut best, 0.6, 0.0, 0.04, [10, 12]);
    let s = best.1.surface;
    search(
        &mut best,
        s.restitution - 0.03,
        s.friction - 0.03,
        0.01,
        [6, 6],
    );
    Ok((best.1, best.0))
}

/// Aerodynamics of a pre-bounce flight fitted to data rather than taken from the catalogue: quadratic
/// drag `drag_k |v| v` and a constant extra acceleration (the mean Magnus force of the shots' spin,
/// which 20 frames cannot resolve per shot: a topspin drive dips faster than gravity and drag alone).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightAero {
    pub drag_k: f64,
    pub extra_acc: Vector3<f64>,
    /// Weight (0..=1) of each shot's own observed acceleration excess over this model (the
    /// quadratic fit's acceleration minus gravity, drag and `extra_acc` at the window's mid
    /// velocity): 0 trusts the pooled mean alone, 1 the shot's noisy own spin effect alone.
    pub observed_weight: f64,
}

impl FlightAero {
    fn acc(&self, v: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(0.0, 0.0, -crate::units::G) - self.drag_k * v.norm() * v + self.extra_acc
    }

    /// One classical RK4 step of (position, velocity).
    fn step(&self, p: &Vector3<f64>, v: &Vector3<f64>, h: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (k1p, k1v) = (*v, self.acc(v));
        let v2 = v + k1v * (h / 2.0);
        let (k2p, k2v) = (v2, self.acc(&v2));
        let v3 = v + k2v * (h / 2.0);
        let (k3p, k3v) = (v3, self.acc(&v3));
        let v4 = v + k3v * h;
        let (k4p, k4v) = (v4, self.acc(&v4));
        (
            p + (k1p + 2.0 * k2p + 2.0 * k3p + k4p) * (h / 6.0),
            v + (k1v + 2.0 * k2v + 2.0 * k3v + k4v) * (h / 6.0),
        )
    }
}

/// Distance (m) of a predicted contact from an observed bounce's; a flight that never lands scores as
/// a 1 m miss.
pub fn landing_distance(contact: Option<&Contact>, observed: &ObservedBounce) -> f64 {
    contact.map_or(1.0, |c| (c.pos - observed.pos).norm())
}

/// Pre-bounce prediction from observed frames: position and velocity at the latest of the last
/// `window` points from a quadratic least-squares fit (robust to camera noise where a cubic's end
/// derivative is not), flown with `aero` in RK4 steps of `dt` to the first contact with `plane`
/// (within `max_time`). `None` when the fit fails or the flight does not reach the plane.
pub fn ballistic_landing(
    points: &[Point],
    window: usize,
    aero: &FlightAero,
    plane: &TablePlane,
    dt: f64,
    max_time: f64,
) -> Option<Contact> {
    let last = points.last()?;
    let used = &points[points.len().saturating_sub(window.max(4))..];
    let fit = PolyFit::new(used, last.t, 2)?;
    if !(dt.is_finite() && dt > 0.0 && max_time.is_finite() && max_time > 0.0) {
        return None;
    }
    let (mut p, mut v) = (fit.pos(last.t), fit.vel(last.t));
    let t_mid = used.iter().map(|q| q.t).sum::<f64>() / used.len() as f64;
    let excess = fit.acc() - aero.acc(&fit.vel(t_mid));
    let aero = &FlightAero {
        extra_acc: aero.extra_acc + aero.observed_weight * excess,
        ..*aero
    };
    let mut h0 = plane.distance(&p);
    if h0.is_nan() || h0 <= 0.0 {
        return None;
    }
    let steps = (max_time / dt).ceil() as usize;
    for k in 0..steps {
        let (pn, vn) = aero.step(&p, &v, dt);
        let h1 = plane.distance(&pn);
        if !h1.is_finite() {
            return None;
        }
        if h1 <= 0.0 {
            let f = h0 / (h0 - h1);
            return Some(Contact {
                t: last.t + (k as f64 + f) * dt,
                pos: p + f * (pn - p),
                vel: v + f * (vn - v),
            });
        }
        (p, v, h0) = (pn, vn, h1);
    }
    None
}

/// The pre-bounce aerodynamics that minimise the mean of `score(i, contact)` over shots `i` of
/// `observed` (each shot's observed frames; `contact` its `ballistic_landing`, `None` when it did not
/// land): a grid over drag 0..0.6 1/m and a vertical extra acceleration -8..+2 m/s^2, the shot's own
/// weight 0..1, and finer grids around the best cell. [`landing_distance`] scores the landing alone.
pub fn fit_flight_aero(
    observed: &[&[Point]],
    window: usize,
    plane: &TablePlane,
    score: impl Fn(usize, Option<&Contact>) -> f64,
) -> Result<(FlightAero, f64), BounceError> {
    if observed.is_empty() {
        return Err(BounceError::NoBounces);
    }
    let cost = |aero: &FlightAero| -> f64 {
        let n = observed.len() as f64;
        observed
            .iter()
            .enumerate()
            .map(|(i, obs)| {
                let contact = ballistic_landing(obs, window, aero, plane, 0.002, 1.5);
                score(i, contact.as_ref()) / n
            })
            .sum()
    };
    let at = |k: f64, az: f64, w: f64| FlightAero {
        drag_k: k.max(0.0),
        extra_acc: Vector3::new(0.0, 0.0, az),
        observed_weight: w,
    };
    type Best = (f64, FlightAero);
    let search = |best: &mut Best, k0: f64, dk: f64, a0: f64, da: f64, n: [usize; 2], w: f64| {
        for i in 0..=n[0] {
            for j in 0..=n[1] {
                let aero = at(k0 + i as f64 * dk, a0 + j as f64 * da, w);
                let c = cost(&aero);
                if c < best.0 {
                    *best = (c, aero);
                }
            }
        }
    };
    // Coarse drag x vertical grid with pooled constants only, then the shot's own weight in steps of
    // 0.2, each with a finer grid around the coarse best, then a last refinement.
    let mut best: Best = (f64::INFINITY, at(0.0, 0.0, 0.0));
    search(&mut best, 0.0, 0.05, -8.0, 0.5, [12, 20], 0.0);
    let coarse = best.1;
    for step in 0..=5 {
        let (k, az) = (coarse.drag_k, coarse.extra_acc.z);
        search(
            &mut best,
            k - 0.04,
            0.02,
            az - 0.4,
            0.2,
            [4, 4],
            step as f64 * 0.2,
        );
    }
    let b = best.1;
    let (k, az) = (b.drag_k, b.extra_acc.z);
    search(
        &mut best,
        k - 0.01,
        0.01,
        az - 0.1,
        0.1,
        [2, 2],
        b.observed_weight,
    );
    let (c, b) = best;
    Ok((b, c))
}

// ---------------------------------------------------------------------------------------------
// Spin-aware chain: drag + Magnus fitted to the frames (free, or MAP under a Gaussian spin prior
// learned on training flights), a linear bounce map learned on training bounces, and a ridge
// correction of the predicted crossing learned on training residuals. Training-path code: it
// allocates (it is not on the per-point streaming path).

/// Flight with quadratic drag and a constant Magnus vector: `a = -g e_z - drag_k |v| v + magnus x v`.
/// `magnus` (1/s) is the Magnus coefficient times the spin; its component along `v` has no effect.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpinState {
    pub t: f64,
    pub pos: Vector3<f64>,
    pub vel: Vector3<f64>,
    pub magnus: Vector3<f64>,
    pub drag_k: f64,
}

fn spin_acc(drag_k: f64, magnus: &Vector3<f64>, v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(0.0, 0.0, -crate::units::G) - drag_k * v.norm() * v + magnus.cross(v)
}

fn spin_rk4(
    drag_k: f64,
    m: &Vector3<f64>,
    p: &Vector3<f64>,
    v: &Vector3<f64>,
    h: f64,
) -> (Vector3<f64>, Vector3<f64>) {
    let k1v = spin_acc(drag_k, m, v);
    let v2 = v + k1v * (h / 2.0);
    let k2v = spin_acc(drag_k, m, &v2);
    let v3 = v + k2v * (h / 2.0);
    let k3v = spin_acc(drag_k, m, &v3);
    let v4 = v + k3v * h;
    let k4v = spin_acc(drag_k, m, &v4);
    (
        p + (v + 2.0 * v2 + 2.0 * v3 + v4) * (h / 6.0),
        v + (k1v + 2.0 * k2v + 2.0 * k3v + k4v) * (h / 6.0),
    )
}

/// Largest integration step of the spin flight (s); segments between frames are split evenly.
const SPIN_STEP: f64 = 0.002;

impl SpinState {
    /// The state `dt` seconds later (or earlier, `dt < 0`), RK4 in equal steps of at most 2 ms.
    pub fn advanced(&self, dt: f64) -> SpinState {
        if !dt.is_finite() || dt == 0.0 {
            return *self;
        }
        let n = (dt.abs() / SPIN_STEP).ceil().max(1.0) as usize;
        let h = dt / n as f64;
        let (mut p, mut v) = (self.pos, self.vel);
        for _ in 0..n {
            (p, v) = spin_rk4(self.drag_k, &self.magnus, &p, &v, h);
        }
        SpinState {
            t: self.t + dt,
            pos: p,
            vel: v,
            ..*self
        }
    }

    /// Positions at `times` (ascending), integrating from this state's time both ways.
    fn positions_at(&self, times: &[f64], out: &mut Vec<Vector3<f64>>) {
        out.clear();
        out.resize(times.len(), Vector3::zeros());
        let split = times.partition_point(|&t| t < self.t);
        let mut s = *self;
        for i in (0..split).rev() {
            s = s.advanced(times[i] - s.t);
            out[i] = s.pos;
        }
        let mut s = *self;
        for i in split..times.len() {
            s = s.advanced(times[i] - s.t);
            out[i] = s.pos;
        }
    }

    /// The first contact with `plane` going down within `max_time` (RK4 steps of `dt`).
    pub fn landing(&self, plane: &TablePlane, dt: f64, max_time: f64) -> Option<Contact> {
        if !(dt.is_finite() && dt > 0.0 && max_time.is_finite() && max_time > 0.0) {
            return None;
        }
        let (mut p, mut v) = (self.pos, self.vel);
        let mut h0 = plane.distance(&p);
        if h0.is_nan() || h0 <= 0.0 {
            return None;
        }
        for k in 0..(max_time / dt).ceil() as usize {
            let (pn, vn) = spin_rk4(self.drag_k, &self.magnus, &p, &v, dt);
            let h1 = plane.distance(&pn);
            if !h1.is_finite() {
                return None;
            }
            if h1 <= 0.0 {
                let f = h0 / (h0 - h1);
                return Some(Contact {
                    t: self.t + (k as f64 + f) * dt,
                    pos: p + f * (pn - p),
                    vel: v + f * (vn - v),
                });
            }
            (p, v, h0) = (pn, vn, h1);
        }
        None
    }

    /// The first rising crossing of world height `strike_z` (or, when the flight peaks below it, its
    /// apex: `reached` false) within `max_time`, RK4 steps of `dt`.
    pub fn strike(
        &self,
        strike_z: f64,
        dt: f64,
        max_time: f64,
    ) -> Option<(f64, Vector3<f64>, bool)> {
        if !(dt.is_finite() && dt > 0.0 && max_time.is_finite() && max_time > 0.0) {
            return None;
        }
        let (mut p, mut v) = (self.pos, self.vel);
        for k in 0..(max_time / dt).ceil() as usize {
            let (pn, vn) = spin_rk4(self.drag_k, &self.magnus, &p, &v, dt);
            if !(pn.iter().chain(vn.iter()).all(|c| c.is_finite())) {
                return None;
            }
            let t = self.t + k as f64 * dt;
            if p.z < strike_z && pn.z >= strike_z {
                let f = (strike_z - p.z) / (pn.z - p.z);
                let mut x = p + f * (pn - p);
                x.z = strike_z;
                return Some((t + f * dt, x, true));
            }
            if v.z > 0.0 && vn.z <= 0.0 {
                let f = v.z / (v.z - vn.z);
                return Some((t + f * dt, p + f * (pn - p), false));
            }
            (p, v) = (pn, vn);
        }
        None
    }
}

/// The frames re-timed on a steady clock: each frame's index `k` on a grid of `period` seconds
/// (rounded from its offset to the first frame, so dropped frames keep their place), then the
/// least-squares line `t = t0 + T k` through (k, t) gives its time. Camera timestamps jitter by a
/// millisecond or two around a steady period; at 3-4 m/s that is several millimetres along the
/// track, more than the position noise. Returns the frames unchanged when there are fewer than 3
/// or the indices are not increasing.
pub fn steady_clock(points: &[Point], period: f64) -> Vec<Point> {
    let mut out = points.to_vec();
    let Some(first) = points.first() else {
        return out;
    };
    if points.len() < 3 || !(period.is_finite() && period > 0.0) {
        return out;
    }
    let k: Vec<f64> = points
        .iter()
        .map(|p| ((p.t - first.t) / period).round())
        .collect();
    if k.windows(2).any(|w| w[1] <= w[0] || w[1].is_nan()) || k.iter().any(|v| !v.is_finite()) {
        return out;
    }
    let n = k.len() as f64;
    let (mk, mt) = (
        k.iter().sum::<f64>() / n,
        points.iter().map(|p| p.t - first.t).sum::<f64>() / n,
    );
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (ki, p) in k.iter().zip(points) {
        sxy += (ki - mk) * (p.t - first.t - mt);
        sxx += (ki - mk) * (ki - mk);
    }
    if sxx <= 0.0 {
        return out;
    }
    let slope = sxy / sxx;
    for (o, ki) in out.iter_mut().zip(&k) {
        o.t = first.t + mt + slope * (ki - mk);
    }
    out
}

/// Acceleration of a quadratic least-squares fit of `points` (constant over them), m/s^2; `None`
/// when there are fewer than 4 points or the fit fails.
pub fn quadratic_acceleration(points: &[Point]) -> Option<Vector3<f64>> {
    let last = points.last()?;
    PolyFit::new(points, last.t, 2).map(|f| f.acc())
}

/// A Gaussian prior on the Magnus vector: its mean and precision (inverse covariance), 1/s units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpinPrior {
    pub mean: Vector3<f64>,
    pub precision: Matrix3<f64>,
}

impl SpinPrior {
    /// Mean and full covariance of `samples` (Magnus vectors of training flights), the covariance
    /// shrunk toward its own diagonal mean by `shrink` (0..1) and scaled by `scale` (> 0: a wider or
    /// narrower prior), then inverted. Needs 4 samples.
    pub fn from_samples(
        samples: &[Vector3<f64>],
        shrink: f64,
        scale: f64,
    ) -> Result<Self, BounceError> {
        if samples.len() < 4 {
            return Err(BounceError::TooFewContacts(samples.len()));
        }
        if !(scale.is_finite() && scale > 0.0 && (0.0..=1.0).contains(&shrink)) {
            return Err(BounceError::InvalidParameter(format!(
                "prior shrink {shrink} must be in [0, 1] and scale {scale} > 0"
            )));
        }
        let n = samples.len() as f64;
        let mean = samples.iter().sum::<Vector3<f64>>() / n;
        let cov = samples
            .iter()
            .map(|m| (m - mean) * (m - mean).transpose())
            .sum::<Matrix3<f64>>()
            / (n - 1.0);
        let iso = Matrix3::identity() * (cov.trace() / 3.0).max(1e-12);
        let cov = ((1.0 - shrink) * cov + shrink * iso + Matrix3::identity() * 1e-9) * scale;
        let precision = cov
            .try_inverse()
            .filter(|p| p.iter().all(|c| c.is_finite()))
            .ok_or(BounceError::DegeneratePlane)?;
        Ok(Self { mean, precision })
    }

    /// The same prior expressed in other axes: `rot` takes this prior's axes to the new ones.
    pub fn rotated(&self, rot: &Rotation3<f64>) -> SpinPrior {
        let r = rot.matrix();
        SpinPrior {
            mean: r * self.mean,
            precision: r * self.precision * r.transpose(),
        }
    }
}

/// A drag + Magnus fit of observed frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpinFit {
    /// The fitted state at the latest frame's time.
    pub state: SpinState,
    /// RMS of the position residuals per coordinate, metres.
    pub rms: f64,
    pub iterations: usize,
}

/// Fits position, velocity and Magnus vector at the latest of `points`, and the drag constant, by
/// Levenberg-Marquardt with forward-difference Jacobians: minimises `sum |r|^2 / sigma^2 +
/// (m - mean)' P (m - mean) + drag_precision (k - drag_k)^2` with the prior's `P` (`None`: a free
/// fit, with a negligible pull to zero on the unobservable component of `m` along `v`). A
/// `drag_precision` of 1e12 or more pins the drag at `drag_k`.
pub fn fit_spin_flight(
    points: &[Point],
    drag_k: f64,
    drag_precision: f64,
    prior: Option<&SpinPrior>,
    sigma: f64,
) -> Result<SpinFit, BounceError> {
    let fit_drag = drag_precision < 1e12;
    type V10 = nalgebra::SVector<f64, 10>;
    type M10 = nalgebra::SMatrix<f64, 10, 10>;
    if points.len() < 6 {
        return Err(BounceError::TooFewContacts(points.len()));
    }
    if !(sigma.is_finite() && sigma > 0.0 && drag_k.is_finite() && drag_precision >= 0.0) {
        return Err(BounceError::InvalidParameter(format!(
            "sigma {sigma} must be > 0 and drag {drag_k} finite"
        )));
    }
    if points
        .windows(2)
        .any(|w| w[1].t <= w[0].t || w[1].t.is_nan() || w[0].t.is_nan())
    {
        return Err(BounceError::InvalidParameter(
            "frame times must increase".into(),
        ));
    }
    let last = points[points.len() - 1];
    let fit = PolyFit::new(points, last.t, 2).ok_or(BounceError::DegeneratePlane)?;
    let (mean, precision) = prior.map_or((Vector3::zeros(), Matrix3::identity() * 1e-6), |p| {
        (p.mean, p.precision)
    });
    let mut pm = M10::zeros();
    pm.fixed_view_mut::<3, 3>(6, 6).copy_from(&precision);
    // The drag: pinned when not fitted, a weak pull to its start when it is.
    pm[(9, 9)] = drag_precision.min(1e12);
    let mut mu = V10::zeros();
    mu.fixed_rows_mut::<3>(6).copy_from(&mean);
    mu[9] = drag_k;
    let times: Vec<f64> = points.iter().map(|p| p.t).collect();
    let obs: Vec<Vector3<f64>> = points.iter().map(vec3).collect();
    let state_of = |th: &V10| SpinState {
        t: last.t,
        pos: Vector3::new(th[0], th[1], th[2]),
        vel: Vector3::new(th[3], th[4], th[5]),
        magnus: Vector3::new(th[6], th[7], th[8]),
        drag_k: th[9],
    };
    let mut buf = Vec::with_capacity(points.len());
    let mut residuals = |th: &V10, out: &mut Vec<f64>| {
        state_of(th).positions_at(&times, &mut buf);
        out.clear();
        for (m, o) in buf.iter().zip(&obs) {
            out.extend((m - o).iter().map(|r| r / sigma));
        }
    };
    let cost = |th: &V10, r: &[f64]| {
        let d = th - mu;
        r.iter().map(|x| x * x).sum::<f64>() + (d.transpose() * pm * d)[0]
    };
    let p0 = fit.pos(last.t);
    let v0 = fit.vel(last.t);
    let mut th = V10::from_column_slice(&[
        p0.x, p0.y, p0.z, v0.x, v0.y, v0.z, mean.x, mean.y, mean.z, drag_k,
    ]);
    let mut r = Vec::new();
    residuals(&th, &mut r);
    let mut c = cost(&th, &r);
    let mut lambda = 1e-3;
    let mut rj = Vec::new();
    let mut iterations = 0;
    for _ in 0..50 {
        iterations += 1;
        // Forward-difference Jacobian, one column per parameter.
        let mut jac = nalgebra::DMatrix::<f64>::zeros(r.len(), 10);
        for j in 0..10 {
            if j == 9 && !fit_drag {
                continue;
            }
            let eps = 1e-6 * th[j].abs().max(if j < 3 { 1.0 } else { 0.1 });
            let mut tj = th;
            tj[j] += eps;
            residuals(&tj, &mut rj);
            for (i, (a, b)) in rj.iter().zip(&r).enumerate() {
                jac[(i, j)] = (a - b) / eps;
            }
        }
        let rv = nalgebra::DVector::from_column_slice(&r);
        let jt = jac.transpose();
        let h: M10 = M10::from_fn(|i, j| (jt.row(i) * jac.column(j))[0]) + pm;
        let g: V10 = V10::from_fn(|i, _| (jt.row(i) * &rv)[0]) + pm * (th - mu);
        let mut improved = false;
        for _ in 0..12 {
            let mut hd = h;
            for i in 0..10 {
                hd[(i, i)] += lambda * h[(i, i)].max(1e-9);
            }
            let Some(step) = hd.cholesky().map(|ch| ch.solve(&(-g))) else {
                lambda *= 10.0;
                continue;
            };
            let cand = th + step;
            let mut rc = Vec::new();
            residuals(&cand, &mut rc);
            let cc = cost(&cand, &rc);
            if cc.is_finite() && cc < c {
                let small = c - cc < 1e-10 * c.max(1e-30);
                (th, r, c) = (cand, rc, cc);
                lambda = (lambda / 3.0).max(1e-9);
                improved = !small;
                break;
            }
            lambda *= 4.0;
        }
        if !improved {
            break;
        }
    }
    let state = state_of(&th);
    let n = r.len().max(1) as f64;
    let rms = sigma * (r.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    let ok = [state.pos, state.vel, state.magnus]
        .iter()
        .all(|v| v.iter().all(|c| c.is_finite()))
        && state.drag_k.is_finite();
    if !ok {
        return Err(BounceError::DegeneratePlane);
    }
    Ok(SpinFit {
        state,
        rms,
        iterations,
    })
}

/// Rows, feature width and target width of a regression's rows `x`, `y`: at least 2 rows, as many
/// targets as features rows, every row as wide as the first.
fn row_shape(x: &[Vec<f64>], y: &[Vec<f64>]) -> Result<(usize, usize, usize), BounceError> {
    let (n, d) = (x.len(), x.first().map_or(0, Vec::len));
    let k = y.first().map_or(0, Vec::len);
    if n < 2 || n != y.len() || d == 0 || k == 0 {
        return Err(BounceError::TooFewContacts(n));
    }
    if x.iter().any(|r| r.len() != d) || y.iter().any(|r| r.len() != k) {
        return Err(BounceError::InvalidParameter("ragged rows".into()));
    }
    Ok((n, d, k))
}

/// Per-column mean and standard deviation of the rows `x` (`d` columns each; a constant column gets
/// scale 1): the standardisation of [`Ridge`] and [`KernelRidge`].
fn standardisation(x: &[Vec<f64>], d: usize) -> (Vec<f64>, Vec<f64>) {
    let nf = x.len() as f64;
    let mean: Vec<f64> = (0..d)
        .map(|j| x.iter().map(|r| r[j]).sum::<f64>() / nf)
        .collect();
    let scale: Vec<f64> = (0..d)
        .map(|j| {
            let s = (x.iter().map(|r| (r[j] - mean[j]).powi(2)).sum::<f64>() / nf).sqrt();
            if s > 1e-12 { s } else { 1.0 }
        })
        .collect();
    (mean, scale)
}

/// Ridge regression `y = intercept + W (x - mean) / scale` on standardised features (per-feature
/// mean and standard deviation of the training rows; a constant feature gets scale 1). `lambda`
/// penalises `|W|^2` in standardised units; the intercept is not penalised.
#[derive(Debug, Clone, PartialEq)]
pub struct Ridge {
    pub mean: Vec<f64>,
    pub scale: Vec<f64>,
    pub intercept: Vec<f64>,
    /// `outputs x features`.
    pub weights: nalgebra::DMatrix<f64>,
}

impl Ridge {
    /// Fits rows `x` (features) to rows `y` (targets). Needs at least 2 rows of equal widths.
    pub fn fit(x: &[Vec<f64>], y: &[Vec<f64>], lambda: f64) -> Result<Self, BounceError> {
        let (n, d, k) = row_shape(x, y)?;
        if !(lambda.is_finite() && lambda >= 0.0) {
            return Err(BounceError::InvalidParameter(format!("lambda {lambda}")));
        }
        let nf = n as f64;
        let (mean, scale) = standardisation(x, d);
        let intercept: Vec<f64> = (0..k)
            .map(|j| y.iter().map(|r| r[j]).sum::<f64>() / nf)
            .collect();
        let xs = nalgebra::DMatrix::from_fn(n, d, |i, j| (x[i][j] - mean[j]) / scale[j]);
        let ys = nalgebra::DMatrix::from_fn(n, k, |i, j| y[i][j] - intercept[j]);
        let a = xs.transpose() * &xs + nalgebra::DMatrix::identity(d, d) * lambda.max(1e-10);
        let b = xs.transpose() * ys;
        let w = a
            .cholesky()
            .map(|c| c.solve(&b))
            .ok_or(BounceError::DegeneratePlane)?;
        if !w.iter().all(|c| c.is_finite()) {
            return Err(BounceError::DegeneratePlane);
        }
        Ok(Self {
            mean,
            scale,
            intercept,
            weights: w.transpose(),
        })
    }

    /// The prediction for one feature row (its width must match the training rows').
    pub fn predict(&self, x: &[f64]) -> Vec<f64> {
        (0..self.intercept.len())
            .map(|o| {
                self.intercept[o]
                    + (0..self.mean.len().min(x.len()))
                        .map(|j| self.weights[(o, j)] * (x[j] - self.mean[j]) / self.scale[j])
                        .sum::<f64>()
            })
            .collect()
    }
}

/// Kernel ridge regression (the posterior mean of a Gaussian process) on standardised features,
/// kernel `k(a, b) = linear * a.b / d + exp(-|a - b|^2 / (2 length^2 d))` for `d` features (so a
/// `length` of 1 is about the typical distance between two rows), targets centred on their mean:
/// `y(x) = mean_y + k(x)' (K + lambda I)^-1 (y - mean_y)`. `linear` > 0 adds a linear trend (ridge
/// regression with penalty `lambda d / linear` when the RBF part is negligible); a large `lambda`
/// shrinks to the targets' mean.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelRidge {
    pub mean: Vec<f64>,
    pub scale: Vec<f64>,
    pub intercept: Vec<f64>,
    pub length: f64,
    pub linear: f64,
    /// The training rows, standardised (`rows x features`).
    rows: nalgebra::DMatrix<f64>,
    /// `(K + lambda I)^-1 (y - mean_y)`, `rows x outputs`.
    alpha: nalgebra::DMatrix<f64>,
}

impl KernelRidge {
    /// Fits rows `x` (features) to rows `y` (targets). Needs at least 2 rows of equal widths,
    /// `length` > 0, `linear` >= 0 and `lambda` > 0.
    pub fn fit(
        x: &[Vec<f64>],
        y: &[Vec<f64>],
        length: f64,
        linear: f64,
        lambda: f64,
    ) -> Result<Self, BounceError> {
        Self::fit_weighted(x, y, &vec![1.0; x.len()], length, linear, lambda)
    }

    /// Huber-robust fit: `rounds` of iteratively reweighted fits, each row's weight
    /// `min(1, c / |r|)` from its residual vector `r` under the previous fit, with `c` = `huber`
    /// times the median `|r|` (so rows far off the trend, like a mistracked shot, pull less).
    pub fn fit_robust(
        x: &[Vec<f64>],
        y: &[Vec<f64>],
        (length, linear, lambda): (f64, f64, f64),
        huber: f64,
        rounds: usize,
    ) -> Result<Self, BounceError> {
        if !(huber.is_finite() && huber > 0.0) {
            return Err(BounceError::InvalidParameter(format!(
                "huber threshold {huber} must be > 0"
            )));
        }
        let mut model = Self::fit(x, y, length, linear, lambda)?;
        for _ in 0..rounds {
            let r: Vec<f64> = x
                .iter()
                .zip(y)
                .map(|(xi, yi)| {
                    let p = model.predict(xi);
                    p.iter()
                        .zip(yi)
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum::<f64>()
                        .sqrt()
                })
                .collect();
            let mut sorted = r.clone();
            sorted.sort_by(f64::total_cmp);
            let c = huber * sorted[sorted.len() / 2].max(1e-12);
            let w: Vec<f64> = r.iter().map(|ri| (c / ri.max(1e-300)).min(1.0)).collect();
            model = Self::fit_weighted(x, y, &w, length, linear, lambda)?;
        }
        Ok(model)
    }

    /// Weighted fit: row `i`'s squared error counts `w[i]` (> 0) times; the intercept is the
    /// targets' weighted mean.
    pub fn fit_weighted(
        x: &[Vec<f64>],
        y: &[Vec<f64>],
        w: &[f64],
        length: f64,
        linear: f64,
        lambda: f64,
    ) -> Result<Self, BounceError> {
        if w.len() != x.len() || w.iter().any(|wi| !(wi.is_finite() && *wi > 0.0)) {
            return Err(BounceError::InvalidParameter(
                "one finite positive weight per row".into(),
            ));
        }
        let (n, d, k) = row_shape(x, y)?;
        if !(length.is_finite()
            && length > 0.0
            && linear.is_finite()
            && linear >= 0.0
            && lambda.is_finite()
            && lambda > 0.0)
        {
            return Err(BounceError::InvalidParameter(format!(
                "kernel length {length} and lambda {lambda} must be > 0, linear {linear} >= 0"
            )));
        }
        if x.iter().chain(y).flatten().any(|v| !v.is_finite()) {
            return Err(BounceError::InvalidParameter("non-finite row".into()));
        }
        let (mean, scale) = standardisation(x, d);
        let wsum: f64 = w.iter().sum();
        let intercept: Vec<f64> = (0..k)
            .map(|j| y.iter().zip(w).map(|(r, wi)| wi * r[j]).sum::<f64>() / wsum)
            .collect();
        let rows = nalgebra::DMatrix::from_fn(n, d, |i, j| (x[i][j] - mean[j]) / scale[j]);
        let mut model = Self {
            mean,
            scale,
            intercept,
            length,
            linear,
            rows,
            alpha: nalgebra::DMatrix::zeros(0, 0),
        };
        let mut gram = nalgebra::DMatrix::from_fn(n, n, |i, j| {
            model.kernel(model.rows.row(i).iter().copied(), j)
        });
        // Weighted least squares in the dual: (K + lambda W^-1) alpha = y.
        for (i, wi) in w.iter().enumerate() {
            gram[(i, i)] += lambda / wi;
        }
        let ys = nalgebra::DMatrix::from_fn(n, k, |i, j| y[i][j] - model.intercept[j]);
        let alpha = gram
            .cholesky()
            .map(|c| c.solve(&ys))
            .ok_or(BounceError::DegeneratePlane)?;
        if !alpha.iter().all(|c| c.is_finite()) {
            return Err(BounceError::DegeneratePlane);
        }
        model.alpha = alpha;
        Ok(model)
    }

    /// The standardised training rows (`rows x features`).
    pub fn rows(&self) -> &nalgebra::DMatrix<f64> {
        &self.rows
    }

    /// The dual coefficients (`rows x outputs`): the prediction is `intercept + k(x)' alpha`.
    pub fn alpha(&self) -> &nalgebra::DMatrix<f64> {
        &self.alpha
    }

    /// The kernel between a standardised row and training row `j`.
    fn kernel(&self, a: impl Iterator<Item = f64>, j: usize) -> f64 {
        let d = self.rows.ncols() as f64;
        let (mut dot, mut dist2) = (0.0, 0.0);
        for (ai, bi) in a.zip(self.rows.row(j).iter()) {
            dot += ai * bi;
            dist2 += (ai - bi) * (ai - bi);
        }
        self.linear * dot / d + (-dist2 / (2.0 * self.length * self.length * d)).exp()
    }

    /// The prediction for one feature row (its width must match the training rows').
    pub fn predict(&self, x: &[f64]) -> Vec<f64> {
        let xs: Vec<f64> = (0..self.mean.len())
            .map(|j| (x.get(j).copied().unwrap_or(self.mean[j]) - self.mean[j]) / self.scale[j])
            .collect();
        let kx: Vec<f64> = (0..self.rows.nrows())
            .map(|j| self.kernel(xs.iter().copied(), j))
            .collect();
        (0..self.intercept.len())
            .map(|o| {
                self.intercept[o]
                    + kx.iter()
                        .enumerate()
                        .map(|(j, kj)| kj * self.alpha[(j, o)])
                        .sum::<f64>()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::{balls, integrate_flight};

    fn to_points(flight: &crate::physics::Flight, t0: f64) -> Vec<Point> {
        flight
            .states
            .iter()
            .enumerate()
            .map(|(k, s)| Point::new(t0 + k as f64 * flight.dt, s.pos.x, s.pos.y, s.pos.z))
            .collect()
    }

    #[test]
    fn plane_fit_recovers_a_known_tilt() {
        let truth = TablePlane {
            a: 0.03,
            b: -0.02,
            c: 0.0125,
        };
        // A grid of contacts with a deterministic +-0.5 mm pattern of noise.
        let mut contacts = Vec::new();
        for i in 0..9 {
            for j in 0..13 {
                let (x, y) = (-0.8 + 0.2 * i as f64, -1.3 + 0.2 * j as f64);
                let noise = 0.0005 * (((i * 7 + j * 3) % 5) as f64 - 2.0) / 2.0;
                contacts.push(Vector3::new(x, y, truth.z_at(x, y) + noise));
            }
        }
        let p = fit_plane(&contacts).expect("a grid determines a plane");
        assert!((p.b - truth.b).abs() < 2e-4, "{p:?}");
        assert!((p.c - truth.c).abs() < 2e-4, "{p:?}");
        assert!((p.a - truth.a).abs() < 3e-4, "{p:?}");
        // Exact points are recovered to rounding.
        let exact: Vec<_> = contacts
            .iter()
            .map(|c| Vector3::new(c.x, c.y, truth.z_at(c.x, c.y)))
            .collect();
        let q = fit_plane(&exact).expect("a grid determines a plane");
        assert!(
            (q.a - truth.a).abs() < 1e-12
                && (q.b - truth.b).abs() < 1e-12
                && (q.c - truth.c).abs() < 1e-12
        );
    }

    #[test]
    fn plane_fit_refuses_too_few_collinear_or_non_finite_contacts() {
        let two = [Vector3::new(0.0, 0.0, 0.0), Vector3::new(1.0, 0.0, 0.0)];
        assert_eq!(fit_plane(&two), Err(BounceError::TooFewContacts(2)));
        let line: Vec<_> = (0..5)
            .map(|i| Vector3::new(i as f64, 2.0 * i as f64, 0.1))
            .collect();
        assert_eq!(fit_plane(&line), Err(BounceError::DegeneratePlane));
        let nan = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.0, 1.0, f64::NAN),
        ];
        assert_eq!(fit_plane(&nan), Err(BounceError::DegeneratePlane));
    }

    #[test]
    fn frictionless_bounce_on_a_tilted_plane_reflects_about_its_normal() {
        let plane = TablePlane {
            a: 0.0,
            b: 0.1,
            c: -0.05,
        };
        let model = BounceModel {
            surface: Surface {
                restitution: 0.8,
                friction: 0.0,
            },
            ..BounceModel::from_spec(&balls::TABLE_TENNIS)
        };
        let v = Vector3::new(1.0, 3.0, -2.5);
        let s = BallState {
            pos: Vector3::new(0.2, 0.4, 0.0),
            vel: v,
            spin: Vector3::zeros(),
        };
        let out = bounce_on_plane(&s, &plane, &model);
        let n = plane.normal();
        let expected = v - (1.0 + 0.8) * v.dot(&n) * n;
        assert!(
            (out.vel - expected).norm() < 1e-12,
            "{:?} vs {expected:?}",
            out.vel
        );
        assert!(out.spin.norm() < 1e-12);
        assert_eq!(out.pos, s.pos);
    }

    #[test]
    fn crossing_interpolation_on_a_hand_made_polyline() {
        let pts = [
            Point::new(0.0, 0.0, 0.0, 0.30),
            Point::new(0.1, 0.1, 0.0, 0.10), // going down: not a rising crossing
            Point::new(0.2, 0.2, 0.5, 0.20),
            Point::new(0.3, 0.4, 1.0, 0.40),
        ];
        let c = rising_crossing(&pts, 0.25, 0.0).expect("rises through 0.25 in [0.2, 0.3]");
        assert!((c.t - 0.225).abs() < 1e-12 && (c.x - 0.25).abs() < 1e-12);
        assert!((c.y - 0.625).abs() < 1e-12 && c.z == 0.25);
        assert_eq!(rising_crossing(&pts, 0.25, 0.3), None);
        assert_eq!(rising_crossing(&pts, 0.5, 0.0), None);
        let p = position_at(&pts, 0.25).expect("inside the span");
        assert!((p - Vector3::new(0.3, 0.75, 0.3)).norm() < 1e-12);
        assert_eq!(position_at(&pts, 0.31), None);
        assert_eq!(position_at(&pts, -0.01), None);
        let landing =
            landing_on_plane(&pts, &TablePlane::level(0.2)).expect("crosses 0.2 going down");
        assert!((landing.t - 0.05).abs() < 1e-12, "{landing:?}");
        // Velocity: between the central differences at samples 0 (forward: (1, 0, -2)) and 1
        // ((1, 2.5, -0.5)), halfway.
        assert!(
            (landing.vel - Vector3::new(1.0, 1.25, -1.25)).norm() < 1e-12,
            "{:?}",
            landing.vel
        );
    }

    /// A simulated table-tennis shot (catalogue aerodynamics, no spin) bouncing on a level plane.
    fn simulated_shot() -> (balls::BallSpec, f64, Vec<Point>, f64) {
        let spec = balls::TABLE_TENNIS;
        let contact_z = 0.02;
        let start = BallState {
            pos: Vector3::new(0.2, -1.4, 0.35),
            vel: Vector3::new(-0.3, 4.0, 2.0),
            spin: Vector3::zeros(),
        };
        let flight = integrate_flight(&spec, &start, contact_z, 0.001, 1.2, 2);
        let contact_t = flight.contacts.first().copied().unwrap_or(f64::NAN);
        (spec, contact_z, to_points(&flight, 100.0), contact_t)
    }

    #[test]
    fn bounce_of_a_simulated_flight_is_predicted_at_the_strike_height() {
        let (spec, contact_z, truth, contact_t) = simulated_shot();
        let plane = TablePlane::level(contact_z);
        let model = BounceModel::from_spec(&spec);
        // The pre-bounce flight as a predictor gives it: samples every 2 ms up to just past the contact.
        assert!(contact_t.is_finite(), "the simulated ball bounces");
        // Samples continue the pre-bounce flight below the table, as a predictor without bounce does:
        // extrapolate the last pre-contact 2 ms samples linearly past the contact.
        let k = (contact_t / 0.001).floor() as usize;
        let mut pre: Vec<Point> = truth[..=k].iter().step_by(2).copied().collect();
        let (a, b) = (pre[pre.len() - 2], pre[pre.len() - 1]);
        pre.push(Point::new(
            2.0 * b.t - a.t,
            2.0 * b.x - a.x,
            2.0 * b.y - a.y,
            2.0 * b.z - a.z,
        ));
        let contact = landing_on_plane(&pre, &plane).expect("the samples reach the table");
        let cross = predict_strike_crossing(&contact, &plane, &model, 0.25, 0.001, 1.0)
            .expect("valid model")
            .expect("a lively rebound rises through 0.25 m");
        assert!(cross.reached);
        let observed =
            rising_crossing(&truth, 0.25, contact.t).expect("the simulated rebound rises");
        let err = (cross.pos - Vector3::new(observed.x, observed.y, observed.z)).norm();
        // Finite differences on 2 ms samples and the interpolated contact: a few millimetres at most.
        assert!(
            err < 0.004,
            "crossing error {err} m: {cross:?} vs {observed:?}"
        );
        assert!(
            (cross.t - observed.t).abs() < 0.002,
            "{} vs {}",
            cross.t,
            observed.t
        );
        // The rebound is real: faster than 1 m/s upward, slower along y than before (friction).
        assert!(cross.rebound.vel.z > 1.0 && cross.rebound.vel.y < contact.vel.y);
    }

    #[test]
    fn observed_bounces_recover_the_restitution_and_friction_they_were_made_with() {
        let plane = TablePlane::level(0.02);
        let surface = Surface {
            restitution: 0.9,
            friction: 0.2,
        };
        let spec = balls::BallSpec {
            surface,
            lift_slope: 0.0,
            ..balls::TABLE_TENNIS
        };
        let mut bounces = Vec::new();
        for k in 0..12 {
            let degree = 2 + k % 2;
            let start = BallState {
                pos: Vector3::new(0.0, -1.3, 0.3 + 0.02 * k as f64),
                vel: Vector3::new(0.1 * k as f64 - 0.5, 3.0 + 0.25 * k as f64, 1.0),
                spin: Vector3::zeros(),
            };
            // 8 ms frames like a 125 Hz camera, integrated at 1 ms.
            let flight = integrate_flight(&spec, &start, 0.02, 0.001, 1.0, 2);
            let frames: Vec<Point> = to_points(&flight, 0.0).into_iter().step_by(8).collect();
            let b = observe_bounce(&frames, 0, 8, degree).expect("one clear bounce");
            let contact_t = flight.contacts[0];
            assert!((b.t - contact_t).abs() < 5e-4, "{} vs {contact_t}", b.t);
            assert!((b.pos.z - 0.02).abs() < 2e-3, "{:?}", b.pos);
            bounces.push(b);
        }
        let start = BounceModel::from_spec(&balls::TABLE_TENNIS);
        let fitted = fit_bounce_surface(&bounces, &plane, &start).expect("twelve bounces");
        assert!(
            (fitted.surface.restitution - 0.9).abs() < 0.02,
            "{:?}",
            fitted.surface
        );
        assert!(
            (fitted.surface.friction - 0.2).abs() < 0.03,
            "{:?}",
            fitted.surface
        );
        assert!(bounce_mse(&bounces, &plane, &fitted) <= bounce_mse(&bounces, &plane, &start));
        assert_eq!(
            fit_bounce_surface(&[], &plane, &start),
            Err(BounceError::NoBounces)
        );
    }

    #[test]
    fn no_crossing_when_the_rebound_stays_low_and_errors_on_bad_parameters() {
        let plane = TablePlane::level(0.02);
        let model = BounceModel::from_spec(&balls::TABLE_TENNIS);
        let contact = Contact {
            t: 0.0,
            pos: Vector3::new(0.0, 0.0, 0.02),
            vel: Vector3::new(0.0, 3.0, -1.0),
        };
        // Rebound 0.87 m/s up: apex ~0.87^2 / 2g ~ 3.9 cm above the plane, far below 0.25 m.
        let apex = predict_strike_crossing(&contact, &plane, &model, 0.25, 0.001, 1.0)
            .expect("valid model")
            .expect("it rebounds");
        assert!(!apex.reached);
        // Drag and the Magnus force of the spin the friction gave it keep it below the vacuum apex.
        let vacuum = 0.02 + 0.87f64.powi(2) / (2.0 * crate::units::G);
        assert!(
            apex.pos.z < vacuum && apex.pos.z > vacuum - 0.006,
            "{apex:?}"
        );
        assert!(
            apex.vel.z.abs() < 1e-2 && (apex.t - 0.087).abs() < 0.01,
            "{apex:?}"
        );
        // Not moving into the table: no rebound.
        let up = Contact {
            vel: Vector3::new(0.0, 3.0, 1.0),
            ..contact
        };
        assert_eq!(
            predict_strike_crossing(&up, &plane, &model, 0.25, 0.001, 1.0),
            Ok(None)
        );
        let bad = BounceModel {
            surface: Surface {
                restitution: f64::NAN,
                friction: 0.2,
            },
            ..model
        };
        assert!(matches!(
            predict_strike_crossing(&contact, &plane, &bad, 0.25, 0.001, 1.0),
            Err(BounceError::InvalidParameter(_))
        ));
        assert!(matches!(
            predict_strike_crossing(&contact, &plane, &model, 0.25, 0.0, 1.0),
            Err(BounceError::InvalidParameter(_))
        ));
    }
    #[test]
    fn ballistic_fit_recovers_the_aerodynamics_its_flights_were_made_with() {
        let truth = FlightAero {
            drag_k: 0.2,
            extra_acc: Vector3::new(0.0, 0.0, -1.5),
            observed_weight: 0.0,
        };
        let plane = TablePlane::level(0.03);
        let mut observed = Vec::new();
        let mut contacts = Vec::new();
        for k in 0..10 {
            let mut p = Vector3::new(-0.4 + 0.08 * k as f64, -1.4, 0.3 + 0.01 * k as f64);
            let mut v = Vector3::new(
                0.3 - 0.06 * k as f64,
                3.5 + 0.15 * k as f64,
                0.8 + 0.05 * k as f64,
            );
            // 125 Hz frames of the true flight (1 ms RK4 steps), up to its contact.
            let mut frames = Vec::new();
            let mut t = 0.0;
            let contact = loop {
                if frames.len() < 20 && ((t * 1000.0f64).round() as usize).is_multiple_of(8) {
                    frames.push(Point::new(t, p.x, p.y, p.z));
                }
                let (pn, vn) = truth.step(&p, &v, 0.001);
                if pn.z <= 0.03 {
                    let f = (p.z - 0.03) / (p.z - pn.z);
                    break p + f * (pn - p);
                }
                (p, v, t) = (pn, vn, t + 0.001);
            };
            observed.push(frames);
            contacts.push(contact);
        }
        // With the true aerodynamics the landing is predicted to within the quadratic state's bias (the
        // drag's jerk over 152 ms: about 1 cm).
        for (frames, c) in observed.iter().zip(&contacts) {
            let landing =
                ballistic_landing(frames, 20, &truth, &plane, 0.002, 1.5).expect("it lands");
            assert!(
                (landing.pos - c).norm() < 0.02,
                "{:?} vs {c:?}",
                landing.pos
            );
        }
        let obs: Vec<&[Point]> = observed.iter().map(|f| f.as_slice()).collect();
        let (fitted, cost) = fit_flight_aero(&obs, 20, &plane, |i, contact| {
            contact.map_or(1.0, |c| (c.pos - contacts[i]).norm())
        })
        .expect("ten flights");
        assert!(cost < 0.005, "mean landing error {cost} m with {fitted:?}");
        assert!((fitted.drag_k - 0.2).abs() < 0.08, "{fitted:?}");
        assert!((fitted.extra_acc.z + 1.5).abs() < 0.8, "{fitted:?}");
        assert_eq!(
            fit_flight_aero(&[], 20, &plane, |_, _| 0.0),
            Err(BounceError::NoBounces)
        );
    }
    #[test]
    fn bounce_fitted_to_crossings_recovers_the_simulated_surface() {
        let spec = balls::TABLE_TENNIS;
        let plane = TablePlane::level(0.02);
        let mut pairs = Vec::new();
        for k in 0..5 {
            let start = BallState {
                pos: Vector3::new(0.1 * k as f64, -1.4, 0.35),
                vel: Vector3::new(0.2, 3.6 + 0.2 * k as f64, 1.8 + 0.05 * k as f64),
                spin: Vector3::zeros(),
            };
            let flight = integrate_flight(&spec, &start, 0.02, 0.001, 1.0, 2);
            let truth = to_points(&flight, 0.0);
            let k_contact = (flight.contacts[0] / 0.001).floor() as usize;
            let mut pre: Vec<Point> = truth[..=k_contact].to_vec();
            let (a, b) = (pre[pre.len() - 2], pre[pre.len() - 1]);
            pre.push(Point::new(
                2.0 * b.t - a.t,
                2.0 * b.x - a.x,
                2.0 * b.y - a.y,
                2.0 * b.z - a.z,
            ));
            let contact = landing_on_plane(&pre, &plane).expect("it lands");
            let c = rising_crossing(&truth, 0.25, contact.t).expect("it rises through 0.25 m");
            pairs.push((contact, Vector3::new(c.x, c.y, c.z)));
        }
        let wrong = BounceModel {
            surface: Surface {
                restitution: 0.7,
                friction: 0.05,
            },
            ..BounceModel::from_spec(&spec)
        };
        let (fitted, cost) =
            fit_bounce_to_crossings(&pairs, &plane, &wrong, 0.25).expect("five pairs");
        assert!(
            cost < 0.003,
            "mean crossing error {cost} m with {:?}",
            fitted.surface
        );
        assert!(
            (fitted.surface.restitution - 0.87).abs() < 0.02,
            "{:?}",
            fitted.surface
        );
        assert_eq!(
            fit_bounce_to_crossings(&[], &plane, &wrong, 0.25).map(|_| ()),
            Err(BounceError::NoBounces)
        );
    }

    /// 125 Hz frames of a drag + Magnus flight from `s` (exact, no noise), `n` frames, plus the
    /// deterministic +-`noise` pattern per coordinate.
    fn spin_frames(s: &SpinState, n: usize, noise: f64) -> Vec<Point> {
        (0..n)
            .map(|k| {
                let p = s.advanced(0.008 * k as f64).pos;
                let e = |j: usize| noise * ((((k * 7 + j * 3) % 5) as f64) - 2.0) / 2.0;
                Point::new(s.t + 0.008 * k as f64, p.x + e(0), p.y + e(1), p.z + e(2))
            })
            .collect()
    }

    fn topspin_start() -> SpinState {
        SpinState {
            t: 0.0,
            pos: Vector3::new(0.2, -1.4, 0.35),
            vel: Vector3::new(-0.3, 3.5, 1.5),
            magnus: Vector3::new(-0.5, 0.0, 0.1),
            drag_k: 0.14,
        }
    }

    #[test]
    fn spin_fit_recovers_the_magnus_vector_of_a_long_flight() {
        let start = topspin_start();
        let frames = spin_frames(&start, 45, 0.0);
        let fit = fit_spin_flight(&frames, 0.14, 1e12, None, 0.002).expect("45 frames");
        let truth = start.advanced(frames[44].t);
        assert!(fit.rms < 1e-5, "{fit:?}");
        assert!((fit.state.pos - truth.pos).norm() < 1e-5, "{fit:?}");
        assert!((fit.state.vel - truth.vel).norm() < 1e-3, "{fit:?}");
        // The component perpendicular to the flight is determined; the one along it barely.
        let m = fit.state.magnus - start.magnus;
        assert!(
            m.x.abs() < 0.01 && m.z.abs() < 0.02,
            "{:?}",
            fit.state.magnus
        );
        // With the drag free it is found too.
        let free = fit_spin_flight(&frames, 0.10, 1e-2, None, 0.002).expect("45 frames");
        assert!((free.state.drag_k - 0.14).abs() < 0.005, "{free:?}");
        assert_eq!(
            fit_spin_flight(&frames[..5], 0.14, 1e12, None, 0.002).map(|_| ()),
            Err(BounceError::TooFewContacts(5))
        );
    }

    #[test]
    fn map_spin_fit_with_a_tight_prior_returns_the_prior_and_a_loose_one_follows_the_data() {
        let start = topspin_start();
        // 20 frames with a +-1 mm pattern: too few to pin the spin down alone.
        let frames = spin_frames(&start, 20, 0.001);
        let mean = Vector3::new(-0.2, 0.0, 0.3);
        let tight = SpinPrior {
            mean,
            precision: Matrix3::identity() * 1e10,
        };
        let fit = fit_spin_flight(&frames, 0.14, 1e12, Some(&tight), 0.001).expect("20 frames");
        assert!((fit.state.magnus - mean).norm() < 1e-4, "{fit:?}");
        let loose = SpinPrior {
            mean,
            precision: Matrix3::identity() * 1e-4,
        };
        let fit = fit_spin_flight(&frames, 0.14, 1e12, Some(&loose), 0.001).expect("20 frames");
        assert!(
            (fit.state.magnus.x - start.magnus.x).abs() < 0.15,
            "{fit:?}"
        );
        // The prior's rotation: a mean along +x seen in axes turned 90 degrees about z.
        let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        let p = SpinPrior {
            mean: Vector3::x(),
            precision: Matrix3::from_diagonal(&Vector3::new(1.0, 4.0, 9.0)),
        }
        .rotated(&rot);
        assert!((p.mean - Vector3::y()).norm() < 1e-12, "{p:?}");
        assert!(
            (p.precision[(0, 0)] - 4.0).abs() < 1e-12 && (p.precision[(1, 1)] - 1.0).abs() < 1e-12
        );
    }

    #[test]
    fn spin_prior_from_samples_has_their_mean_and_covariance() {
        let samples = [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(-1.0, 0.0, 0.0),
            Vector3::new(0.0, 2.0, 0.0),
            Vector3::new(0.0, -2.0, 0.0),
            Vector3::new(0.0, 0.0, 3.0),
            Vector3::new(0.0, 0.0, -3.0),
        ];
        let p = SpinPrior::from_samples(&samples, 0.0, 1.0).expect("six samples");
        assert!(p.mean.norm() < 1e-12);
        // Covariance diag(2, 8, 18) / 5 (n - 1 = 5): precision its inverse.
        let cov = p.precision.try_inverse().expect("invertible");
        for (k, v) in [0.4, 1.6, 3.6].iter().enumerate() {
            assert!((cov[(k, k)] - v).abs() < 1e-6, "{cov}");
        }
        assert!(matches!(
            SpinPrior::from_samples(&samples[..3], 0.0, 1.0),
            Err(BounceError::TooFewContacts(3))
        ));
    }

    #[test]
    fn ridge_recovers_a_known_linear_map_and_shrinks_with_lambda() {
        // y = [1 + 2 x0 - x1, -3 + 0.5 x2] on a deterministic design.
        let x: Vec<Vec<f64>> = (0..40)
            .map(|i| {
                let f = i as f64;
                vec![(f * 0.37).sin(), (f * 0.91).cos() * 2.0, f / 10.0]
            })
            .collect();
        let y: Vec<Vec<f64>> = x
            .iter()
            .map(|r| vec![1.0 + 2.0 * r[0] - r[1], -3.0 + 0.5 * r[2]])
            .collect();
        let m = Ridge::fit(&x, &y, 0.0).expect("40 rows");
        for (r, t) in x.iter().zip(&y) {
            let p = m.predict(r);
            assert!(
                (p[0] - t[0]).abs() < 1e-8 && (p[1] - t[1]).abs() < 1e-8,
                "{p:?} vs {t:?}"
            );
        }
        // A huge lambda leaves only the intercept: the targets' means.
        let flat = Ridge::fit(&x, &y, 1e12).expect("40 rows");
        let mean0 = y.iter().map(|r| r[0]).sum::<f64>() / 40.0;
        assert!((flat.predict(&x[3])[0] - mean0).abs() < 1e-6);
        assert!(matches!(
            Ridge::fit(&x[..1], &y[..1], 1.0),
            Err(BounceError::TooFewContacts(1))
        ));
    }

    #[test]
    fn kernel_ridge_fits_a_nonlinear_map_that_linear_ridge_cannot() {
        // y = sin(2 x0) + x1^2 on a deterministic 2-D design; checked on rows it did not see.
        let row = |i: usize| {
            let f = i as f64;
            vec![
                (f * 0.618).fract() * 3.0 - 1.5,
                (f * 0.414).fract() * 3.0 - 1.5,
            ]
        };
        let truth = |r: &[f64]| (2.0 * r[0]).sin() + r[1] * r[1];
        let x: Vec<Vec<f64>> = (0..120).map(row).collect();
        let y: Vec<Vec<f64>> = x.iter().map(|r| vec![truth(r)]).collect();
        let test: Vec<Vec<f64>> = (1000..1060).map(row).collect();
        let rmse = |p: &dyn Fn(&[f64]) -> f64| {
            (test.iter().map(|r| (p(r) - truth(r)).powi(2)).sum::<f64>() / test.len() as f64).sqrt()
        };
        let krr = KernelRidge::fit(&x, &y, 0.5, 0.0, 1e-3).expect("120 rows");
        let lin = Ridge::fit(&x, &y, 1e-3).expect("120 rows");
        let (e_krr, e_lin) = (rmse(&|r| krr.predict(r)[0]), rmse(&|r| lin.predict(r)[0]));
        assert!(e_krr < 0.05, "kernel ridge rmse {e_krr}");
        assert!(e_lin > 0.4, "linear ridge rmse {e_lin}");
        // A huge lambda leaves the targets' mean; a linear kernel alone recovers a linear map.
        let flat = KernelRidge::fit(&x, &y, 0.5, 0.0, 1e9).expect("120 rows");
        let mean = y.iter().map(|r| r[0]).sum::<f64>() / 120.0;
        assert!((flat.predict(&test[0])[0] - mean).abs() < 1e-6);
        let ly: Vec<Vec<f64>> = x.iter().map(|r| vec![1.0 + 2.0 * r[0] - r[1]]).collect();
        let linear = KernelRidge::fit(&x, &ly, 1.0, 1e6, 1e-6).expect("120 rows");
        for r in &test {
            let p = linear.predict(r)[0];
            assert!((p - (1.0 + 2.0 * r[0] - r[1])).abs() < 1e-3, "{p} at {r:?}");
        }
        // Ten rows with gross errors: the Huber fit stays near the truth, the plain one does not.
        let bad: Vec<Vec<f64>> = y
            .iter()
            .enumerate()
            .map(|(i, r)| vec![r[0] + if i % 12 == 0 { 5.0 } else { 0.0 }])
            .collect();
        let plain = KernelRidge::fit(&x, &bad, 0.5, 0.0, 0.1).expect("120 rows");
        let robust = KernelRidge::fit_robust(&x, &bad, (0.5, 0.0, 0.1), 1.5, 5).expect("120 rows");
        let (e_plain, e_robust) = (
            rmse(&|r| plain.predict(r)[0]),
            rmse(&|r| robust.predict(r)[0]),
        );
        assert!(
            e_robust < 0.5 * e_plain,
            "robust {e_robust} vs plain {e_plain}"
        );
        assert!(matches!(
            KernelRidge::fit(&x, &y, 0.0, 0.0, 1.0),
            Err(BounceError::InvalidParameter(_))
        ));
        assert!(matches!(
            KernelRidge::fit(&x[..1], &y[..1], 1.0, 0.0, 1.0),
            Err(BounceError::TooFewContacts(1))
        ));
    }

    #[test]
    fn a_linear_bounce_map_learned_on_simulated_bounces_predicts_new_ones() {
        // Garwin bounces of the catalogue ball (zero spin in) on a level table, learned as a linear
        // map from the velocity in to the velocity out, then checked on bounces it did not see.
        let model = BounceModel::from_spec(&balls::TABLE_TENNIS);
        let plane = TablePlane::level(0.02);
        let bounce_of = |v: Vector3<f64>| {
            let s = BallState {
                pos: Vector3::new(0.0, 0.5, 0.02),
                vel: v,
                spin: Vector3::zeros(),
            };
            bounce_on_plane(&s, &plane, &model).vel
        };
        let vin = |f: f64| {
            // All sliding bounces (the friction impulse never reaches rolling): one regime.
            Vector3::new(
                0.1 * (f * 0.7).sin(),
                3.2 + 0.2 * (f * 1.3).cos(),
                -1.9 - 0.1 * (f * 0.4).sin(),
            )
        };
        let x: Vec<Vec<f64>> = (0..30)
            .map(|k| vin(k as f64).iter().copied().collect())
            .collect();
        let y: Vec<Vec<f64>> = (0..30)
            .map(|k| bounce_of(vin(k as f64)).iter().copied().collect())
            .collect();
        let map = Ridge::fit(&x, &y, 1e-6).expect("30 bounces");
        // New bounces between the training ones.
        for k in 0..29 {
            let v = vin(k as f64 + 0.5);
            let p = map.predict(&[v.x, v.y, v.z]);
            let want = bounce_of(v);
            let err = (Vector3::new(p[0], p[1], p[2]) - want).norm();
            // Garwin's sliding bounce is nearly, not exactly, linear in v (the friction impulse
            // follows the tangential direction): within 1 cm/s here.
            assert!(err < 0.01, "{p:?} vs {want:?}");
        }
    }

    #[test]
    fn steady_clock_removes_timestamp_jitter_and_keeps_dropped_frames() {
        // A 8.0 ms clock from t = 5 s with frame 1 dropped and +-1 ms jitter.
        let ks = [0usize, 2, 3, 4, 5, 6, 7, 8, 9, 10];
        let jitter = [
            0.0, 0.001, -0.001, 0.0005, -0.0005, 0.001, -0.001, 0.0, 0.0005, -0.0005,
        ];
        let pts: Vec<Point> = ks
            .iter()
            .zip(jitter)
            .map(|(&k, j)| Point::new(5.0 + 0.008 * k as f64 + j, k as f64, 0.0, 0.0))
            .collect();
        let out = steady_clock(&pts, 0.008);
        for (o, &k) in out.iter().zip(&ks) {
            assert!((o.t - (5.0 + 0.008 * k as f64)).abs() < 4e-4, "{o:?}");
            assert_eq!(o.x, k as f64);
        }
        // Positions are kept; too few frames are returned as they are.
        assert_eq!(steady_clock(&pts[..2], 0.008), pts[..2].to_vec());
    }
}
