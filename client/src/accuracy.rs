//! The seed paper's accuracy metric (seed Sec. 5.2, "the last point prediction error"), pure: no I/O.
//!
//! Ground truth: the first bounce of a recording is the first local minimum of z within
//! [`BOUNCE_WINDOW_M`] of the surface height where the ball turns upward; the last recorded point
//! before it is `p_l` at `t_l`. The flight is predicted with landing plane `z = z_l`. For each remaining
//! time R, the prediction answered to the last point with `t <= t_l - R` is scored by (a) the horizontal
//! distance between its landing point and `p_l` (the paper's error) and (b) the 3D distance between its
//! predicted position at `t_l` and `p_l`. The replay and the trainer's validation both use this module.
use balltraj_predictor::model::ELLIPSE_LEVELS;
use balltraj_predictor::{Point, Prediction, PredictionStatus};

/// The remaining times scored, milliseconds before `t_l`.
pub const REMAINING_MS: [u32; 5] = [400, 300, 200, 100, 50];

/// A local minimum of z counts as a bounce only this close to the surface height (metres).
pub const BOUNCE_WINDOW_M: f64 = 0.1;

/// Slack when comparing times, seconds (recorded clocks are printed with finite decimals).
const TIME_EPS: f64 = 1e-9;

/// The ground truth of one recording: the last point before its first bounce.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BounceTruth {
    /// Index of the bounce (the local minimum) in the recording.
    pub bounce_index: usize,
    /// Index of `p_l`, the last point before the bounce (`bounce_index - 1`).
    pub last_index: usize,
    pub p_l: Point,
}

/// Finds the first bounce of `points` on a surface at height `surface_z` (ball centre at contact).
/// `None` when the recording has no such minimum (no bounce, or it never comes near the surface).
pub fn first_bounce(points: &[Point], surface_z: f64) -> Option<BounceTruth> {
    let n = points.len();
    if n < 3 {
        return None;
    }
    for i in 1..n - 1 {
        let z = points[i].z;
        if (z - surface_z).abs() > BOUNCE_WINDOW_M || z > points[i - 1].z {
            continue;
        }
        // Turns upward: the next point that differs in z is higher (a flat run at the bottom is one
        // minimum, the ball rolling along it is not a bounce until it rises).
        let next_different = points[i + 1..].iter().find(|p| p.z != z);
        if next_different.is_some_and(|p| p.z > z) {
            return Some(BounceTruth {
                bounce_index: i,
                last_index: i - 1,
                p_l: points[i - 1],
            });
        }
    }
    None
}

/// Index of the last point with `t <= t_l - remaining_s`, if any point is that early.
pub fn query_index(points: &[Point], truth: &BounceTruth, remaining_s: f64) -> Option<usize> {
    let cutoff = truth.p_l.t - remaining_s + TIME_EPS;
    let end = truth.last_index + 1;
    // Points are increasing in t; count how many are at or before the cutoff.
    let count = points[..end.min(points.len())].partition_point(|p| p.t <= cutoff);
    count.checked_sub(1)
}

/// The errors of one scored prediction, metres. Either may be absent: no landing within the horizon,
/// or no predicted sample to place at `t_l`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointScore {
    pub horizontal: Option<f64>,
    pub error3d: Option<f64>,
    /// The landing error with the landing's stated uncertainty, when it states one
    /// (`Landing::uncertainty`).
    pub coverage: Option<CoverageSample>,
}

/// One scored landing's horizontal error (truth minus prediction, metres) with the covariance the
/// prediction stated and the recorded truth's own covariance on the plane (m^2, [xx, xy, yy]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoverageSample {
    pub error: [f64; 2],
    pub stated: [f64; 3],
    pub truth: [f64; 3],
    /// The crossing time's error with its stated spread, where the score has one.
    pub time: Option<TimeSample>,
}

/// One scored crossing's time: its error (truth minus prediction, seconds), the variance the
/// prediction stated (s^2), the recorded truth's own (its noise along the plane's normal over the
/// speed through it) and how far ahead the prediction was (seconds from its latest point).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeSample {
    pub error: f64,
    pub stated_var: f64,
    pub truth_var: f64,
    pub ahead: f64,
    /// The predicted speed through the plane along its normal, m/s.
    pub normal_speed: f64,
}

impl TimeSample {
    /// The error in units of its standard deviation, the stated variance taken as `stated_var`
    /// (the truth's own added); `None` when that is not positive.
    pub fn z(&self, stated_var: f64) -> Option<f64> {
        let v = stated_var + self.truth_var;
        (v > 0.0 && v.is_finite()).then(|| self.error.abs() / v.sqrt())
    }
}

/// The half width of the central interval holding the fraction `q` of a standard Gaussian (0.674
/// for half, 1.645 for 90 %); `None` for `q` outside (0, 1).
pub fn gaussian_half_width(q: f64) -> Option<f64> {
    if !(q > 0.0 && q < 1.0) {
        return None;
    }
    // erf(z / sqrt 2) = q, by bisection on the erfc series of Numerical Recipes' erfcc (relative
    // error below 1.2e-7).
    const ERFC: [f64; 10] = [
        -1.265_512_23,
        1.000_023_68,
        0.374_091_96,
        0.096_784_18,
        -0.186_288_06,
        0.278_868_07,
        -1.135_203_98,
        1.488_515_87,
        -0.822_152_23,
        0.170_872_77,
    ];
    let erfc = |x: f64| {
        let t = 1.0 / (1.0 + 0.5 * x.abs());
        // The polynomial in t, by Horner's rule from the highest coefficient.
        let poly = ERFC.iter().rev().fold(0.0, |acc, c| acc * t + c);
        let y = t * (-x * x + poly).exp();
        if x >= 0.0 { y } else { 2.0 - y }
    };
    let (mut lo, mut hi) = (0.0f64, 40.0f64);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if 1.0 - erfc(mid / std::f64::consts::SQRT_2) < q {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(0.5 * (lo + hi))
}

impl CoverageSample {
    /// The error's squared Mahalanobis distance when the stated standard deviations are multiplied
    /// by `k`: in the covariance `k^2 stated + truth`. `None` if that is singular.
    pub fn mahalanobis2(&self, k: f64) -> Option<f64> {
        let c = |i: usize| k * k * self.stated[i] + self.truth[i];
        balltraj_predictor::LandingUncertainty {
            cov_xy: [c(0), c(1), c(2)],
            time_std: 0.0,
        }
        .mahalanobis2(self.error[0], self.error[1])
    }
}

/// A model's ellipses at [`ELLIPSE_LEVELS`] (`ModelInfo.ellipse_levels`): the squared Mahalanobis
/// distances that held each level of its training crossings, for the fits of the flight before the
/// first bounce and for those after one.
///
/// [`ELLIPSE_LEVELS`]: balltraj_predictor::model::ELLIPSE_LEVELS
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EllipseTables {
    pub before: [f64; ELLIPSE_LEVELS.len()],
    pub after: [f64; ELLIPSE_LEVELS.len()],
    /// For the spread of the flight carried through the bounce.
    pub carried: [f64; ELLIPSE_LEVELS.len()],
    /// The half widths, in stated time std, of the time's intervals at the levels, for the fits
    /// before and after a bounce (the carried flight's: a Gaussian's).
    pub time_before: [f64; ELLIPSE_LEVELS.len()],
    pub time_after: [f64; ELLIPSE_LEVELS.len()],
}

/// The squared Mahalanobis distances of the Gaussian's ellipses at [`ELLIPSE_LEVELS`].
///
/// [`ELLIPSE_LEVELS`]: balltraj_predictor::model::ELLIPSE_LEVELS
pub fn gaussian_limits() -> [f64; ELLIPSE_LEVELS.len()] {
    balltraj_predictor::model::gaussian_ellipse_mahalanobis2()
}

impl EllipseTables {
    /// The tables of a model's `ellipse_levels`; `None` unless they are the levels
    /// [`ELLIPSE_LEVELS`], in order (a server of another version).
    ///
    /// [`ELLIPSE_LEVELS`]: balltraj_predictor::model::ELLIPSE_LEVELS
    pub fn from_wire(levels: &[balltraj_proto::v1::EllipseLevel]) -> Option<Self> {
        if levels.len() != ELLIPSE_LEVELS.len()
            || levels
                .iter()
                .zip(ELLIPSE_LEVELS)
                .any(|(l, q)| (l.level - q).abs() > 1e-9)
        {
            return None;
        }
        // A server that states no table for the carried flight (0: an older one) gets the
        // Gaussian's there.
        let gaussian = gaussian_limits();
        let gaussian_t = balltraj_predictor::model::gaussian_time_half_widths();
        // A server that states no time table (0: an older one) gets a Gaussian's.
        let time = |i: usize, w: f64| if w > 0.0 { w } else { gaussian_t[i] };
        Some(Self {
            time_before: std::array::from_fn(|i| time(i, levels[i].time_half_width)),
            time_after: std::array::from_fn(|i| time(i, levels[i].time_half_width_after_bounce)),
            before: std::array::from_fn(|i| levels[i].mahalanobis2),
            after: std::array::from_fn(|i| levels[i].mahalanobis2_after_bounce),
            carried: std::array::from_fn(|i| {
                let d = levels[i].mahalanobis2_carried;
                if d > 0.0 { d } else { gaussian[i] }
            }),
        })
    }
}

/// The quantiles at [`ELLIPSE_LEVELS`] of squared Mahalanobis distances `d2` (non-finite ones,
/// a singular spread, count as far outside), each to four significant figures: the ellipses that
/// held each level of them. `None` without distances or where a level's does not rise above the
/// one before (a model's table must rise).
///
/// [`ELLIPSE_LEVELS`]: balltraj_predictor::model::ELLIPSE_LEVELS
pub fn ellipse_quantiles(d2: &[f64]) -> Option<[f64; ELLIPSE_LEVELS.len()]> {
    let d: Vec<f64> = d2
        .iter()
        .map(|v| if v.is_finite() { *v } else { f64::MAX })
        .collect();
    let round4 = |v: f64| {
        if v == 0.0 || !v.is_finite() {
            return v;
        }
        let f = 10f64.powi(3 - v.abs().log10().floor() as i32);
        (v * f).round() / f
    };
    let mut table = [0.0; ELLIPSE_LEVELS.len()];
    for (t, q) in table.iter_mut().zip(ELLIPSE_LEVELS) {
        *t = round4(percentile(&d, q)?);
    }
    (table
        .iter()
        .all(|v| v.is_finite() && *v > 0.0 && *v < f64::MAX / 2.0)
        && table.windows(2).all(|w| w[1] > w[0]))
    .then_some(table)
}

/// Per level of [`ELLIPSE_LEVELS`], the fraction of `samples` inside its ellipse, sample `i`'s
/// squared Mahalanobis distance limits being `limits(i)` (at the stated spread, `k` = 1). `None`
/// for no samples.
///
/// [`ELLIPSE_LEVELS`]: balltraj_predictor::model::ELLIPSE_LEVELS
pub fn within_levels(
    samples: &[CoverageSample],
    limits: impl Fn(usize) -> [f64; ELLIPSE_LEVELS.len()],
) -> Option<[f64; ELLIPSE_LEVELS.len()]> {
    (!samples.is_empty()).then(|| {
        let mut inside = [0usize; ELLIPSE_LEVELS.len()];
        for (i, s) in samples.iter().enumerate() {
            let Some(d) = s.mahalanobis2(1.0) else {
                continue;
            };
            for (n, l) in inside.iter_mut().zip(limits(i)) {
                *n += usize::from(d <= l);
            }
        }
        inside.map(|n| n as f64 / samples.len() as f64)
    })
}

/// The fraction of `samples` inside the stated `q` ellipse (squared Mahalanobis distance at most
/// chi2_2(q) = -2 ln(1 - q)) with the stated standard deviations multiplied by `k`. `None` for no
/// samples.
pub fn coverage_at(samples: &[CoverageSample], k: f64, q: f64) -> Option<f64> {
    let limit = -2.0 * (1.0 - q).ln();
    (!samples.is_empty()).then(|| {
        samples
            .iter()
            .filter(|s| s.mahalanobis2(k).is_some_and(|d| d <= limit))
            .count() as f64
            / samples.len() as f64
    })
}

/// The factor `k` on the stated standard deviations that puts the fraction `q` (in (0, 1)) of
/// `samples` inside the stated `q` ellipse: the q-quantile of their squared Mahalanobis distances
/// equals chi2_2(q). The distances fall as `k` grows, but not as 1 / k^2 when the truth has noise of
/// its own, so `k` is found by bisection (in ln k, 1e-3 to 1e3). `None` for no samples or `q`
/// outside (0, 1); 1e-3 when the truth's noise alone already covers them.
pub fn scale_for_coverage(samples: &[CoverageSample], q: f64) -> Option<f64> {
    scale_for_distances(samples.len(), q, |i, k| samples[i].mahalanobis2(k))
}

/// [`scale_for_coverage`] for any `n` samples whose squared Mahalanobis distance at scale `k` is
/// `d2(i, k)` (falling as `k` grows; `None`, a singular covariance, counts as far outside).
pub fn scale_for_distances(
    n: usize,
    q: f64,
    d2: impl Fn(usize, f64) -> Option<f64>,
) -> Option<f64> {
    scale_for_limit(n, q, -2.0 * (1.0 - q).ln(), d2)
}

/// [`scale_for_distances`] with the distances' limit `limit` for the fraction `q` given (the
/// square of [`gaussian_half_width`] for a time's distances, which have one degree of freedom).
pub fn scale_for_limit(
    n: usize,
    q: f64,
    limit: f64,
    d2: impl Fn(usize, f64) -> Option<f64>,
) -> Option<f64> {
    if n == 0 || !(q > 0.0 && q < 1.0) {
        return None;
    }
    // A singular covariance counts as far outside (f64::MAX: `percentile` drops infinities).
    let quantile = |k: f64| {
        let d: Vec<f64> = (0..n).map(|i| d2(i, k).unwrap_or(f64::MAX)).collect();
        percentile(&d, q).unwrap_or(f64::INFINITY)
    };
    let (mut lo, mut hi) = (1e-3f64.ln(), 1e3f64.ln());
    if quantile(lo.exp()) <= limit {
        return Some(lo.exp());
    }
    if quantile(hi.exp()) > limit {
        return Some(hi.exp());
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if quantile(mid.exp()) > limit {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some((0.5 * (lo + hi)).exp())
}

/// Linearly interpolates the predicted samples at time `t`; beyond the last sample the last segment is
/// extended (a predicted flight that meets the plane early keeps going down and is scored so).
/// `None` when there are no samples or `t` lies before the first one.
pub fn position_at(samples: &[Point], t: f64) -> Option<Point> {
    let first = samples.first()?;
    if t < first.t - TIME_EPS {
        return None;
    }
    if samples.len() == 1 {
        return Some(*first);
    }
    let i = samples
        .partition_point(|p| p.t <= t)
        .clamp(1, samples.len() - 1);
    let (a, b) = (samples[i - 1], samples[i]);
    let dt = b.t - a.t;
    if dt <= 0.0 {
        return Some(b);
    }
    let w = (t - a.t) / dt;
    Some(Point::new(
        t,
        a.x + w * (b.x - a.x),
        a.y + w * (b.y - a.y),
        a.z + w * (b.z - a.z),
    ))
}

/// Scores one prediction against `p_l` ([`score_prediction_with`], a noiseless truth).
pub fn score_prediction(prediction: &Prediction, truth: &BounceTruth) -> PointScore {
    score_prediction_with(prediction, truth, 0.0)
}

/// Scores one prediction against `p_l`, a recorded point whose coordinates each carry Gaussian
/// noise of std `truth_noise_m`. That noise enters only the Mahalanobis distance: the landing's
/// stated covariance is of the true ball's crossing of the plane, and the recorded point is off it
/// by its horizontal noise plus its height noise carried along the flight to the plane (the plane
/// is `z = z_l`, the recorded height): covariance `sigma^2 (I + g g^T)`, `g` the predicted
/// horizontal velocity over the vertical one at the landing (from the last two samples). A shallow
/// descent (a tennis ball, 15 degrees) turns 2 mm of height noise into 7 mm along the flight.
pub fn score_prediction_with(
    prediction: &Prediction,
    truth: &BounceTruth,
    truth_noise_m: f64,
) -> PointScore {
    let p_l = truth.p_l;
    let horizontal = prediction
        .landing
        .map(|l| (l.point.x - p_l.x).hypot(l.point.y - p_l.y));
    let error3d = position_at(&prediction.samples, p_l.t)
        .map(|p| ((p.x - p_l.x).powi(2) + (p.y - p_l.y).powi(2) + (p.z - p_l.z).powi(2)).sqrt());
    let coverage = prediction.landing.and_then(|l| {
        let u = l.uncertainty?;
        let s2 = truth_noise_m * truth_noise_m;
        let g = match prediction.samples.as_slice() {
            [.., a, b] if b.z < a.z => [(b.x - a.x) / (a.z - b.z), (b.y - a.y) / (a.z - b.z)],
            _ => [0.0, 0.0],
        };
        // The truth's time noise: its height noise over the speed down through the plane.
        let vz = match prediction.samples.as_slice() {
            [.., a, b] if b.z < a.z && b.t > a.t => Some((a.z - b.z) / (b.t - a.t)),
            _ => None,
        };
        Some(CoverageSample {
            error: [p_l.x - l.point.x, p_l.y - l.point.y],
            stated: u.cov_xy,
            truth: [
                s2 * (1.0 + g[0] * g[0]),
                s2 * g[0] * g[1],
                s2 * (1.0 + g[1] * g[1]),
            ],
            time: vz.map(|vz| TimeSample {
                error: p_l.t - l.point.t,
                stated_var: u.time_std * u.time_std,
                truth_var: s2 / (vz * vz),
                ahead: l.time_to_landing,
                normal_speed: vz,
            }),
        })
    });
    PointScore {
        horizontal,
        error3d,
        coverage,
    }
}

/// What was answered to the point a remaining time selects.
#[derive(Debug, Clone, Copy)]
pub enum Answer<'a> {
    /// A prediction (status Ok or NotConverged; WarmingUp is counted as missing).
    Prediction(&'a Prediction),
    /// The point was answered with an error (or the prediction call failed).
    Failed,
    /// No answer arrived for it.
    Missing,
}

/// Per remaining time: the errors collected and the counts of what could not be scored.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Bucket {
    pub horizontal: Vec<f64>,
    pub error3d: Vec<f64>,
    /// The scored landings that stated an uncertainty.
    pub coverage: Vec<CoverageSample>,
    /// Predictions scored (at least one of the two errors).
    pub n: usize,
    pub warming_up: usize,
    pub failed: usize,
    pub missing_answer: usize,
    /// Predictions that gave neither a landing nor samples at `t_l`.
    pub unscorable: usize,
    /// Recordings with no point as early as `t_l - R` (too short to ask).
    pub too_short: usize,
}

/// Most remaining time a report may ask for, milliseconds.
pub const MAX_REMAINING_MS: u32 = 60_000;

/// The accumulated metric over many recordings.
#[derive(Debug, Clone, PartialEq)]
pub struct Accuracy {
    /// The remaining times scored, milliseconds, one per bucket ([`REMAINING_MS`] by default).
    pub remaining_ms: Vec<u32>,
    pub buckets: Vec<Bucket>,
    /// Recordings scored (a bounce was found).
    pub flights: usize,
    /// Recordings with no bounce (not scored).
    pub no_bounce: usize,
    /// Std of each coordinate of the recorded truth `p_l`, metres ([`score_prediction_with`]): 0
    /// (the default) takes it as exact.
    pub truth_noise_m: f64,
    /// The model's ellipses ([`Accuracy::with_ellipses`]): the rows then report the shares inside
    /// them (the landings are of fits before the bounce).
    pub ellipses: Option<EllipseTables>,
}

/// One row of the report (`--json`'s `accuracy` list).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AccuracyRow {
    pub remaining_ms: u32,
    pub n: usize,
    pub horizontal_median_m: Option<f64>,
    pub horizontal_p90_m: Option<f64>,
    pub error3d_median_m: Option<f64>,
    pub error3d_p90_m: Option<f64>,
    /// Missing, warming up or failed (the sum of the three breakdown fields below).
    pub missing: usize,
    pub warming_up: usize,
    pub failed: usize,
    pub no_answer: usize,
    pub unscorable: usize,
    pub too_short: usize,
    /// Scored landings that stated an uncertainty (`Landing::uncertainty`), and of them the
    /// fractions whose error lies inside the stated 50 % and 90 % ellipses: 0.5 and 0.9 when the
    /// stated spread is right.
    #[serde(default)]
    pub uncertainty_n: usize,
    #[serde(default)]
    pub within_50: Option<f64>,
    #[serde(default)]
    pub within_90: Option<f64>,
    /// The factor the stated standard deviations would need for 90 % of the errors to fall inside
    /// the 90 % ellipse ([`scale_for_coverage`]). 1 when calibrated there, above 1 when the stated
    /// spread is too small.
    #[serde(default)]
    pub spread_ratio: Option<f64>,
    /// The fractions inside the model's own ellipses at the levels 50, 75, 90, 95 and 99 %
    /// (`ModelInfo.ellipse_levels`, before the bounce), where the model's tables are known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_model: Option<[f64; ELLIPSE_LEVELS.len()]>,
}

impl Default for Accuracy {
    fn default() -> Self {
        Self::new(&REMAINING_MS)
    }
}

/// Checks a list of remaining times for [`Accuracy::new`]: at least one, each in
/// 1..=[`MAX_REMAINING_MS`], no repeats. Returns them longest first, as the reports list them.
pub fn remaining_times(ms: &[u32]) -> Result<Vec<u32>, String> {
    if ms.is_empty() {
        return Err("no remaining times given".into());
    }
    if let Some(bad) = ms.iter().find(|&&r| r == 0 || r > MAX_REMAINING_MS) {
        return Err(format!(
            "remaining time {bad} ms is out of range (1 to {MAX_REMAINING_MS} ms)"
        ));
    }
    let mut v = ms.to_vec();
    v.sort_unstable_by(|a, b| b.cmp(a));
    if let Some(w) = v.windows(2).find(|w| w[0] == w[1]) {
        return Err(format!("remaining time {} ms is given twice", w[0]));
    }
    Ok(v)
}

impl Accuracy {
    /// An empty metric scoring these remaining times (milliseconds before `t_l`), in this order.
    pub fn new(remaining_ms: &[u32]) -> Self {
        Self {
            remaining_ms: remaining_ms.to_vec(),
            buckets: vec![Bucket::default(); remaining_ms.len()],
            flights: 0,
            no_bounce: 0,
            truth_noise_m: 0.0,
            ellipses: None,
        }
    }

    /// The same, scoring the model's own ellipses too ([`Accuracy::ellipses`]).
    pub fn with_ellipses(mut self, ellipses: Option<EllipseTables>) -> Self {
        self.ellipses = ellipses;
        self
    }

    /// The same, with the recorded truth's noise ([`Accuracy::truth_noise_m`]).
    pub fn with_truth_noise(mut self, truth_noise_m: f64) -> Self {
        self.truth_noise_m = truth_noise_m;
        self
    }

    /// Counts a recording without a bounce.
    pub fn add_unscored(&mut self) {
        self.no_bounce += 1;
    }

    /// Scores one recording: `answer(i)` is what was answered to point `i`.
    pub fn add_flight<'a>(
        &mut self,
        points: &[Point],
        truth: &BounceTruth,
        mut answer: impl FnMut(usize) -> Answer<'a>,
    ) {
        self.flights += 1;
        for (bucket, &r_ms) in self.buckets.iter_mut().zip(&self.remaining_ms) {
            let Some(index) = query_index(points, truth, f64::from(r_ms) * 1e-3) else {
                bucket.too_short += 1;
                continue;
            };
            match answer(index) {
                Answer::Missing => bucket.missing_answer += 1,
                Answer::Failed => bucket.failed += 1,
                Answer::Prediction(p) if p.status == PredictionStatus::WarmingUp => {
                    bucket.warming_up += 1
                }
                Answer::Prediction(p) => {
                    let score = score_prediction_with(p, truth, self.truth_noise_m);
                    if score.horizontal.is_none() && score.error3d.is_none() {
                        bucket.unscorable += 1;
                        continue;
                    }
                    bucket.n += 1;
                    bucket.horizontal.extend(score.horizontal);
                    bucket.error3d.extend(score.error3d);
                    bucket.coverage.extend(score.coverage);
                }
            }
        }
    }

    /// The report rows, one per remaining time, in [`Accuracy::remaining_ms`] order.
    pub fn rows(&self) -> Vec<AccuracyRow> {
        self.buckets
            .iter()
            .zip(self.remaining_ms.iter().copied())
            .map(|(b, remaining_ms)| AccuracyRow {
                remaining_ms,
                n: b.n,
                horizontal_median_m: percentile(&b.horizontal, 0.5),
                horizontal_p90_m: percentile(&b.horizontal, 0.9),
                error3d_median_m: percentile(&b.error3d, 0.5),
                error3d_p90_m: percentile(&b.error3d, 0.9),
                missing: b.warming_up + b.failed + b.missing_answer,
                warming_up: b.warming_up,
                failed: b.failed,
                no_answer: b.missing_answer,
                unscorable: b.unscorable,
                too_short: b.too_short,
                uncertainty_n: b.coverage.len(),
                within_50: coverage_at(&b.coverage, 1.0, 0.5),
                within_90: coverage_at(&b.coverage, 1.0, 0.9),
                spread_ratio: scale_for_coverage(&b.coverage, 0.9),
                within_model: self
                    .ellipses
                    .and_then(|e| within_levels(&b.coverage, |_| e.before)),
            })
            .collect()
    }
}

/// The `q` quantile (0..=1) with linear interpolation between order statistics (numpy's default);
/// `None` for no values. Non-finite values are ignored.
pub fn percentile(values: &[f64], q: f64) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    Some(v[lo] + (pos - lo as f64) * (v[hi] - v[lo]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use balltraj_predictor::{Landing, Method};

    /// A hand-made bounce: falling 0.1 m per 100 ms to z = 0.02 at t = 1.0, then rising.
    fn flight() -> Vec<Point> {
        (0..=14)
            .map(|i| {
                let t = f64::from(i) * 0.1;
                let z = if i <= 10 {
                    1.02 - 0.1 * f64::from(i)
                } else {
                    0.02 + 0.1 * f64::from(i - 10)
                };
                Point::new(t, f64::from(i), 0.0, z)
            })
            .collect()
    }

    fn prediction(
        landing: Option<(f64, f64)>,
        samples: Vec<Point>,
        status: PredictionStatus,
    ) -> Prediction {
        Prediction {
            status,
            method: Method::SeedFit,
            points_used: 1,
            samples,
            landing: landing.map(|(x, y)| Landing {
                point: Point::new(0.0, x, y, 0.12),
                time_to_landing: 0.0,
                uncertainty: None,
            }),
            constants: Default::default(),
        }
    }

    #[test]
    fn bounce_is_the_first_minimum_near_the_surface_and_p_l_the_point_before() {
        let pts = flight();
        let truth = first_bounce(&pts, 0.0).unwrap();
        assert_eq!((truth.bounce_index, truth.last_index), (10, 9));
        assert_eq!(truth.p_l, pts[9]);
        // A minimum farther than 0.1 m from the surface is not a bounce.
        assert_eq!(first_bounce(&pts, 0.2), None);
        // A flight that only falls has no bounce.
        assert_eq!(first_bounce(&pts[..10], 0.0), None);
    }

    #[test]
    fn a_higher_local_minimum_far_from_the_surface_is_skipped() {
        // A dip at z = 0.8 (a deflection in the air), then the real bounce at 0.05.
        let z = [1.0, 0.8, 0.9, 0.5, 0.05, 0.3];
        let pts: Vec<Point> = z
            .iter()
            .enumerate()
            .map(|(i, &z)| Point::new(i as f64, 0.0, 0.0, z))
            .collect();
        assert_eq!(first_bounce(&pts, 0.0).map(|t| t.bounce_index), Some(4));
    }

    #[test]
    fn query_index_takes_the_last_point_at_least_r_before_t_l() {
        let pts = flight();
        let truth = first_bounce(&pts, 0.0).unwrap(); // t_l = 0.9
        assert_eq!(query_index(&pts, &truth, 0.4), Some(5)); // t = 0.5 exactly
        assert_eq!(query_index(&pts, &truth, 0.05), Some(8)); // t = 0.8
        assert_eq!(query_index(&pts, &truth, 0.95), None);
    }

    #[test]
    fn hand_made_case_gives_known_errors() {
        let pts = flight();
        let truth = first_bounce(&pts, 0.0).unwrap(); // p_l = (9, 0, 0.12) at 0.9
        // Landing 3 m off in x and 4 m in y: horizontal error 5. Samples pass (9, 0, 0.12 + 0.3) at 0.9
        // half-way between two samples: 3D error 0.3.
        let samples = vec![
            Point::new(0.85, 9.0, 0.0, 0.32),
            Point::new(0.95, 9.0, 0.0, 0.52),
        ];
        let p = prediction(Some((12.0, 4.0)), samples, PredictionStatus::Ok);
        let s = score_prediction(&p, &truth);
        assert!((s.horizontal.unwrap() - 5.0).abs() < 1e-12);
        assert!((s.error3d.unwrap() - 0.3).abs() < 1e-12);

        let mut acc = Accuracy::default();
        let warming = prediction(None, vec![], PredictionStatus::WarmingUp);
        // Points 5 and 6 (R = 400, 300) warm up; point 7 (200) fails; 8 (100 and 50 both pick t=0.8) scores.
        acc.add_flight(&pts, &truth, |i| match i {
            5 | 6 => Answer::Prediction(&warming),
            7 => Answer::Failed,
            8 => Answer::Prediction(&p),
            _ => Answer::Missing,
        });
        acc.add_unscored();
        let rows = acc.rows();
        assert_eq!(
            rows.iter().map(|r| r.remaining_ms).collect::<Vec<_>>(),
            REMAINING_MS
        );
        assert_eq!((rows[0].n, rows[0].missing, rows[0].warming_up), (0, 1, 1));
        assert_eq!(rows[0].horizontal_median_m, None);
        assert_eq!((rows[2].n, rows[2].failed, rows[2].missing), (0, 1, 1));
        assert_eq!((rows[3].n, rows[3].missing), (1, 0));
        assert!((rows[4].horizontal_median_m.unwrap() - 5.0).abs() < 1e-12);
        assert!((rows[4].error3d_p90_m.unwrap() - 0.3).abs() < 1e-12);
        assert_eq!((acc.flights, acc.no_bounce), (1, 1));
    }

    #[test]
    fn other_remaining_times_are_scored_in_their_own_buckets() {
        let pts = flight();
        let truth = first_bounce(&pts, 0.0).unwrap(); // t_l = 0.9
        let p = prediction(Some((9.0, 0.0)), vec![], PredictionStatus::Ok);
        // 800 ms before t_l is point 1 (t = 0.1); 50 ms is point 8 (the last at or before 0.85).
        let mut asked = Vec::new();
        let mut acc = Accuracy::new(&[800, 50]);
        acc.add_flight(&pts, &truth, |i| {
            asked.push(i);
            Answer::Prediction(&p)
        });
        assert_eq!(asked, vec![1, 8]);
        let rows = acc.rows();
        assert_eq!(
            rows.iter().map(|r| r.remaining_ms).collect::<Vec<_>>(),
            [800, 50]
        );
        assert_eq!((rows[0].n, rows[1].n), (1, 1));
        // Longer than the flight: too short to ask.
        let mut acc = Accuracy::new(&[5000]);
        acc.add_flight(&pts, &truth, |_| Answer::Missing);
        assert_eq!((acc.rows()[0].n, acc.rows()[0].too_short), (0, 1));
    }

    #[test]
    fn remaining_times_are_checked_and_sorted_longest_first() {
        assert_eq!(remaining_times(&[50, 1000, 400]), Ok(vec![1000, 400, 50]));
        assert_eq!(remaining_times(&REMAINING_MS), Ok(REMAINING_MS.to_vec()));
        assert!(remaining_times(&[]).unwrap_err().contains("no remaining"));
        assert!(
            remaining_times(&[0, 50])
                .unwrap_err()
                .contains("0 ms is out of range")
        );
        assert!(
            remaining_times(&[60_001])
                .unwrap_err()
                .contains("out of range")
        );
        assert!(
            remaining_times(&[50, 100, 50])
                .unwrap_err()
                .contains("50 ms is given twice")
        );
    }

    #[test]
    fn interpolation_extends_past_the_last_sample_and_not_before_the_first() {
        let s = [
            Point::new(1.0, 0.0, 0.0, 1.0),
            Point::new(2.0, 2.0, 0.0, 0.0),
        ];
        assert_eq!(position_at(&s, 3.0), Some(Point::new(3.0, 4.0, 0.0, -1.0)));
        assert_eq!(position_at(&s, 1.5), Some(Point::new(1.5, 1.0, 0.0, 0.5)));
        assert_eq!(position_at(&s, 0.5), None);
        assert_eq!(position_at(&[], 1.0), None);
    }

    /// The Gaussian's central intervals: the half widths the model's default table states, and
    /// none outside (0, 1).
    #[test]
    fn the_gaussians_half_widths_hold_their_levels() {
        let want = balltraj_predictor::model::gaussian_time_half_widths();
        for (q, w) in ELLIPSE_LEVELS.iter().zip(want) {
            let got = gaussian_half_width(*q).expect("a level");
            assert!((got - w).abs() < 1e-6, "{q}: {got} vs {w}");
        }
        assert_eq!(gaussian_half_width(0.0), None);
        assert_eq!(gaussian_half_width(1.0), None);
    }

    /// A model's ellipses from the wire: its tables in level order, or none for another set of
    /// levels; the shares inside each sample's own limits.
    #[test]
    fn the_models_ellipses_come_from_its_levels_and_score_each_sample_with_its_own() {
        let level = |q: f64, d: f64, a: f64| balltraj_proto::v1::EllipseLevel {
            level: q,
            mahalanobis2: d,
            mahalanobis2_after_bounce: a,
            measured: true,
            measured_after_bounce: true,
            mahalanobis2_carried: 0.0,
            measured_carried: false,
            time_half_width: 0.5 + q,
            time_half_width_after_bounce: 0.0,
            time_measured: true,
            time_measured_after_bounce: false,
        };
        let wire: Vec<_> = ELLIPSE_LEVELS
            .iter()
            .enumerate()
            .map(|(i, &q)| level(q, 1.0 + i as f64, 2.0 + i as f64))
            .collect();
        let t = EllipseTables::from_wire(&wire).expect("the five levels");
        assert_eq!(t.before, [1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(t.after, [2.0, 3.0, 4.0, 5.0, 6.0]);
        // No carried table stated: the Gaussian's; the time's tables as stated, none stated a
        // Gaussian's.
        assert_eq!(t.carried, gaussian_limits());
        assert_eq!(t.time_before, ELLIPSE_LEVELS.map(|q| 0.5 + q));
        assert_eq!(
            t.time_after,
            balltraj_predictor::model::gaussian_time_half_widths()
        );
        assert_eq!(EllipseTables::from_wire(&wire[..4]), None);
        let mut other = wire.clone();
        other[0].level = 0.6;
        assert_eq!(EllipseTables::from_wire(&other), None);
        // Distances 2.25 (1.5 std) and 9 (3 std).
        let sample = |e: f64| CoverageSample {
            error: [e, 0.0],
            stated: [1.0, 0.0, 1.0],
            truth: [0.0; 3],
            time: None,
        };
        let samples = [sample(1.5), sample(3.0)];
        assert_eq!(
            within_levels(&samples, |_| t.before),
            Some([0.0, 0.0, 0.5, 0.5, 0.5])
        );
        assert_eq!(
            within_levels(&samples, |i| if i == 0 { t.before } else { [10.0; 5] }),
            Some([0.5, 0.5, 1.0, 1.0, 1.0])
        );
        assert_eq!(within_levels(&[], |_| t.before), None);
    }

    #[test]
    fn percentiles_interpolate_like_numpy() {
        let v = [4.0, 1.0, 3.0, 2.0];
        assert_eq!(percentile(&v, 0.5), Some(2.5));
        assert!((percentile(&v, 0.9).unwrap() - 3.7).abs() < 1e-12);
        assert_eq!(percentile(&[7.0], 0.9), Some(7.0));
        assert_eq!(percentile(&[], 0.5), None);
    }

    /// Errors drawn from `k0^2 stated + truth` (a correlated, anisotropic stated covariance and an
    /// isotropic truth noise): the scale found for either coverage is `k0`, and the stated ellipses
    /// scaled by it hold their share. Without the truth term in the distance the naive ratio would
    /// be off; a scale of 1 covers far too few.
    #[test]
    fn the_scale_for_a_coverage_recovers_the_spread_the_errors_were_drawn_with() {
        let (stated, truth) = ([4e-4, 1e-4, 1e-4], [1e-4, 0.0, 1e-4]);
        let k0: f64 = 2.5;
        let total = [
            k0 * k0 * stated[0] + truth[0],
            k0 * k0 * stated[1] + truth[1],
            k0 * k0 * stated[2] + truth[2],
        ];
        // Cholesky of the total covariance.
        let l00 = total[0].sqrt();
        let l10 = total[1] / l00;
        let l11 = (total[2] - l10 * l10).sqrt();
        // Deterministic normals: a 64-bit LCG and Box-Muller.
        let mut state: u64 = 0x2545_f491_4f6c_dd1d;
        let mut uniform = || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let samples: Vec<CoverageSample> = (0..4000)
            .map(|_| {
                let (u, v) = (uniform(), uniform());
                let r = (-2.0 * u.ln()).sqrt();
                let (z0, z1) = (
                    r * (std::f64::consts::TAU * v).cos(),
                    r * (std::f64::consts::TAU * v).sin(),
                );
                CoverageSample {
                    error: [l00 * z0, l10 * z0 + l11 * z1],
                    stated,
                    truth,
                    time: None,
                }
            })
            .collect();
        for q in [0.5, 0.9] {
            let k = scale_for_coverage(&samples, q).expect("a scale");
            assert!(
                (k / k0 - 1.0).abs() < 0.05,
                "q {q}: scale {k}, drawn with {k0}"
            );
            let c = coverage_at(&samples, k0, q).expect("coverage");
            assert!((c - q).abs() < 0.03, "q {q}: {c} inside at the true scale");
        }
        assert!(coverage_at(&samples, 1.0, 0.9).expect("coverage") < 0.6);
        assert_eq!(scale_for_coverage(&[], 0.9), None);
        assert_eq!(scale_for_coverage(&samples, 1.0), None);
    }
}
