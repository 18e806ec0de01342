//! `balltraj replay --intercept PLANE`: how accurately the server's intercept of a plane
//! (`Prediction.intercepts`) says where and when each recorded ball crosses it, at fixed times
//! before the recorded crossing, and how honest its stated spread is.
//!
//! The truth of a recording is where its recorded points first cross the plane the way the plane
//! asks (linear between frames; before or after the recorded first bounce as its phase says). At
//! each remaining time R the prediction scored is the one answered at the last point at least R
//! before that crossing, as the landing metric does (`accuracy::query_index`). Points after the
//! recorded first bounce are asked too (the server predicts the flight after a bounce it has seen
//! from the points after it alone, `Prediction.segment_points`); the rows count them apart.
use balltraj_predictor::Point;
use balltraj_predictor::intercept::{InterceptPlane, InterceptUncertainty, Phase, plane_axes};
use balltraj_proto::v1;
use nalgebra::Vector3;

use balltraj_predictor::model::ELLIPSE_LEVELS;

use crate::accuracy::{self, CoverageSample, EllipseTables, percentile};

/// The plane of a wire `InterceptPlane`, or why it is none (the server refuses the same).
pub fn plane_from_wire(p: &v1::InterceptPlane) -> Result<InterceptPlane, String> {
    let v = |v: &Option<v1::Vector3>, what: &str| {
        v.map(|v| Vector3::new(v.x, v.y, v.z))
            .ok_or_else(|| format!("the plane has no {what}"))
    };
    let phase = match v1::InterceptPhase::try_from(p.phase) {
        Ok(v1::InterceptPhase::Any) => Phase::Any,
        Ok(v1::InterceptPhase::BeforeBounce) => Phase::BeforeBounce,
        Ok(v1::InterceptPhase::AfterBounce) => Phase::AfterBounce,
        Err(_) => return Err(format!("unknown phase {}", p.phase)),
    };
    InterceptPlane::new(
        v(&p.point, "point")?,
        v(&p.normal, "normal")?,
        p.either_way,
        phase,
    )
    .map_err(|e| e.to_string())
}

/// A wire plane as `--intercept` writes it: `X,Y,Z,NX,NY,NZ[,before|after][,either]`.
pub fn label(p: &v1::InterceptPlane) -> String {
    let (q, n) = (p.point.unwrap_or_default(), p.normal.unwrap_or_default());
    let phase = match v1::InterceptPhase::try_from(p.phase) {
        Ok(v1::InterceptPhase::BeforeBounce) => ",before",
        Ok(v1::InterceptPhase::AfterBounce) => ",after",
        _ => "",
    };
    format!(
        "{},{},{},{},{},{}{phase}{}",
        q.x,
        q.y,
        q.z,
        n.x,
        n.y,
        n.z,
        if p.either_way { ",either" } else { "" }
    )
}

/// Where the recorded ball crosses `plane`: the first crossing of `points` that counts (along the
/// normal, or either way), in the plane's phase relative to the recorded first bounce on a surface
/// at `surface_z` (a recording without one has no "after"). Linear between the frames either side.
pub fn recorded_crossing(
    points: &[Point],
    surface_z: f64,
    plane: &InterceptPlane,
) -> Option<Point> {
    let bounce_t = accuracy::first_bounce(points, surface_z).map(|b| points[b.bounce_index].t);
    let side = |p: &Point| {
        plane
            .normal
            .dot(&(Vector3::new(p.x, p.y, p.z) - plane.point))
    };
    points.windows(2).find_map(|w| {
        let (a, b) = (&w[0], &w[1]);
        let (sa, sb) = (side(a), side(b));
        let counts = (sa < 0.0 && sb >= 0.0) || (plane.either_way && sa > 0.0 && sb <= 0.0);
        if !counts || b.t <= a.t {
            return None;
        }
        let f = sa / (sa - sb);
        let c = Point::new(
            a.t + f * (b.t - a.t),
            a.x + f * (b.x - a.x),
            a.y + f * (b.y - a.y),
            a.z + f * (b.z - a.z),
        );
        let in_phase = match (plane.phase, bounce_t) {
            (Phase::Any, _) => true,
            (Phase::BeforeBounce, Some(tb)) => c.t < tb,
            (Phase::BeforeBounce, None) => true,
            (Phase::AfterBounce, Some(tb)) => c.t > tb,
            (Phase::AfterBounce, None) => false,
        };
        in_phase.then_some(c)
    })
}

/// The index of the last point at least `remaining_s` before the crossing at `t_cross`, if any
/// point is that early.
pub fn query_index(points: &[Point], t_cross: f64, remaining_s: f64) -> Option<usize> {
    let cutoff = t_cross - remaining_s + 1e-9;
    points.partition_point(|p| p.t <= cutoff).checked_sub(1)
}

/// The coverage sample of an intercept's stated spread against the truth, in the plane's own axes.
/// The recorded crossing carries the recording's noise, `truth_noise_m` per coordinate. Its part
/// along the normal moves the recorded crossing along the flight, so the truth's covariance is that
/// noise projected along the ball's `velocity` at the crossing onto the plane, `s^2 G G^T` with
/// `G = I - v n^T / (n . v)` (as the landing's score does: a shallow crossing turns 2 mm of height
/// noise into more along the flight); without a velocity, or crossing the plane at a graze, the
/// noise in the plane alone.
pub fn coverage_sample(
    u: &InterceptUncertainty,
    error: &Vector3<f64>,
    normal: &Vector3<f64>,
    velocity: Option<&Vector3<f64>>,
    truth_noise_m: f64,
) -> CoverageSample {
    let (a, b) = plane_axes(normal);
    let m = u.matrix();
    let s2 = truth_noise_m * truth_noise_m;
    let noise = nalgebra::Matrix3::identity() * s2;
    let t = velocity
        .and_then(|v| {
            balltraj_predictor::intercept::spread_on_plane(&noise, v, &normal.normalize())
        })
        .map_or(noise, |(c, _)| c);
    CoverageSample {
        error: [a.dot(error), b.dot(error)],
        stated: [a.dot(&(m * a)), a.dot(&(m * b)), b.dot(&(m * b))],
        truth: [a.dot(&(t * a)), a.dot(&(t * b)), b.dot(&(t * b))],
        time: None,
    }
}

/// One remaining time's score of one plane (`--json`'s `intercepts[k].rows`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct InterceptRow {
    pub remaining_ms: u32,
    /// Predictions whose intercept was scored.
    pub n: usize,
    /// 3D distance of the predicted crossing from the recorded one, metres.
    pub median_m: Option<f64>,
    pub p90_m: Option<f64>,
    /// |predicted - recorded| crossing time, milliseconds.
    pub time_median_ms: Option<f64>,
    pub time_p90_ms: Option<f64>,
    /// Asked, but the prediction did not cross the plane (or the point was refused, warming up).
    pub missing: usize,
    /// Not asked: the recording has no point that early.
    pub too_short: usize,
    /// Of the asked (`n + missing`), those whose point is at or after the recorded first bounce.
    pub after_bounce: usize,
    /// Of the scored (`n`), those answered with the flight the prediction before the bounce
    /// carried through it (`Prediction.carried_through_bounce`), not a fit of the points after it.
    #[serde(default)]
    pub carried: usize,
    /// Scored intercepts that stated a spread, and the fractions of their true crossings inside the
    /// stated 50 % and 90 % ellipses in the plane (with the truth's noise).
    pub uncertainty_n: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_50: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_90: Option<f64>,
    /// The fractions inside the model's own ellipses at the levels 50, 75, 90, 95 and 99 %
    /// (`ModelInfo.ellipse_levels`), where the model's tables are known: an answer of a fit before
    /// the bounce takes the table before it, one of a fit after it the table after it, and the
    /// flight carried through the bounce the carried flight's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_model: Option<[f64; ELLIPSE_LEVELS.len()]>,
    /// The stated crossing time's spread (`InterceptUncertainty.time_std_s`): the fractions of the
    /// scored intercepts whose time error lies within the central 50 % and 90 % of a Gaussian of
    /// that std (0.674 and 1.645 std), the recorded crossing's own time noise (the truth's noise
    /// along the normal over the speed through the plane) added.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_within_50: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_within_90: Option<f64>,
    /// The fractions within the model's own time intervals at the levels 50, 75, 90, 95 and 99 %
    /// (`ModelInfo.ellipse_levels`' `time_half_width`), where the model's tables are known: an
    /// answer of a fit before the bounce takes the table before it, one of a fit after it the
    /// table after it, the carried flight a Gaussian's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_within_model: Option<[f64; ELLIPSE_LEVELS.len()]>,
}

/// The half-widths, in standard deviations, of a Gaussian's central 50 % and 90 %.
pub const GAUSSIAN_HALF_WIDTH_50: f64 = 0.674_489_750_196_081_7;
pub const GAUSSIAN_HALF_WIDTH_90: f64 = 1.644_853_626_951_472_2;

/// The fraction of `z` (time errors over their std) within `half_width`; `None` for none.
pub(crate) fn share_within(z: &[f64], half_width: f64) -> Option<f64> {
    (!z.is_empty())
        .then(|| z.iter().filter(|z| z.abs() <= half_width).count() as f64 / z.len() as f64)
}

/// Per level, the fraction of `z` (time errors over their std) within each one's own half width
/// at that level (`limits`, one per `z`).
fn time_within_levels(
    z: &[f64],
    limits: &[[f64; ELLIPSE_LEVELS.len()]],
) -> [f64; ELLIPSE_LEVELS.len()] {
    std::array::from_fn(|i| {
        z.iter()
            .zip(limits)
            .filter(|(z, l)| z.abs() <= l[i])
            .count() as f64
            / z.len().max(1) as f64
    })
}

/// One plane's score (`--json`'s `intercepts`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct InterceptAccuracy {
    /// The plane as `--intercept` wrote it.
    pub plane: String,
    /// Recordings whose recorded ball crosses the plane (the others are not scored).
    pub crossed: usize,
    pub rows: Vec<InterceptRow>,
}

#[derive(Debug, Clone, Default)]
struct Bucket {
    errors: Vec<f64>,
    time_errors: Vec<f64>,
    missing: usize,
    too_short: usize,
    after_bounce: usize,
    carried: usize,
    coverage: Vec<CoverageSample>,
    /// Per coverage sample, the squared Mahalanobis distances of its ellipses at the levels.
    limits: Vec<[f64; ELLIPSE_LEVELS.len()]>,
    /// Per scored intercept with a stated time spread: its time error over that spread, and the
    /// half widths of its intervals at the levels.
    time_z: Vec<f64>,
    time_limits: Vec<[f64; ELLIPSE_LEVELS.len()]>,
}

/// Accumulates one plane's score over recordings.
#[derive(Debug, Clone)]
pub struct InterceptScore {
    plane: InterceptPlane,
    label: String,
    remaining_ms: Vec<u32>,
    buckets: Vec<Bucket>,
    crossed: usize,
    truth_noise_m: f64,
    ellipses: Option<EllipseTables>,
}

impl InterceptScore {
    /// The same, scoring the model's own ellipses too ([`InterceptRow::within_model`]).
    pub fn with_ellipses(mut self, ellipses: Option<EllipseTables>) -> Self {
        self.ellipses = ellipses;
        self
    }

    pub fn new(
        plane: InterceptPlane,
        label: String,
        remaining_ms: &[u32],
        truth_noise_m: f64,
    ) -> Self {
        Self {
            plane,
            label,
            remaining_ms: remaining_ms.to_vec(),
            buckets: vec![Bucket::default(); remaining_ms.len()],
            crossed: 0,
            truth_noise_m,
            ellipses: None,
        }
    }

    /// The point indices of `points` whose answers this plane scores (none when the recorded ball
    /// does not cross it).
    pub fn asked(&self, points: &[Point], surface_z: f64) -> Vec<usize> {
        let Some(truth) = recorded_crossing(points, surface_z, &self.plane) else {
            return Vec::new();
        };
        self.remaining_ms
            .iter()
            .filter_map(|&r| query_index(points, truth.t, f64::from(r) * 1e-3))
            .collect()
    }

    /// Scores one recording: `answer(i)` is the intercept of this plane answered at point `i`
    /// (`None`: not crossed, refused or not answered), `carried(i)` whether that answer was the
    /// flight carried through the bounce.
    pub fn add<'a>(
        &mut self,
        points: &[Point],
        surface_z: f64,
        answer: impl Fn(usize) -> Option<&'a v1::Intercept>,
        carried: impl Fn(usize) -> bool,
    ) {
        let Some(truth) = recorded_crossing(points, surface_z, &self.plane) else {
            return;
        };
        self.crossed += 1;
        let bounce = accuracy::first_bounce(points, surface_z).map(|b| b.bounce_index);
        for (k, &r) in self.remaining_ms.iter().enumerate() {
            let bucket = &mut self.buckets[k];
            let Some(i) = query_index(points, truth.t, f64::from(r) * 1e-3) else {
                bucket.too_short += 1;
                continue;
            };
            bucket.after_bounce += usize::from(bounce.is_some_and(|b| i >= b));
            let Some((hit, intercept)) = answer(i).and_then(|a| a.point.map(|p| (p, a))) else {
                bucket.missing += 1;
                continue;
            };
            let error = Vector3::new(truth.x - hit.x, truth.y - hit.y, truth.z - hit.z);
            bucket.errors.push(error.norm());
            bucket.carried += usize::from(carried(i));
            bucket.time_errors.push((truth.t - hit.t).abs());
            if let Some(u) = &intercept.uncertainty
                && let Ok(cov) = <[f64; 6]>::try_from(u.cov.as_slice())
            {
                let stated = InterceptUncertainty {
                    cov,
                    time_std: u.time_std_s,
                };
                let velocity = intercept
                    .velocity
                    .as_ref()
                    .map(|v| Vector3::new(v.x, v.y, v.z));
                // The recorded crossing's time carries the truth's noise along the normal over
                // the speed through the plane.
                let truth_time_var = velocity
                    .map(|v| v.dot(&self.plane.normal.normalize()).abs())
                    .filter(|s| *s > 1e-9)
                    .map_or(0.0, |s| (self.truth_noise_m / s).powi(2));
                let time_std = (u.time_std_s.powi(2) + truth_time_var).sqrt();
                // Which fit's spread answered: one after the recorded bounce (not carried), one
                // before it of the flight before the bounce, or the carried flight after it.
                let fit_after = bounce.is_some_and(|b| i >= b) && !carried(i);
                if time_std > 0.0 && time_std.is_finite() {
                    bucket.time_z.push((truth.t - hit.t) / time_std);
                    bucket.time_limits.push(match self.ellipses {
                        Some(e) if fit_after => e.time_after,
                        Some(e) if !intercept.after_bounce => e.time_before,
                        _ => balltraj_predictor::model::gaussian_time_half_widths(),
                    });
                }
                bucket.coverage.push(coverage_sample(
                    &stated,
                    &error,
                    &self.plane.normal,
                    velocity.as_ref(),
                    self.truth_noise_m,
                ));
                let limits = match self.ellipses {
                    Some(e) if fit_after => e.after,
                    Some(e) if !intercept.after_bounce => e.before,
                    Some(e) => e.carried,
                    None => accuracy::gaussian_limits(),
                };
                bucket.limits.push(limits);
            }
        }
    }

    pub fn report(&self) -> InterceptAccuracy {
        InterceptAccuracy {
            plane: self.label.clone(),
            crossed: self.crossed,
            rows: self
                .remaining_ms
                .iter()
                .zip(&self.buckets)
                .map(|(&remaining_ms, b)| InterceptRow {
                    remaining_ms,
                    n: b.errors.len(),
                    median_m: percentile(&b.errors, 0.5),
                    p90_m: percentile(&b.errors, 0.9),
                    time_median_ms: percentile(&b.time_errors, 0.5).map(|s| s * 1e3),
                    time_p90_ms: percentile(&b.time_errors, 0.9).map(|s| s * 1e3),
                    missing: b.missing,
                    too_short: b.too_short,
                    after_bounce: b.after_bounce,
                    carried: b.carried,
                    uncertainty_n: b.coverage.len(),
                    within_50: accuracy::coverage_at(&b.coverage, 1.0, 0.5),
                    within_90: accuracy::coverage_at(&b.coverage, 1.0, 0.9),
                    within_model: self
                        .ellipses
                        .and_then(|_| accuracy::within_levels(&b.coverage, |i| b.limits[i])),
                    time_within_50: share_within(&b.time_z, GAUSSIAN_HALF_WIDTH_50),
                    time_within_90: share_within(&b.time_z, GAUSSIAN_HALF_WIDTH_90),
                    time_within_model: self
                        .ellipses
                        .filter(|_| !b.time_z.is_empty())
                        .map(|_| time_within_levels(&b.time_z, &b.time_limits)),
                })
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// x = 4 t, z = 0.5 + 2 t - 4.9 t^2 until it comes down to z = 0.02, a bounce, and up again.
    fn recording() -> Vec<Point> {
        let mut pts = Vec::new();
        let mut t = 0.0;
        while 0.5 + 2.0 * t - 4.9 * t * t > 0.02 {
            pts.push(Point::new(t, 4.0 * t, 0.0, 0.5 + 2.0 * t - 4.9 * t * t));
            t += 0.005;
        }
        let (t0, x0) = (t, 4.0 * t);
        for k in 0..60 {
            let s = f64::from(k) * 0.005;
            pts.push(Point::new(
                t0 + s,
                x0 + 3.0 * s,
                0.0,
                0.02 + 2.5 * s - 4.9 * s * s,
            ));
        }
        pts
    }

    fn plane(p: [f64; 3], n: [f64; 3], phase: Phase) -> InterceptPlane {
        InterceptPlane::new(p.into(), n.into(), false, phase).unwrap()
    }

    #[test]
    fn the_recorded_crossing_keeps_to_its_phase() {
        let pts = recording();
        let rise = plane([0.0, 0.0, 0.25], [0.0, 0.0, 1.0], Phase::AfterBounce);
        let c = recorded_crossing(&pts, 0.02, &rise).expect("the rise after the bounce");
        assert!((c.z - 0.25).abs() < 1e-12);
        let bounce = accuracy::first_bounce(&pts, 0.02).unwrap();
        assert!(c.t > pts[bounce.bounce_index].t);
        // Before the bounce the ball only falls through 0.25 m: no rise then...
        let early = plane([0.0, 0.0, 0.25], [0.0, 0.0, 1.0], Phase::BeforeBounce);
        assert!(recorded_crossing(&pts, 0.02, &early).is_none());
        // ...and the fall is before it.
        let fall = plane([0.0, 0.0, 0.25], [0.0, 0.0, -1.0], Phase::Any);
        let f = recorded_crossing(&pts, 0.02, &fall).unwrap();
        assert!(f.t < pts[bounce.bounce_index].t);
        // A strike plane at x = 1 m: t = 0.25 s.
        let strike = plane([1.0, 0.0, 0.0], [1.0, 0.0, 0.0], Phase::Any);
        let s = recorded_crossing(&pts, 0.02, &strike).unwrap();
        assert!((s.t - 0.25).abs() < 1e-9, "{s:?}");
    }

    #[test]
    fn remaining_times_are_asked_at_the_last_point_that_early() {
        let pts = recording();
        let bounce = accuracy::first_bounce(&pts, 0.02).unwrap().bounce_index;
        let rise = plane([0.0, 0.0, 0.25], [0.0, 0.0, 1.0], Phase::AfterBounce);
        let c = recorded_crossing(&pts, 0.02, &rise).unwrap();
        // Long before: a point before the bounce.
        let i = query_index(&pts, c.t, 0.3).unwrap();
        assert!(pts[i].t <= c.t - 0.3 + 1e-9 && pts[i + 1].t > c.t - 0.3);
        assert!(i < bounce);
        // Shortly before: a point after the bounce.
        assert!(query_index(&pts, c.t, 0.01).unwrap() >= bounce);
        // Earlier than the recording.
        assert_eq!(query_index(&pts, c.t, 10.0), None);
    }

    /// The recorded crossing's noise: a ball crossing a level plane at 45 degrees carries the
    /// height noise along its flight (twice the variance there), one crossing it square on does not;
    /// without a velocity the noise stays in the plane.
    #[test]
    fn the_truths_noise_is_carried_along_the_flight_onto_the_plane() {
        let u = InterceptUncertainty {
            cov: [1e-6, 0.0, 0.0, 1e-6, 0.0, 0.0],
            time_std: 0.0,
        };
        let up = Vector3::z();
        let error = Vector3::new(0.001, 0.0, 0.0);
        let s = 0.002;
        let variances = |v: Option<&Vector3<f64>>| {
            let c = coverage_sample(&u, &error, &up, v, s);
            let mut d = [c.truth[0], c.truth[2]];
            d.sort_by(f64::total_cmp);
            d
        };
        let oblique = variances(Some(&Vector3::new(3.0, 0.0, -3.0)));
        assert!((oblique[0] - s * s).abs() < 1e-15, "{oblique:?}");
        assert!((oblique[1] - 2.0 * s * s).abs() < 1e-15, "{oblique:?}");
        let square = variances(Some(&Vector3::new(0.0, 0.0, -5.0)));
        assert!(
            square.iter().all(|v| (v - s * s).abs() < 1e-15),
            "{square:?}"
        );
        assert_eq!(variances(None), square);
    }

    #[test]
    fn a_score_counts_hits_misses_and_coverage() {
        let pts = recording();
        let strike = plane([1.0, 0.0, 0.0], [1.0, 0.0, 0.0], Phase::Any);
        let truth = recorded_crossing(&pts, 0.02, &strike).unwrap();
        let mut score = InterceptScore::new(strike, "x=1".into(), &[200, 100, 50, 1000], 0.0);
        let asked = score.asked(&pts, 0.02);
        assert_eq!(asked.len(), 3, "{asked:?}");
        // Every answer 3 mm off along y, stating 2 mm (1.5 std: inside 90 %, outside 50 %), but the
        // one 50 ms ahead, which does not cross.
        let hit = v1::Intercept {
            point: Some(v1::Point {
                t: truth.t + 0.002,
                x: truth.x,
                y: truth.y + 0.003,
                z: truth.z,
            }),
            uncertainty: Some(v1::InterceptUncertainty {
                cov: vec![0.0, 0.0, 0.0, 4e-6, 0.0, 4e-6],
                time_std_s: 1e-3,
            }),
            ..Default::default()
        };
        let none = v1::Intercept::default();
        let at50 = asked[2];
        let at100 = asked[1];
        score.add(
            &pts,
            0.02,
            |i| Some(if i == at50 { &none } else { &hit }),
            |i| i == at100 || i == at50,
        );
        let r = score.report();
        // Counted among the scored only.
        assert_eq!(
            r.rows.iter().map(|row| row.carried).collect::<Vec<_>>()[..3],
            [0, 1, 0]
        );
        assert_eq!(r.crossed, 1);
        let rows = &r.rows;
        assert_eq!((rows[0].n, rows[1].n, rows[2].n), (1, 1, 0));
        assert_eq!((rows[2].missing, rows[3].too_short), (1, 1));
        assert!((rows[0].median_m.unwrap() - 0.003).abs() < 1e-12);
        assert!((rows[0].time_median_ms.unwrap() - 2.0).abs() < 1e-9);
        assert_eq!(rows[0].uncertainty_n, 1);
        assert_eq!(rows[0].within_90, Some(1.0));
        assert_eq!(rows[0].within_50, Some(0.0));
        // 2 ms late against a stated 1 ms: outside both (2 std), and none where nothing crossed.
        assert_eq!(
            (rows[0].time_within_50, rows[0].time_within_90),
            (Some(0.0), Some(0.0))
        );
        assert_eq!(rows[2].time_within_90, None);
    }

    /// The time error's share within the central 50 % and 90 % of the stated time spread, the
    /// recorded crossing's own time noise (2 mm along the normal at 2 m/s: 1 ms) added.
    #[test]
    fn the_stated_time_spread_is_scored_with_the_truths_own() {
        let pts = recording();
        let strike = plane([1.0, 0.0, 0.0], [1.0, 0.0, 0.0], Phase::Any);
        let truth = recorded_crossing(&pts, 0.02, &strike).unwrap();
        let answer = |late_s: f64, speed: f64| v1::Intercept {
            point: Some(v1::Point {
                t: truth.t - late_s,
                x: truth.x,
                y: truth.y,
                z: truth.z,
            }),
            velocity: Some(v1::Vector3 {
                x: speed,
                y: 0.0,
                z: 0.0,
            }),
            uncertainty: Some(v1::InterceptUncertainty {
                cov: vec![0.0, 0.0, 0.0, 1e-6, 0.0, 1e-6],
                time_std_s: 1e-3,
            }),
            ..Default::default()
        };
        let share = |late_s: f64, speed: f64, noise: f64| {
            let mut score = InterceptScore::new(strike, "x=1".into(), &[100], noise);
            let a = answer(late_s, speed);
            score.add(&pts, 0.02, |_| Some(&a), |_| false);
            let r = &score.report().rows[0];
            (r.time_within_50, r.time_within_90)
        };
        // 1.2 ms off: inside 90 % (1.2 std) but not 50 %; with 1 ms of the truth's own, 0.85 std.
        assert_eq!(share(1.2e-3, 2.0, 0.0), (Some(0.0), Some(1.0)));
        assert_eq!(share(1.2e-3, 2.0, 0.002), (Some(0.0), Some(1.0)));
        assert_eq!(share(0.9e-3, 2.0, 0.002), (Some(1.0), Some(1.0)));
        assert_eq!(share(0.9e-3, 2.0, 0.0), (Some(0.0), Some(1.0)));
        assert_eq!(share(2.0e-3, 2.0, 0.0), (Some(0.0), Some(0.0)));
    }

    /// The model's ellipses are scored with the table of the fit that answered: before the bounce
    /// the table before it, a fit of the points after the bounce the table after it, and an answer
    /// after the bounce from the flight before it (or carried through it) the carried one's.
    #[test]
    fn the_models_ellipses_are_those_of_the_fit_that_answered() {
        let pts = recording();
        let bounce = accuracy::first_bounce(&pts, 0.02).unwrap().bounce_index;
        let tables = EllipseTables {
            before: [3.0, 4.0, 5.0, 6.0, 7.0],
            after: [1.0, 2.0, 2.2, 2.24, 2.3],
            carried: [2.0, 2.1, 2.2, 2.3, 2.4],
            time_before: [1.6, 1.7, 1.8, 1.9, 2.0],
            time_after: [0.5, 0.6, 0.7, 0.8, 0.9],
        };
        // 3 mm off along a 2 mm std: squared distance 2.25; 1.5 ms early with a 1 ms std.
        let answer = |truth: Point, after_bounce: bool| v1::Intercept {
            point: Some(v1::Point {
                t: truth.t - 1.5e-3,
                x: truth.x,
                y: truth.y + 0.003,
                z: truth.z,
            }),
            uncertainty: Some(v1::InterceptUncertainty {
                cov: vec![4e-6, 0.0, 0.0, 4e-6, 0.0, 4e-6],
                time_std_s: 1e-3,
            }),
            after_bounce,
            ..Default::default()
        };
        let rise = plane([0.0, 0.0, 0.25], [0.0, 0.0, 1.0], Phase::AfterBounce);
        let truth = recorded_crossing(&pts, 0.02, &rise).unwrap();
        let hit = answer(truth, true);
        let within = |carried: bool| {
            let mut score = InterceptScore::new(rise, "rise".into(), &[200, 10], 0.0)
                .with_ellipses(Some(tables));
            let asked = score.asked(&pts, 0.02);
            assert!(asked[0] < bounce && asked[1] >= bounce, "{asked:?}");
            score.add(&pts, 0.02, |_| Some(&hit), |i| carried && i >= bounce);
            score
                .report()
                .rows
                .iter()
                .map(|r| {
                    (
                        r.within_model.expect("scored"),
                        r.time_within_model.expect("scored"),
                    )
                })
                .unzip::<_, _, Vec<_>, Vec<_>>()
        };
        let carried = [0.0, 0.0, 0.0, 1.0, 1.0];
        // The time: the carried flight's a Gaussian's (1.5 std inside its 90 %, not its 75 %).
        let gaussian_t = [0.0, 0.0, 1.0, 1.0, 1.0];
        assert_eq!(
            within(false),
            (
                vec![carried, [0.0, 0.0, 0.0, 0.0, 1.0]],
                vec![gaussian_t, [0.0; 5]]
            )
        );
        assert_eq!(
            within(true),
            (vec![carried, carried], vec![gaussian_t, gaussian_t])
        );
        // Before the bounce, the table before it; without tables, nothing.
        let strike = plane([1.0, 0.0, 0.0], [1.0, 0.0, 0.0], Phase::Any);
        let before = answer(recorded_crossing(&pts, 0.02, &strike).unwrap(), false);
        let mut score =
            InterceptScore::new(strike, "x=1".into(), &[100], 0.0).with_ellipses(Some(tables));
        score.add(&pts, 0.02, |_| Some(&before), |_| false);
        assert_eq!(score.report().rows[0].within_model, Some([1.0; 5]));
        assert_eq!(score.report().rows[0].time_within_model, Some([1.0; 5]));
        let mut plain = InterceptScore::new(strike, "x=1".into(), &[100], 0.0);
        plain.add(&pts, 0.02, |_| Some(&before), |_| false);
        assert_eq!(plain.report().rows[0].within_model, None);
        assert_eq!(plain.report().rows[0].time_within_model, None);
    }
}
