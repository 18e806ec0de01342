//! Robust input of one trajectory: a steady camera clock fitted to its frames, gaps of missing frames,
//! and outlier points (a false detection metres away) rejected before they reach a fit.
//!
//! [`InputConditioner`] owns the trajectory's accepted points, re-timed on the fitted clock once that clock
//! is trusted, ready for [`crate::predict`]. It must not predict, log or do I/O. Its buffers are sized at
//! construction; past that capacity they grow (amortised), never per point below it.
//!
//! Why a clock: camera timestamps jitter by a fraction of a millisecond to a few around a steady frame
//! period, and the seed fits see that jitter as position noise of speed x jitter (1 cm at 10 m/s and
//! 1 ms). Frames are exact, so t = t0 + period * frame, fitted over the whole trajectory, removes it.

use crate::types::Point;
use nalgebra::{Matrix3, Vector3};

/// Clock samples of a trajectory without frame indices whose frames are re-inferred from scratch on each
/// point (the period is still a guess); later samples are placed by the fitted clock, incrementally.
const BOOTSTRAP_SAMPLES: usize = 16;
/// Recent one-step prediction residuals of accepted points kept for the outlier scale.
const SCALE_RING: usize = 16;
/// Residuals needed before the robust scale replaces the floor alone.
const SCALE_MIN: usize = 5;
/// Consecutive rejected points kept as a candidate new flight segment.
const MAX_PENDING: usize = 3;
/// Largest jump of the frame index between two points of one trajectory (hours at 300 Hz): a larger
/// one is a counter reset or a bad value, and would cost the clock sums their precision.
const MAX_FRAME_GAP: u64 = 1 << 20;
/// Consecutive clock samples off the fitted clock after which the clock is no longer believed steady.
const MAX_CLOCK_EXCLUDED_RUN: u32 = 3;
/// The accepted points are re-timed only when the fitted clock moved by more than this at the newest
/// frame, seconds (30 um at 30 m/s): re-timing every point on every update would cost O(n) per point.
const RETIME_TOLERANCE_S: f64 = 1e-6;
/// A raw time this close to the fitted clock is on it (rounding of an exact clock), seconds.
const ON_CLOCK_S: f64 = 1e-9;
/// Largest RMS residual, in periods, of a trusted clock fitted to given frame indices.
const FRAMES_MAX_JITTER: f64 = 1.0;
/// Clock samples needed before a sample can be excluded from the clock fit as off the clock.
const CLOCK_ROBUST_MIN: usize = 4;

/// Settings of an [`InputConditioner`]; [`ConditionerConfig::default`] suits 100 to 500 Hz cameras and
/// table-tennis to tennis balls.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConditionerConfig {
    /// Clock samples (points with a time) before the fitted clock may replace the raw times.
    pub clock_min_points: usize,
    /// Without frame indices, the clock is trusted only while the RMS residual of its fit is at most this
    /// fraction of the period: frames inferred from timestamps are wrong for a point jittered by more
    /// than half a period, 0.1 % of points at 0.15 (Gaussian jitter), 5 % at 0.25. With frame indices
    /// the limit is a whole period (it only guards against frames that do not belong to the times).
    pub clock_max_jitter: f64,
    /// Accepted points at the start of a trajectory that are never tested (nothing predicts them yet).
    pub outlier_min_points: usize,
    /// Previous accepted points the local quadratic prediction of the next point uses.
    pub outlier_window: usize,
    /// Smallest rejection distance, metres: 1 cm of noise let in is cheaper than a real point refused.
    pub outlier_floor_m: f64,
    /// Rejection distance in multiples of the median recent (normalised) one-step residual.
    pub outlier_scale_factor: f64,
    /// Position noise per axis assumed (metres, one standard deviation) until the trajectory has enough
    /// residuals of its own: the first tested points extrapolate from few points, so their noise is
    /// amplified most.
    pub outlier_noise_m: f64,
    /// Largest speed change of a real flight change (bounce, hit), m/s: a deviation it cannot explain is
    /// a false detection, never the start of a new flight segment on its own.
    pub max_speed_change: f64,
    /// Longest time one flight can go unobserved between two points of a trajectory, seconds: a
    /// point later than this after the previous one is refused as bad input (the ball was lost; it is
    /// a new trajectory). It also bounds the time the fits integrate over.
    pub max_gap_s: f64,
    /// Largest speed of any ball, m/s (the fastest badminton smashes are about 140 m/s): a point the
    /// ball could not have reached from the previous one at this speed is a false detection. It is
    /// what tests a trajectory's second point, when nothing else predicts it.
    pub max_speed: f64,
    /// Largest acceleration of a free flight (gravity, drag, Magnus), m/s^2: bounds what a straight line
    /// through two points misses.
    pub max_acceleration: f64,
    /// Largest jerk of a free flight, m/s^3: bounds what the local quadratic misses.
    pub max_jerk: f64,
}

impl Default for ConditionerConfig {
    fn default() -> Self {
        Self {
            clock_min_points: 8,
            clock_max_jitter: 0.15,
            outlier_min_points: 4,
            outlier_window: 8,
            outlier_floor_m: 0.05,
            outlier_scale_factor: 6.0,
            outlier_noise_m: 0.005,
            max_speed_change: 50.0,
            max_speed: 200.0,
            max_gap_s: 2.0,
            max_acceleration: 100.0,
            max_jerk: 2000.0,
        }
    }
}

impl ConditionerConfig {
    /// Checks that every setting is finite and in range.
    pub fn validate(&self) -> Result<(), InputError> {
        let positive = [
            ("clock_max_jitter", self.clock_max_jitter),
            ("outlier_floor_m", self.outlier_floor_m),
            ("outlier_scale_factor", self.outlier_scale_factor),
            ("outlier_noise_m", self.outlier_noise_m),
            ("max_speed_change", self.max_speed_change),
            ("max_speed", self.max_speed),
            ("max_gap_s", self.max_gap_s),
            ("max_acceleration", self.max_acceleration),
            ("max_jerk", self.max_jerk),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(InputError::InvalidConfig(format!(
                    "{name} must be finite and positive, got {value}"
                )));
            }
        }
        if self.clock_max_jitter >= 0.5 {
            return Err(InputError::InvalidConfig(format!(
                "clock_max_jitter must be below 0.5 (half a period), got {}",
                self.clock_max_jitter
            )));
        }
        if self.clock_min_points < 3 {
            return Err(InputError::InvalidConfig(format!(
                "clock_min_points must be at least 3, got {}",
                self.clock_min_points
            )));
        }
        if self.outlier_min_points < 3 || self.outlier_window < 3 {
            return Err(InputError::InvalidConfig(format!(
                "outlier_min_points and outlier_window must be at least 3, got {} and {}",
                self.outlier_min_points, self.outlier_window
            )));
        }
        Ok(())
    }
}

/// Why a point was refused as bad input (it is not used, and the trajectory goes on).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    #[error("point has a non-finite value (t={t}, x={x}, y={y}, z={z})")]
    NonFinite { t: f64, x: f64, y: f64, z: f64 },
    #[error("time does not increase: t={t} after t={previous}")]
    TimeNotIncreasing { t: f64, previous: f64 },
    #[error(
        "time jumps from t={previous} to t={t}, more than the {max_gap_s} s one flight may go unobserved: start a new trajectory"
    )]
    TimeGap {
        t: f64,
        previous: f64,
        max_gap_s: f64,
    },
    #[error("frame index does not increase: frame {frame} after frame {previous}")]
    FrameNotIncreasing { frame: u64, previous: u64 },
    #[error("frame index jumps from {previous} to {frame}, more than {MAX_FRAME_GAP} frames")]
    FrameJump { frame: u64, previous: u64 },
    #[error("frame index {frame} given on a trajectory whose first point had none")]
    UnexpectedFrame { frame: u64 },
    #[error("invalid conditioner setting: {0}")]
    InvalidConfig(String),
}

/// Why a point was rejected as an outlier.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutlierReason {
    /// Farther from the flight the recent points predict than their noise and the flight's curvature
    /// explain, but within reach of a bounce or hit: held, and accepted with the next point if that one
    /// agrees with it (the flight really changed).
    FarFromFlight,
    /// Farther than any bounce or hit could have moved the ball since the last accepted point: a false
    /// detection.
    Unreachable,
}

impl OutlierReason {
    pub const fn as_str(self) -> &'static str {
        match self {
            OutlierReason::FarFromFlight => "far_from_flight",
            OutlierReason::Unreachable => "unreachable",
        }
    }
}

impl std::fmt::Display for OutlierReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What [`InputConditioner::push`] did with a point.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// The point is in [`InputConditioner::points`], last.
    Accepted {
        /// Its time on the conditioned clock (the raw time while the clock is not trusted).
        t: f64,
        /// Its frame index relative to the trajectory's first point (given, or inferred).
        frame: i64,
        /// Frames missing between the previous point and this one.
        missing_frames: u64,
        /// Earlier rejected points put back before this one: they and this point agree on a new
        /// flight segment (a bounce or a hit).
        reinstated: usize,
        /// Earlier accepted points taken out again by this one: the trajectory's first points, fewer
        /// than `outlier_min_points`, that the reinstated points and this one contradict (a false
        /// detection opened the trajectory, or the ball bounced within its first points). They count
        /// as rejected from now on.
        retracted: usize,
    },
    /// The point is rejected and not used (yet: a [`OutlierReason::FarFromFlight`] point may be
    /// reinstated by the next one).
    Outlier {
        reason: OutlierReason,
        /// Distance from the predicted position, metres.
        distance: f64,
        /// The rejection distance it exceeded, metres.
        threshold: f64,
    },
    /// Bad input; the point is not used and changes nothing.
    Invalid(InputError),
}

/// The fitted clock t = t0 + period * frame (frame relative to the trajectory's first point).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockEstimate {
    /// Time of frame 0 (the first point's frame), client clock, seconds.
    pub t0: f64,
    /// Frame period, seconds.
    pub period: f64,
    /// RMS residual of the raw times about the fit, seconds.
    pub rms_jitter: f64,
    /// Clock samples in the fit.
    pub samples: usize,
    /// Whether conditioned times come from this clock (else the raw times pass through).
    pub trusted: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum ClockMode {
    Unset,
    /// Frame indices given; `first` is the first point's.
    Frames {
        first: u64,
    },
    /// Frames inferred from timestamps.
    Timestamps,
}

/// Sums of the least-squares line tau = a + p k over the included samples.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct ClockSums {
    n: f64,
    k: f64,
    kk: f64,
    t: f64,
    kt: f64,
    tt: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct LineFit {
    a: f64,
    p: f64,
    rms: f64,
    n: usize,
}

impl LineFit {
    fn at(&self, k: i64) -> f64 {
        self.a + self.p * k as f64
    }
}

impl ClockSums {
    fn add(&mut self, k: i64, tau: f64, sign: f64) {
        let k = k as f64;
        self.n += sign;
        self.k += sign * k;
        self.kk += sign * k * k;
        self.t += sign * tau;
        self.kt += sign * k * tau;
        self.tt += sign * tau * tau;
    }

    fn fit(&self) -> Option<LineFit> {
        if self.n < 1.5 {
            return None;
        }
        let n = self.n;
        let sxx = self.kk - self.k * self.k / n;
        let sxy = self.kt - self.k * self.t / n;
        let syy = self.tt - self.t * self.t / n;
        if sxx.is_nan() || sxx <= 0.0 {
            return None;
        }
        let p = sxy / sxx;
        let a = (self.t - p * self.k) / n;
        let ssr = (syy - sxy * sxy / sxx).max(0.0);
        let count = n.round() as usize;
        let rms = if count > 2 {
            (ssr / (n - 2.0)).sqrt()
        } else {
            0.0
        };
        (p.is_finite() && p > 0.0 && a.is_finite()).then_some(LineFit {
            a,
            p,
            rms,
            n: count,
        })
    }
}

/// The steady clock of one trajectory: every time sample with its frame index, and the robust
/// least-squares line through them, refitted per sample from running sums.
#[derive(Debug, Clone)]
struct SteadyClock {
    mode: ClockMode,
    /// Raw time of the first sample; the sums use times relative to it (absolute camera clocks are large).
    t_ref: f64,
    ts: Vec<f64>,
    ks: Vec<i64>,
    included: Vec<bool>,
    sums: ClockSums,
    fit: Option<LineFit>,
    excluded_run: u32,
    broken: bool,
    /// Smallest sample index whose frame changed since the conditioner last re-timed (`usize::MAX`:
    /// none).
    dirty_from: usize,
    min_points: usize,
    max_jitter: f64,
}

impl SteadyClock {
    fn new(capacity: usize, config: &ConditionerConfig) -> Self {
        Self {
            mode: ClockMode::Unset,
            t_ref: 0.0,
            ts: Vec::with_capacity(capacity),
            ks: Vec::with_capacity(capacity),
            included: Vec::with_capacity(capacity),
            sums: ClockSums::default(),
            fit: None,
            excluded_run: 0,
            broken: false,
            dirty_from: usize::MAX,
            min_points: config.clock_min_points,
            max_jitter: config.clock_max_jitter,
        }
    }

    fn last_frame(&self) -> Option<u64> {
        let ClockMode::Frames { first } = self.mode else {
            return None;
        };
        let last = *self.ks.last()?;
        first.checked_add(u64::try_from(last).ok()?)
    }

    /// Validates a sample's frame index without changing anything.
    fn check(&self, frame: Option<u64>) -> Result<(), InputError> {
        match (self.mode, frame) {
            (ClockMode::Timestamps, Some(frame)) => Err(InputError::UnexpectedFrame { frame }),
            (ClockMode::Frames { first }, Some(frame)) => {
                let previous = self.last_frame().unwrap_or(first);
                if frame <= previous {
                    Err(InputError::FrameNotIncreasing { frame, previous })
                } else if frame - previous > MAX_FRAME_GAP {
                    Err(InputError::FrameJump { frame, previous })
                } else {
                    Ok(())
                }
            }
            _ => Ok(()),
        }
    }

    /// Adds a sample (already checked) and refits; returns its index.
    fn observe(&mut self, frame: Option<u64>, t: f64) -> usize {
        let i = self.ts.len();
        if i == 0 {
            self.mode = frame.map_or(ClockMode::Timestamps, |first| ClockMode::Frames { first });
            self.t_ref = t;
            self.push_sample(t, 0, true);
            return 0;
        }
        let tau = t - self.t_ref;
        let given = match (self.mode, frame) {
            (ClockMode::Frames { first }, Some(f)) => i64::try_from(f - first).ok(),
            _ => None,
        };
        if given.is_none() && self.mode == ClockMode::Timestamps && i < BOOTSTRAP_SAMPLES {
            self.push_sample(t, 0, true);
            self.bootstrap();
            return i;
        }
        let k = match given {
            Some(k) => k,
            None => self.infer(tau),
        };
        let include = match self.fit {
            Some(fit) if fit.n >= self.min_points.max(CLOCK_ROBUST_MIN) => {
                let mut limit = (6.0 * fit.rms).max(0.1 * fit.p);
                if self.mode == ClockMode::Timestamps {
                    limit = limit.min(0.45 * fit.p);
                }
                (tau - fit.at(k)).abs() <= limit
            }
            _ => true,
        };
        self.push_sample(t, k, include);
        if include {
            self.excluded_run = 0;
        } else {
            self.excluded_run += 1;
            if self.excluded_run >= MAX_CLOCK_EXCLUDED_RUN {
                self.broken = true;
            }
        }
        i
    }

    fn push_sample(&mut self, t: f64, k: i64, include: bool) {
        self.ts.push(t);
        self.ks.push(k);
        self.included.push(include);
        if include {
            self.sums.add(k, t - self.t_ref, 1.0);
            self.fit = self.sums.fit();
        }
    }

    /// Frame of a new sample (not yet pushed) from the fitted clock; may move the previous sample back
    /// one frame when that explains both times better (it was late, not a frame later).
    fn infer(&mut self, tau: f64) -> i64 {
        let Some(&kl) = self.ks.last() else {
            return 0;
        };
        let Some(fit) = self.fit else {
            return kl + 1;
        };
        let k0 = ((tau - fit.a) / fit.p).round() as i64;
        if k0 > kl {
            return k0;
        }
        let j = self.ks.len() - 1;
        let tau_prev = self.ts[j] - self.t_ref;
        let r = |tau: f64, k: i64| tau - fit.at(k);
        let cost_keep = r(tau_prev, kl).powi(2) + r(tau, kl + 1).powi(2);
        let movable = j >= 1 && kl - 1 > self.ks[j - 1];
        if movable && r(tau_prev, kl - 1).powi(2) + r(tau, kl).powi(2) < cost_keep {
            if self.included[j] {
                self.sums.add(kl, tau_prev, -1.0);
                self.sums.add(kl - 1, tau_prev, 1.0);
                self.fit = self.sums.fit();
            }
            self.ks[j] = kl - 1;
            self.dirty_from = self.dirty_from.min(j);
            return kl;
        }
        kl + 1
    }

    /// Re-infers every frame of a young timestamp-only clock from a period guess: the lower median of
    /// the time steps (robust to jitter), or, when that leaves the times off a steady clock (more than
    /// half the steps span gaps), the median of the steps near the smallest one.
    fn bootstrap(&mut self) {
        self.dirty_from = 0;
        let n = self.ts.len();
        let mut steps = [0.0_f64; BOOTSTRAP_SAMPLES];
        for j in 1..n {
            steps[j - 1] = self.ts[j] - self.ts[j - 1];
        }
        let steps = &mut steps[..n - 1];
        steps.sort_by(f64::total_cmp);
        let median = steps[(steps.len() - 1) / 2];
        // A step far below the median is no frame step at all.
        let lo = steps.partition_point(|&d| d < 0.3 * median);
        let hi = steps.partition_point(|&d| d <= 1.5 * steps[lo]);
        let smallest = steps[lo + (hi - lo - 1) / 2];
        let taus: [f64; BOOTSTRAP_SAMPLES] =
            std::array::from_fn(|j| self.ts.get(j).map_or(0.0, |t| t - self.t_ref));
        let by_median = self.bootstrap_with(median, &taus);
        if by_median <= self.max_jitter || smallest == median {
            return;
        }
        if self.bootstrap_with(smallest, &taus) > by_median {
            self.bootstrap_with(median, &taus);
        }
    }

    /// Places every bootstrap frame from `guess`: step by step, then twice more by the fitted line.
    /// Returns the fit's residual RMS in periods.
    fn bootstrap_with(&mut self, guess: f64, taus: &[f64]) -> f64 {
        let n = self.ts.len();
        self.ks[0] = 0;
        for j in 1..n {
            let local = LineFit {
                a: taus[j - 1] - guess * self.ks[j - 1] as f64,
                p: guess,
                rms: 0.0,
                n: 0,
            };
            self.place(j, taus, local);
        }
        self.refit_all();
        for _ in 0..2 {
            let Some(fit) = self.fit else { break };
            for j in 1..n {
                self.place(j, taus, fit);
            }
            self.refit_all();
        }
        self.fit.map_or(f64::INFINITY, |f| f.rms / f.p)
    }

    /// Places sample j by `line`, moving j - 1 back a frame when that fits both better.
    fn place(&mut self, j: usize, taus: &[f64], line: LineFit) {
        let kl = self.ks[j - 1];
        let k0 = ((taus[j] - line.a) / line.p).round() as i64;
        if k0 > kl {
            self.ks[j] = k0;
            return;
        }
        let r = |tau: f64, k: i64| tau - line.at(k);
        let cost_keep = r(taus[j - 1], kl).powi(2) + r(taus[j], kl + 1).powi(2);
        let movable = j >= 2 && kl - 1 > self.ks[j - 2];
        if movable && r(taus[j - 1], kl - 1).powi(2) + r(taus[j], kl).powi(2) < cost_keep {
            self.ks[j - 1] = kl - 1;
            self.ks[j] = kl;
        } else {
            self.ks[j] = kl + 1;
        }
    }

    fn refit_all(&mut self) {
        self.sums = ClockSums::default();
        for j in 0..self.ts.len() {
            if self.included[j] {
                self.sums.add(self.ks[j], self.ts[j] - self.t_ref, 1.0);
            }
        }
        self.fit = self.sums.fit();
    }

    fn trusted_fit(&self) -> Option<LineFit> {
        let fit = self.fit?;
        // Given frames are never ambiguous, whatever the jitter; a residual beyond a period says they do
        // not belong to these times.
        let max_jitter = match self.mode {
            ClockMode::Frames { .. } => FRAMES_MAX_JITTER,
            _ => self.max_jitter,
        };
        (!self.broken && fit.n >= self.min_points && fit.rms <= max_jitter * fit.p).then_some(fit)
    }

    /// Time of sample `i`: on the clock when it is trusted, else raw. A raw time already on the clock
    /// (within [`ON_CLOCK_S`]) is kept bit for bit, so exact clocks predict exactly as unconditioned.
    fn time_of(&self, i: usize, trusted: Option<LineFit>) -> f64 {
        match trusted {
            Some(fit) => {
                let t = self.t_ref + fit.at(self.ks[i]);
                if (t - self.ts[i]).abs() <= ON_CLOCK_S {
                    self.ts[i]
                } else {
                    t
                }
            }
            None => self.ts[i],
        }
    }

    fn estimate(&self) -> Option<ClockEstimate> {
        let fit = self.fit?;
        Some(ClockEstimate {
            t0: self.t_ref + fit.a,
            period: fit.p,
            rms_jitter: fit.rms,
            samples: fit.n,
            trusted: self.trusted_fit().is_some(),
        })
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Pending {
    /// Raw point.
    point: Point,
    sample: usize,
    /// Within reach of a flight change from the last accepted point.
    reachable: bool,
}

/// The local prediction of the next point from the recent accepted points.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LocalPrediction {
    distance: f64,
    threshold: f64,
    /// Noise factor sqrt(1 + h) of the extrapolation (h: its variance per unit point variance).
    inflation: f64,
    /// Speed of the local fit at the latest accepted point, m/s.
    speed: f64,
}

/// Euclidean distance of two positions, without overflow for huge (finite) coordinates.
fn distance(a: &Point, b: &Point) -> f64 {
    let d = [a.x - b.x, a.y - b.y, a.z - b.z];
    let m = d.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    if m == 0.0 || !m.is_finite() {
        return m;
    }
    m * d.iter().map(|v| (v / m).powi(2)).sum::<f64>().sqrt()
}

/// The input stage of one trajectory: validates each point, fits the steady clock, rejects outliers, and
/// keeps the accepted points on the conditioned clock.
#[derive(Debug, Clone)]
pub struct InputConditioner {
    config: ConditionerConfig,
    clock: SteadyClock,
    /// Accepted points, oldest first, on the conditioned clock.
    points: Vec<Point>,
    /// Clock sample of each accepted point.
    samples: Vec<usize>,
    /// First accepted point of the current flight segment (after the last re-anchoring).
    anchor: usize,
    pending: [Pending; MAX_PENDING],
    pending_len: usize,
    scale: [f64; SCALE_RING],
    scale_len: usize,
    scale_next: usize,
    last_raw_t: Option<f64>,
    /// The clock line `points` carry (`None`: raw times).
    applied: Option<LineFit>,
    /// Speed of the latest local fit, m/s.
    speed: f64,
    rejected: usize,
}

impl InputConditioner {
    /// A conditioner with room for `capacity` points before any buffer grows.
    pub fn new(config: ConditionerConfig, capacity: usize) -> Result<Self, InputError> {
        config.validate()?;
        Ok(Self::unchecked(config, capacity))
    }

    /// A conditioner with the default settings.
    pub fn with_capacity(capacity: usize) -> Self {
        // The default config is valid (tested in `default_config_is_valid`).
        Self::unchecked(ConditionerConfig::default(), capacity)
    }

    fn unchecked(config: ConditionerConfig, capacity: usize) -> Self {
        Self {
            config,
            clock: SteadyClock::new(capacity + MAX_PENDING + 1, &config),
            points: Vec::with_capacity(capacity),
            samples: Vec::with_capacity(capacity),
            anchor: 0,
            pending: [Pending::default(); MAX_PENDING],
            pending_len: 0,
            scale: [0.0; SCALE_RING],
            scale_len: 0,
            scale_next: 0,
            last_raw_t: None,
            applied: None,
            speed: 0.0,
            rejected: 0,
        }
    }

    /// Accepted points, oldest first, on the conditioned clock: strictly increasing times.
    pub fn points(&self) -> &[Point] {
        &self.points
    }

    /// Number of accepted points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Frame index of each accepted point relative to the trajectory's first point, as now inferred
    /// (frames inferred from timestamps may still move while the clock is young).
    pub fn frames(&self) -> impl Iterator<Item = i64> + '_ {
        self.samples.iter().map(|&s| self.clock.ks[s])
    }

    /// Points rejected as outliers so far (reinstated ones not counted).
    pub fn rejected(&self) -> usize {
        self.rejected
    }

    /// The accepted points of the current flight segment: those since the latest flight change (a
    /// bounce or a hit, seen as held points that agree with each other and not with the flight
    /// before them); all of them before the first change. What a prediction of the flight to come
    /// is fitted to: a fit across the change would follow neither flight.
    pub fn segment(&self) -> &[Point] {
        self.points.get(self.anchor..).unwrap_or(&[])
    }

    /// How many accepted points come before the current segment (0 until a flight change).
    pub fn segment_start(&self) -> usize {
        self.anchor.min(self.points.len())
    }

    /// Starts a new flight segment at the accepted point `index`: a flight change the caller saw
    /// (a bounce on a surface it knows), so that the points after it are tested against that flight
    /// alone, as after a flight change of the conditioner's own. An index at or before the current
    /// segment's start, or past the latest point, changes nothing.
    pub fn begin_segment_at(&mut self, index: usize) {
        if index > self.anchor && index < self.points.len() {
            self.anchor = index;
        }
    }

    /// The point the latest [`InputConditioner::push`] held as a false detection, at its
    /// conditioned time, when it is the only one held (as [`InputConditioner::begin_segment_with_held`]
    /// takes it).
    pub fn held(&self) -> Option<Point> {
        (self.pending_len == 1).then(|| {
            let held = self.pending[0];
            Point {
                t: self.clock.time_of(held.sample, self.applied),
                ..held.point
            }
        })
    }

    /// Takes the point the latest [`InputConditioner::push`] held as a false detection (its
    /// verdict `Outlier`) as a point of a new flight segment instead, at its conditioned time: a
    /// flight change the caller saw, as the ball going up again from a surface it knows, which the
    /// flight before cannot explain. The segment begins at the accepted point `at` (the held point
    /// itself when `at` is the number of accepted points; never before the current segment's
    /// start). Only when that point is the only one held (and within the ball's reach of the
    /// flight, `OutlierReason::FarFromFlight`); returns whether it was taken.
    pub fn begin_segment_with_held(&mut self, at: usize) -> bool {
        if self.pending_len != 1 || !self.pending[0].reachable || at > self.points.len() {
            return false;
        }
        self.anchor = at.max(self.anchor);
        self.reinstate_held(self.applied);
        true
    }

    /// The fitted clock, trusted or not; `None` before two time samples.
    pub fn clock(&self) -> Option<ClockEstimate> {
        self.clock.estimate()
    }

    /// The frame period of the trusted clock, seconds; `None` while raw times pass through.
    pub fn clock_period(&self) -> Option<f64> {
        self.clock.trusted_fit().map(|f| f.p)
    }

    /// Takes one observed point. `frame` is the camera's frame index when the client has it (all points
    /// of a trajectory with one, or none: a point without one on a trajectory with frames gets an
    /// inferred one).
    pub fn push(&mut self, frame: Option<u64>, p: Point) -> Verdict {
        if !(p.t.is_finite() && p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return Verdict::Invalid(InputError::NonFinite {
                t: p.t,
                x: p.x,
                y: p.y,
                z: p.z,
            });
        }
        if let Some(previous) = self.last_raw_t
            && p.t <= previous
        {
            return Verdict::Invalid(InputError::TimeNotIncreasing { t: p.t, previous });
        }
        if let Some(previous) = self.last_raw_t
            && p.t - previous > self.config.max_gap_s
        {
            return Verdict::Invalid(InputError::TimeGap {
                t: p.t,
                previous,
                max_gap_s: self.config.max_gap_s,
            });
        }
        if let Err(e) = self.clock.check(frame) {
            return Verdict::Invalid(e);
        }
        let sample = self.clock.observe(frame, p.t);
        self.last_raw_t = Some(p.t);
        let trusted = self.retime();
        let q = Point {
            t: self.clock.time_of(sample, trusted),
            ..p
        };
        let frame = self.clock.ks[sample];
        let missing_frames = sample
            .checked_sub(1)
            .map_or(0, |prev| (frame - self.clock.ks[prev] - 1).max(0) as u64);
        let accepted = |reinstated, retracted| Verdict::Accepted {
            t: q.t,
            frame,
            missing_frames,
            reinstated,
            retracted,
        };

        let segment = self.points.len() - self.anchor;
        let first = self.anchor == 0;
        // The trajectory's first points are tested only against what few points can tell (its second
        // point by the fastest ball's reach, the next ones by the line or quadratic through the points
        // before), and they do not enter the residual scale; after a re-anchoring (a bounce or a hit)
        // the new segment's first two points are taken as they come, as the held points that started
        // it agreed with each other.
        let min_points = if first {
            self.config.outlier_min_points
        } else {
            2
        };
        let tested = segment >= min_points;
        if segment == 0 || !(tested || first) {
            self.accept(q, sample);
            return accepted(0, 0);
        }
        if segment == 1 && self.pending_len > 0 && self.second_outvotes_first(&q, trusted) {
            // The trajectory's first point is the one off: the held point and this one agree, and
            // the ball moves slower between them than from the first point to this one.
            self.points.clear();
            self.samples.clear();
            self.rejected += 1;
            let reinstated = self.reinstate_held(trusted);
            self.accept(q, sample);
            return accepted(reinstated, 1);
        }
        let local = if segment == 1 {
            self.reach_of_second(&q)
        } else {
            match self.predict_local(&q) {
                Some(local) => local,
                None => {
                    // Degenerate window (cannot happen with increasing times): never reject blindly.
                    self.accept(q, sample);
                    return accepted(0, 0);
                }
            }
        };
        self.speed = local.speed.min(self.config.max_speed);
        if local.distance <= local.threshold {
            if tested {
                self.push_scale(local.distance / local.inflation);
            }
            let reinstated = self.reinstate_between(&q, trusted);
            self.accept(q, sample);
            return accepted(reinstated, 0);
        }

        let last_t = self.points.last().map_or(q.t, |l| l.t);
        let reach = self.config.max_speed_change * (q.t - last_t) + local.threshold;
        let reachable = segment > 1 && local.distance <= reach;
        let chained = self.pending_len > 0 && {
            let prev = &self.pending[self.pending_len - 1];
            let prev_t = self.clock.time_of(prev.sample, trusted);
            distance(&q, &prev.point)
                <= (self.speed + self.config.max_speed_change) * (q.t - prev_t)
                    + self.config.outlier_floor_m
        };
        if chained {
            let first_reachable = self.pending[0].reachable;
            if first_reachable || self.pending_len >= 2 {
                // The flight changed (bounce, hit), or the old segment is lost: start a new segment at
                // the first held point. When the old segment is the trajectory's first few points (not
                // yet tested as a flight), it is taken out: most likely a false detection opened the
                // trajectory, and if the ball really bounced that early, points from before the bounce
                // would only spoil the fits of the flight after it.
                let retracted = if first && !tested {
                    self.points.clear();
                    self.samples.clear();
                    self.rejected += segment;
                    segment
                } else {
                    self.anchor = self.points.len();
                    0
                };
                let reinstated = self.reinstate_held(trusted);
                self.accept(q, sample);
                return accepted(reinstated, retracted);
            }
        } else {
            self.pending_len = 0;
        }
        if self.pending_len == MAX_PENDING {
            self.pending.copy_within(1.., 0);
            self.pending_len -= 1;
        }
        self.pending[self.pending_len] = Pending {
            point: p,
            sample,
            reachable,
        };
        self.pending_len += 1;
        self.rejected += 1;
        Verdict::Outlier {
            reason: if reachable {
                OutlierReason::FarFromFlight
            } else {
                OutlierReason::Unreachable
            },
            distance: local.distance,
            threshold: local.threshold,
        }
    }

    /// Puts back the held points that lie on the flight through the recent points and `q` (accepted
    /// next): a point held just after a bounce whose successor still fits the old flight within its
    /// (gap-widened) threshold. Interpolating, not extrapolating, so a false detection near the flight
    /// stays out. Returns how many were put back.
    fn reinstate_between(&mut self, q: &Point, trusted: Option<LineFit>) -> usize {
        let mut reinstated = 0;
        for j in 0..self.pending_len {
            let held = self.pending[j];
            let p = Point {
                t: self.clock.time_of(held.sample, trusted),
                ..held.point
            };
            let fits = self
                .local_fit(self.window().iter().chain(std::iter::once(q)), &p)
                .is_some_and(|l| l.distance <= l.threshold);
            if fits {
                self.points.push(p);
                self.samples.push(held.sample);
                reinstated += 1;
            }
        }
        self.rejected = self.rejected.saturating_sub(reinstated);
        self.pending_len = 0;
        reinstated
    }

    /// Puts every held point back, in order, as the start of a new segment; returns how many.
    fn reinstate_held(&mut self, trusted: Option<LineFit>) -> usize {
        let reinstated = self.pending_len;
        for j in 0..reinstated {
            let held = self.pending[j];
            let t = self.clock.time_of(held.sample, trusted);
            self.points.push(Point { t, ..held.point });
            self.samples.push(held.sample);
        }
        self.rejected = self.rejected.saturating_sub(reinstated);
        self.pending_len = 0;
        reinstated
    }

    /// Appends an accepted point; held points before it can no longer be put back (order).
    fn accept(&mut self, q: Point, sample: usize) {
        self.pending_len = 0;
        self.points.push(q);
        self.samples.push(sample);
    }

    /// Puts the accepted points on the current clock (or back on raw times when it lost trust) when it
    /// moved noticeably, else only those whose frame changed; returns the clock line they now carry.
    fn retime(&mut self) -> Option<LineFit> {
        let trusted = self.clock.trusted_fit();
        let newest = self.clock.ks.last().copied().unwrap_or(0) as f64;
        let moved = match (trusted, self.applied) {
            (Some(now), Some(then)) => {
                let da = now.a - then.a;
                da.abs().max((da + (now.p - then.p) * newest).abs()) > RETIME_TOLERANCE_S
            }
            (None, None) => false,
            _ => true,
        };
        if moved {
            self.applied = trusted;
            for (p, &s) in self.points.iter_mut().zip(&self.samples) {
                p.t = self.clock.time_of(s, trusted);
            }
        } else if self.clock.dirty_from != usize::MAX {
            let from = self.clock.dirty_from;
            for (p, &s) in self.points.iter_mut().zip(&self.samples).rev() {
                if s < from {
                    break;
                }
                p.t = self.clock.time_of(s, self.applied);
            }
        }
        self.clock.dirty_from = usize::MAX;
        self.applied
    }

    fn push_scale(&mut self, r: f64) {
        self.scale[self.scale_next] = r;
        self.scale_next = (self.scale_next + 1) % SCALE_RING;
        self.scale_len = (self.scale_len + 1).min(SCALE_RING);
    }

    /// Median one-step residual distance (normalised) of recent accepted points; before there are
    /// enough, that of the assumed noise (the median of a 3D isotropic Gaussian's norm is 1.538 sigma).
    fn robust_scale(&self) -> f64 {
        if self.scale_len < SCALE_MIN {
            return 1.538 * self.config.outlier_noise_m;
        }
        let mut sorted = self.scale;
        let sorted = &mut sorted[..self.scale_len];
        sorted.sort_by(f64::total_cmp);
        sorted[self.scale_len / 2]
    }

    /// The segment's recent accepted points, oldest first.
    fn window(&self) -> &[Point] {
        let start = self
            .anchor
            .max(self.points.len().saturating_sub(self.config.outlier_window));
        &self.points[start..]
    }

    /// The test of a trajectory's second point: within the fastest ball's reach of the first (plus
    /// the floor, for noise). Its distance does not enter the residual scale.
    fn reach_of_second(&self, q: &Point) -> LocalPrediction {
        let last = self.points.last().copied().unwrap_or(*q);
        let distance = distance(q, &last);
        let dt = q.t - last.t;
        LocalPrediction {
            distance,
            threshold: self.config.max_speed * dt + self.config.outlier_floor_m,
            inflation: 1.0,
            // One point has no speed: the fastest ball's bounds what the held points may chain over.
            speed: self.config.max_speed,
        }
    }

    /// With one accepted point and held ones after it: whether `q` pairs with the latest held point
    /// (within the fastest ball's reach of it) at a lower speed than with the accepted point, so
    /// that two points of three agree and the accepted one is the false detection.
    fn second_outvotes_first(&self, q: &Point, trusted: Option<LineFit>) -> bool {
        let (Some(first), Some(held)) =
            (self.points.last(), self.pending[..self.pending_len].last())
        else {
            return false;
        };
        let held_t = self.clock.time_of(held.sample, trusted);
        let (to_held, to_first) = (q.t - held_t, q.t - first.t);
        if !(to_held > 0.0 && to_first > 0.0) {
            return false;
        }
        let from_held = distance(q, &held.point);
        from_held <= self.config.max_speed * to_held + self.config.outlier_floor_m
            && from_held / to_held < distance(q, first) / to_first
    }

    /// Extrapolation of the segment's recent points to the new point `q`.
    fn predict_local(&self, q: &Point) -> Option<LocalPrediction> {
        self.local_fit(self.window().iter(), q)
    }

    /// Least-squares polynomial in time (quadratic, or a line through two points) of `window`,
    /// evaluated at `target`'s time and compared with it.
    fn local_fit<'a>(
        &self,
        window: impl Iterator<Item = &'a Point> + Clone,
        target: &Point,
    ) -> Option<LocalPrediction> {
        let mut count = 0usize;
        let mut span = 0.0_f64;
        let mut last = None;
        for p in window.clone() {
            count += 1;
            span = span.max((p.t - target.t).abs());
            last = Some(*p);
        }
        let last = last?;
        if span.is_nan() || span <= 0.0 {
            return None;
        }
        let degree = (count - 1).min(2);
        let basis = |s: f64| -> Vector3<f64> {
            match degree {
                1 => Vector3::new(1.0, s, 0.0),
                _ => Vector3::new(1.0, s, s * s),
            }
        };
        let mut m = Matrix3::<f64>::zeros();
        let mut bx = Vector3::<f64>::zeros();
        let mut by = Vector3::<f64>::zeros();
        let mut bz = Vector3::<f64>::zeros();
        // What the dropped next power contributes: the fit's bias at s = 0 for a unit coefficient.
        let mut b_next = Vector3::<f64>::zeros();
        for p in window {
            let s = (p.t - target.t) / span;
            let v = basis(s);
            m += v * v.transpose();
            bx += v * p.x;
            by += v * p.y;
            bz += v * p.z;
            b_next += v * s.powi(degree as i32 + 1);
        }
        if degree == 1 {
            m[(2, 2)] = 1.0;
        }
        let inv = m.try_inverse()?;
        let (cx, cy, cz) = (inv * bx, inv * by, inv * bz);
        let h = inv[(0, 0)].max(0.0);
        let inflation = (1.0 + h).sqrt();
        let bias = (inv * b_next)[0].abs();
        let model = if degree == 1 {
            0.5 * self.config.max_acceleration * span * span * bias
        } else {
            self.config.max_jerk / 6.0 * span.powi(3) * bias
        };
        let predicted = Point::new(target.t, cx[0], cy[0], cz[0]);
        let distance = distance(target, &predicted);
        let threshold = self
            .config
            .outlier_floor_m
            .max(self.config.outlier_scale_factor * self.robust_scale() * inflation)
            + model;
        let s_last = (last.t - target.t) / span;
        let velocity = |c: &Vector3<f64>| (c[1] + 2.0 * c[2] * s_last) / span;
        let speed = (velocity(&cx).powi(2) + velocity(&cy).powi(2) + velocity(&cz).powi(2)).sqrt();
        (distance.is_finite() && threshold.is_finite()).then_some(LocalPrediction {
            distance,
            threshold,
            inflation,
            speed: if speed.is_finite() { speed } else { 0.0 },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic test noise (splitmix64, Box-Muller): no dependency, same on every machine.
    struct Noise(u64);

    impl Noise {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            ((z >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }

        fn gauss(&mut self) -> f64 {
            let (u, v) = (self.uniform(), self.uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }
    }

    /// One observed frame of a synthetic flight.
    #[derive(Debug, Clone, Copy)]
    struct Frame {
        /// Camera frame index (absolute).
        frame: u64,
        /// True time of the frame.
        t_true: f64,
        /// Observed point: jittered time, noisy position.
        p: Point,
    }

    struct FlightSpec {
        t0: f64,
        first_frame: u64,
        period: f64,
        frames: usize,
        /// Standard deviation of the timestamp jitter, seconds.
        jitter: f64,
        /// Standard deviation of the position noise per axis, metres.
        noise: f64,
        /// Probability that a frame is missing (never the first two).
        drop: f64,
        /// Bounce on z = 0 (normal restitution 0.9), else the ball flies through it.
        bounce: bool,
        seed: u64,
    }

    impl Default for FlightSpec {
        fn default() -> Self {
            Self {
                t0: 1377.8711,
                first_frame: 90_210,
                period: 1.0 / 144.0,
                frames: 120,
                jitter: 0.0,
                noise: 0.001,
                drop: 0.0,
                bounce: false,
                seed: 7,
            }
        }
    }

    /// A table-tennis-like flight (gravity and quadratic drag, 0.2 ms Euler steps) sampled on a steady
    /// camera clock, with jittered timestamps, position noise and dropped frames.
    fn flight(spec: &FlightSpec) -> Vec<Frame> {
        let mut noise = Noise(spec.seed);
        let (mut pos, mut vel): ([f64; 3], [f64; 3]) = ([0.2, -1.4, 0.35], [0.3, 5.0, 1.2]);
        let drag = 0.12;
        let h = 0.0002;
        let mut t_sim = 0.0;
        let mut out = Vec::new();
        for i in 0..spec.frames {
            let t_frame = i as f64 * spec.period;
            while t_sim + 0.5 * h < t_frame {
                let speed = (vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2]).sqrt();
                for (a, v) in vel.iter_mut().enumerate() {
                    let g = if a == 2 { -9.81 } else { 0.0 };
                    *v += h * (g - drag * speed * *v);
                }
                for a in 0..3 {
                    pos[a] += h * vel[a];
                }
                if spec.bounce && pos[2] < 0.0 && vel[2] < 0.0 {
                    pos[2] = -pos[2];
                    vel[2] *= -0.9;
                }
                t_sim += h;
            }
            let dropped = i >= 2 && noise.uniform() < spec.drop;
            let (jt, nx, ny, nz) = (noise.gauss(), noise.gauss(), noise.gauss(), noise.gauss());
            if dropped {
                continue;
            }
            let t_true = spec.t0 + t_frame;
            out.push(Frame {
                frame: spec.first_frame + i as u64,
                t_true,
                p: Point::new(
                    t_true + spec.jitter * jt,
                    pos[0] + spec.noise * nx,
                    pos[1] + spec.noise * ny,
                    pos[2] + spec.noise * nz,
                ),
            });
        }
        // Jitter must not reorder timestamps (a camera clock does not run backwards).
        for j in 1..out.len() {
            if out[j].p.t <= out[j - 1].p.t {
                out[j].p.t = out[j - 1].p.t + 1e-6;
            }
        }
        out
    }

    fn run(frames: &[Frame], with_frames: bool) -> (InputConditioner, Vec<Verdict>) {
        let mut c = InputConditioner::with_capacity(frames.len());
        let verdicts = frames
            .iter()
            .map(|f| c.push(with_frames.then_some(f.frame), f.p))
            .collect();
        (c, verdicts)
    }

    fn rms(v: impl Iterator<Item = f64>) -> f64 {
        let (mut s, mut n) = (0.0, 0.0);
        for x in v {
            s += x * x;
            n += 1.0;
        }
        (s / n).sqrt()
    }

    fn assert_strictly_increasing(points: &[Point]) {
        for w in points.windows(2) {
            assert!(
                w[1].t > w[0].t,
                "times not increasing: {:?} then {:?}",
                w[0],
                w[1]
            );
        }
    }

    #[test]
    fn default_config_is_valid_and_bad_ones_are_refused() {
        assert_eq!(ConditionerConfig::default().validate(), Ok(()));
        let bad = ConditionerConfig {
            outlier_floor_m: f64::NAN,
            ..ConditionerConfig::default()
        };
        assert!(matches!(
            InputConditioner::new(bad, 8),
            Err(InputError::InvalidConfig(m)) if m.contains("outlier_floor_m")
        ));
        let bad = ConditionerConfig {
            clock_max_jitter: 0.5,
            ..ConditionerConfig::default()
        };
        assert!(InputConditioner::new(bad, 8).is_err());
    }

    #[test]
    fn clock_recovers_the_period_exactly_from_timestamps_with_gaps() {
        let spec = FlightSpec {
            noise: 0.0,
            drop: 0.25,
            ..FlightSpec::default()
        };
        let frames = flight(&spec);
        let (c, verdicts) = run(&frames, false);
        let clock = c.clock().expect("a clock");
        assert!(clock.trusted);
        assert!(
            ((clock.period - spec.period) / spec.period).abs() < 1e-9,
            "period {} vs {}",
            clock.period,
            spec.period
        );
        // Every inferred frame is the true one, relative to the first; the gaps are counted once the
        // clock has settled (verdicts of the first points carry the young clock's guess).
        assert!(
            verdicts
                .iter()
                .all(|v| matches!(v, Verdict::Accepted { .. }))
        );
        let truth: Vec<i64> = frames
            .iter()
            .map(|f| (f.frame - spec.first_frame) as i64)
            .collect();
        assert_eq!(c.frames().collect::<Vec<_>>(), truth);
        let missing: u64 = verdicts[BOOTSTRAP_SAMPLES..]
            .iter()
            .map(|v| match v {
                Verdict::Accepted { missing_frames, .. } => *missing_frames,
                _ => 0,
            })
            .sum();
        let expected = truth[truth.len() - 1]
            - truth[BOOTSTRAP_SAMPLES - 1]
            - (truth.len() - BOOTSTRAP_SAMPLES) as i64;
        assert_eq!(missing as i64, expected);
        assert!(missing > 10, "the flight has gaps: {missing}");
        assert_eq!(c.len(), frames.len());
    }

    #[test]
    fn clock_recovers_the_period_within_1e6_with_microsecond_jitter() {
        for with_frames in [false, true] {
            let spec = FlightSpec {
                jitter: 2e-6,
                frames: 200,
                drop: 0.1,
                ..FlightSpec::default()
            };
            let (c, _) = run(&flight(&spec), with_frames);
            let clock = c.clock().expect("a clock");
            let rel = ((clock.period - spec.period) / spec.period).abs();
            assert!(
                rel < 1e-6,
                "with_frames={with_frames}: relative error {rel}"
            );
            assert_eq!(c.clock_period(), Some(clock.period));
        }
    }

    /// With millisecond jitter the period is only as good as statistics allow (its standard error is
    /// jitter * sqrt(12 / n^3) frames), and the conditioned times are several times closer to the truth
    /// than the raw ones.
    #[test]
    fn conditioned_times_cut_millisecond_jitter() {
        for (with_frames, jitter) in [(true, 0.001), (false, 0.0007)] {
            let mut gains = Vec::new();
            for seed in 1..=20 {
                let spec = FlightSpec {
                    jitter,
                    frames: 150,
                    drop: 0.05,
                    seed,
                    ..FlightSpec::default()
                };
                let frames = flight(&spec);
                let (c, verdicts) = run(&frames, with_frames);
                assert!(
                    verdicts
                        .iter()
                        .all(|v| matches!(v, Verdict::Accepted { .. }))
                );
                let clock = c.clock().expect("a clock");
                assert!(clock.trusted, "seed {seed}: {clock:?}");
                let n = frames.len() as f64;
                let se = jitter * (12.0 / (n * n * n)).sqrt();
                assert!(
                    (clock.period - spec.period).abs() < 5.0 * se,
                    "seed {seed}: period {} vs {} (se {se})",
                    clock.period,
                    spec.period
                );
                assert!(
                    (clock.rms_jitter - jitter).abs() < 0.3 * jitter,
                    "seed {seed}: rms {} vs {jitter}",
                    clock.rms_jitter
                );
                let raw = rms(frames.iter().map(|f| f.p.t - f.t_true));
                let conditioned = rms(frames.iter().zip(c.points()).map(|(f, p)| p.t - f.t_true));
                gains.push(raw / conditioned);
                assert_strictly_increasing(c.points());
            }
            // A line through n jittered times is off by jitter * sqrt(2 / n) RMS: a gain of about 8 at
            // ~140 frames, spread widely from seed to seed. Measured over these 20 seeds (the same noise
            // draws, scaled, in both modes): median 8.6, worst 3.2, frames given or inferred alike.
            gains.sort_by(f64::total_cmp);
            let (median, worst) = (gains[gains.len() / 2], gains[0]);
            assert!(
                median > 6.0 && worst > 2.5,
                "with_frames={with_frames}: gains {gains:?}"
            );
        }
    }

    #[test]
    fn an_exact_clock_keeps_its_times_bit_for_bit() {
        // 220 Hz from t = 1000 s, as `start + i * dt` (rounded), with and without frames.
        for with_frames in [false, true] {
            let mut c = InputConditioner::with_capacity(64);
            let points: Vec<Point> = (0..60)
                .map(|i| Point::new(1000.0 + i as f64 * (1.0 / 220.0), 0.1 * i as f64, 0.0, 1.0))
                .collect();
            for (i, p) in points.iter().enumerate() {
                let v = c.push(with_frames.then_some(i as u64), *p);
                assert!(
                    matches!(v, Verdict::Accepted { t, .. } if t == p.t),
                    "{i}: {v:?}"
                );
            }
            assert!(c.clock_period().is_some());
            assert_eq!(c.points(), &points[..]);
        }
    }

    #[test]
    fn raw_times_pass_through_until_the_clock_is_trusted() {
        let spec = FlightSpec {
            jitter: 0.0005,
            ..FlightSpec::default()
        };
        let frames = flight(&spec);
        let mut c = InputConditioner::with_capacity(16);
        for (i, f) in frames.iter().take(12).enumerate() {
            let v = c.push(None, f.p);
            let Verdict::Accepted { t, .. } = v else {
                panic!("{v:?}");
            };
            if i + 1 < ConditionerConfig::default().clock_min_points {
                assert_eq!(t, f.p.t, "point {i} passes through");
                assert_eq!(c.clock_period(), None);
            } else {
                assert_ne!(t, f.p.t, "point {i} is on the clock");
                assert!(c.clock_period().is_some());
            }
        }
        assert_strictly_increasing(c.points());
    }

    #[test]
    fn a_clock_that_is_not_steady_is_not_trusted() {
        // Without frames: times drawn at random within each 10 ms frame, a residual RMS of 0.29 periods
        // (over the 0.15 limit).
        let mut noise = Noise(3);
        let mut c = InputConditioner::with_capacity(64);
        for i in 0..60 {
            let t = 10.0 + (i as f64 + noise.uniform()) * 0.01;
            let v = c.push(None, Point::new(t, 0.01 * i as f64, 0.0, 1.0));
            assert!(
                matches!(v, Verdict::Accepted { t: tc, .. } if tc == t),
                "{v:?}"
            );
        }
        assert_eq!(c.clock_period(), None);
        assert!(c.clock().is_some_and(|k| !k.trusted));
        // With frames that do not belong to the times (frame i * i at a steady 10 ms).
        let mut c = InputConditioner::with_capacity(64);
        for i in 0..60u64 {
            let t = 10.0 + i as f64 * 0.01;
            let v = c.push(Some(i * i), Point::new(t, 0.01 * i as f64, 0.0, 1.0));
            assert!(
                matches!(v, Verdict::Accepted { t: tc, .. } if tc == t),
                "{v:?}"
            );
        }
        assert_eq!(c.clock_period(), None);
    }

    #[test]
    fn given_frames_are_trusted_through_large_jitter() {
        // 0.3 periods of jitter: too much to infer frames, harmless with them.
        let spec = FlightSpec {
            jitter: 0.3 / 144.0,
            frames: 200,
            ..FlightSpec::default()
        };
        let frames = flight(&spec);
        let (c, _) = run(&frames, true);
        assert!(c.clock_period().is_some());
        let raw = rms(frames.iter().map(|f| f.p.t - f.t_true));
        let conditioned = rms(frames.iter().zip(c.points()).map(|(f, p)| p.t - f.t_true));
        assert!(
            raw / conditioned > 4.0,
            "raw {raw} conditioned {conditioned}"
        );
        let (c, _) = run(&frames, false);
        assert_eq!(c.clock_period(), None);
    }

    #[test]
    fn a_late_timestamp_is_put_on_its_own_frame() {
        // Frame 30 arrives 0.6 periods late: rounding puts it on frame 31, the next point corrects it.
        let spec = FlightSpec {
            noise: 0.0,
            ..FlightSpec::default()
        };
        let mut frames = flight(&spec);
        frames[30].p.t += 0.6 * spec.period;
        let (c, _) = run(&frames, false);
        let late = c.points()[30].t;
        assert!(
            (late - frames[30].t_true).abs() < 1e-9,
            "late frame at {late}, true {}",
            frames[30].t_true
        );
        assert_strictly_increasing(c.points());
    }

    #[test]
    fn an_outlier_metres_away_is_rejected_and_flagged() {
        let spec = FlightSpec {
            jitter: 0.0005,
            drop: 0.1,
            ..FlightSpec::default()
        };
        let mut frames = flight(&spec);
        let truth = frames[40].p;
        frames[40].p.x += 2.5;
        frames[40].p.z -= 1.0;
        let (c, verdicts) = run(&frames, true);
        match &verdicts[40] {
            Verdict::Outlier {
                reason,
                distance,
                threshold,
            } => {
                assert_eq!(*reason, OutlierReason::Unreachable);
                assert!((distance - 2.69).abs() < 0.02, "distance {distance}");
                assert!(*threshold < 0.1, "threshold {threshold}");
            }
            other => panic!("not rejected: {other:?}"),
        }
        for (i, v) in verdicts.iter().enumerate() {
            if i != 40 {
                assert!(
                    matches!(v, Verdict::Accepted { reinstated: 0, .. }),
                    "{i}: {v:?}"
                );
            }
        }
        assert_eq!(c.len(), frames.len() - 1);
        assert_eq!(c.rejected(), 1);
        assert!(
            c.points()
                .iter()
                .all(|p| (p.x - truth.x).abs() > 1e-12 || p.t != truth.t)
        );
        assert!(c.points().iter().all(|p| p.x < 2.0));
    }

    /// The trajectory's first points are tested too: a false detection metres away among them is
    /// rejected, or, when it opened the trajectory, taken out once the points after it agree. Only
    /// the false detection is lost, every verdict says what happened, and the accepted points are
    /// those of the clean flight without it.
    #[test]
    fn a_false_detection_among_the_first_points_does_not_open_the_flight() {
        let clean = flight(&FlightSpec::default());
        for at in 0..5 {
            for (dx, dz) in [(2.5, -1.0), (-40.0, 7.0), (1e4, 0.0)] {
                let mut frames = clean.clone();
                frames[at].p.x += dx;
                frames[at].p.z += dz;
                let (c, verdicts) = run(&frames, true);
                let retracted: usize = verdicts
                    .iter()
                    .map(|v| match v {
                        Verdict::Accepted { retracted, .. } => *retracted,
                        _ => 0,
                    })
                    .sum();
                let outlier = matches!(verdicts[at], Verdict::Outlier { .. });
                assert!(
                    outlier || retracted == 1,
                    "point {at} off by ({dx}, {dz}): {:?}",
                    &verdicts[..8]
                );
                let want: Vec<f64> = clean
                    .iter()
                    .enumerate()
                    .filter(|&(i, _)| i != at)
                    .map(|(_, f)| f.p.x)
                    .collect();
                let got: Vec<f64> = c.points().iter().map(|p| p.x).collect();
                assert_eq!(got, want, "point {at} off by ({dx}, {dz})");
                assert_eq!(c.rejected(), 1, "point {at} off by ({dx}, {dz})");
                assert_eq!(c.len() + c.rejected(), frames.len());
            }
        }
    }

    /// A point seconds after the previous one is refused with a reason, and so is every later point
    /// on that trajectory (the ball was lost), while the points before stay as they were.
    #[test]
    fn a_gap_longer_than_a_flight_is_refused() {
        let frames = flight(&FlightSpec::default());
        let mut c = InputConditioner::with_capacity(64);
        for f in &frames[..30] {
            assert!(matches!(c.push(None, f.p), Verdict::Accepted { .. }));
        }
        let before: Vec<Point> = c.points().to_vec();
        let late = Point {
            t: frames[29].p.t + 2.5,
            ..frames[30].p
        };
        match c.push(None, late) {
            Verdict::Invalid(e @ InputError::TimeGap { .. }) => {
                let msg = e.to_string();
                assert!(msg.contains("start a new trajectory"), "{msg}");
            }
            other => panic!("a 2.5 s gap was not refused: {other:?}"),
        }
        let later = Point {
            t: late.t + 0.01,
            ..late
        };
        assert!(matches!(
            c.push(None, later),
            Verdict::Invalid(InputError::TimeGap { .. })
        ));
        assert_eq!(c.points(), &before[..]);
        // Within the limit a gap is missing frames, as before.
        let near = Point {
            t: frames[29].p.t + 0.2,
            ..frames[30].p
        };
        assert!(!matches!(c.push(None, near), Verdict::Invalid(_)));
    }

    #[test]
    fn a_false_detection_near_the_flight_stays_out() {
        // 25 cm off the flight: within reach of a bounce, so held, but the next points agree with the
        // old flight and the held one does not lie on it.
        let frames = flight(&FlightSpec::default());
        let mut c = InputConditioner::with_capacity(frames.len());
        for (i, f) in frames.iter().enumerate() {
            let p = if i == 50 {
                Point {
                    z: f.p.z + 0.25,
                    ..f.p
                }
            } else {
                f.p
            };
            let v = c.push(None, p);
            if i == 50 {
                assert!(
                    matches!(v, Verdict::Outlier { reason: OutlierReason::FarFromFlight, distance, .. } if (distance - 0.25).abs() < 0.02),
                    "{v:?}"
                );
            } else {
                assert!(
                    matches!(v, Verdict::Accepted { reinstated: 0, .. }),
                    "{i}: {v:?}"
                );
            }
        }
        assert_eq!(c.len(), frames.len() - 1);
        assert_eq!(c.rejected(), 1);
    }

    #[test]
    fn two_false_detections_at_one_place_do_not_take_over_the_flight() {
        let frames = flight(&FlightSpec::default());
        let mut c = InputConditioner::with_capacity(frames.len());
        for (i, f) in frames.iter().enumerate() {
            let p = if i == 50 || i == 51 {
                Point::new(f.p.t, 3.0, 1.0, 2.0)
            } else {
                f.p
            };
            let v = c.push(None, p);
            if i == 50 || i == 51 {
                assert!(
                    matches!(
                        v,
                        Verdict::Outlier {
                            reason: OutlierReason::Unreachable,
                            ..
                        }
                    ),
                    "{i}: {v:?}"
                );
            } else {
                assert!(
                    matches!(v, Verdict::Accepted { reinstated: 0, .. }),
                    "{i}: {v:?}"
                );
            }
        }
        assert_eq!(c.len(), frames.len() - 2);
    }

    #[test]
    fn a_bounce_is_not_rejected() {
        for (with_frames, seed) in [(true, 1), (false, 2), (true, 3), (false, 4)] {
            let spec = FlightSpec {
                frames: 160,
                bounce: true,
                noise: 0.002,
                jitter: 0.0005,
                drop: 0.1,
                seed,
                ..FlightSpec::default()
            };
            let frames = flight(&spec);
            assert!(
                frames.iter().any(|f| f.p.z < 0.02),
                "the flight reaches the table"
            );
            let (c, verdicts) = run(&frames, with_frames);
            let rejected = verdicts
                .iter()
                .filter(|v| matches!(v, Verdict::Outlier { .. }))
                .count();
            let reinstated: usize = verdicts
                .iter()
                .map(|v| match v {
                    Verdict::Accepted { reinstated, .. } => *reinstated,
                    _ => 0,
                })
                .sum();
            assert!(rejected <= 1, "seed {seed}: {rejected} held");
            assert_eq!(
                rejected, reinstated,
                "seed {seed}: every held point is put back"
            );
            assert_eq!(c.len(), frames.len());
            assert_eq!(c.rejected(), 0);
            assert_strictly_increasing(c.points());
        }
    }

    /// A point the conditioner holds as a false detection can be taken, by a caller that knows
    /// better (a bounce off its surface), as the start of a new flight segment: at its conditioned
    /// time, uncounted as rejected, and the points after it tested against the new flight only.
    #[test]
    fn a_held_point_taken_as_a_flight_change_starts_a_new_segment() {
        let spec = FlightSpec {
            frames: 80,
            noise: 0.0,
            ..FlightSpec::default()
        };
        let frames = flight(&spec);
        let mut c = InputConditioner::with_capacity(frames.len());
        for f in &frames[..40] {
            assert!(matches!(
                c.push(Some(f.frame), f.p),
                Verdict::Accepted { .. }
            ));
        }
        assert!(c.held().is_none() && !c.begin_segment_with_held(40));
        // 20 cm above the flight: within a flight change's reach, far from the flight.
        let mut up = frames[40].p;
        up.z += 0.2;
        let verdict = c.push(Some(frames[40].frame), up);
        assert!(
            matches!(
                verdict,
                Verdict::Outlier {
                    reason: OutlierReason::FarFromFlight,
                    ..
                }
            ),
            "{verdict:?}"
        );
        let held = c.held().expect("held");
        assert_eq!((held.x, held.z), (up.x, up.z));
        assert!((held.t - frames[40].t_true).abs() < 1e-9);
        assert_eq!(c.rejected(), 1);
        assert!(!c.begin_segment_with_held(41), "past the held point");
        assert!(c.begin_segment_with_held(40));
        assert_eq!((c.len(), c.segment_start(), c.rejected()), (41, 40, 0));
        assert!(c.held().is_none() && !c.begin_segment_with_held(41));
        // The new flight's next points, 20 cm above the old one, are taken as its own.
        for f in &frames[41..45] {
            let mut p = f.p;
            p.z += 0.2;
            assert!(matches!(c.push(Some(f.frame), p), Verdict::Accepted { .. }));
        }
        assert_eq!((c.len(), c.segment_start()), (45, 40));
        // A false detection kilometres away (out of reach) is never taken.
        let mut far = frames[45].p;
        far.x += 5000.0;
        assert!(matches!(
            c.push(Some(frames[45].frame), far),
            Verdict::Outlier { .. }
        ));
        assert!(!c.begin_segment_with_held(45));
        assert_eq!((c.len(), c.rejected()), (45, 1));
    }

    #[test]
    fn a_hit_that_reverses_the_flight_is_accepted_after_at_most_one_held_point() {
        let frames = flight(&FlightSpec::default());
        let mut c = InputConditioner::with_capacity(frames.len());
        let pivot = frames[60].p;
        let mut held = 0;
        for (i, f) in frames.iter().enumerate() {
            // After frame 60 the ball flies back along y at twice the speed.
            let p = if i > 60 {
                Point::new(f.p.t, f.p.x, pivot.y - 2.0 * (f.p.y - pivot.y), f.p.z)
            } else {
                f.p
            };
            match c.push(None, p) {
                Verdict::Accepted { .. } => {}
                Verdict::Outlier { .. } => held += 1,
                v => panic!("{v:?}"),
            }
        }
        assert!(held <= 1, "{held} held");
        assert_eq!(c.len(), frames.len());
    }

    #[test]
    fn bad_input_is_refused_and_changes_nothing() {
        let frames = flight(&FlightSpec::default());
        let mut c = InputConditioner::with_capacity(64);
        for f in &frames[..20] {
            assert!(matches!(
                c.push(Some(f.frame), f.p),
                Verdict::Accepted { .. }
            ));
        }
        let before = c.points().to_vec();
        let clock = c.clock();
        let last = frames[19];
        let next = frames[20];
        let cases = [
            (
                Some(next.frame),
                Point {
                    x: f64::NAN,
                    ..next.p
                },
            ),
            (
                Some(next.frame),
                Point {
                    t: f64::INFINITY,
                    ..next.p
                },
            ),
            (
                Some(next.frame),
                Point {
                    z: f64::NEG_INFINITY,
                    ..next.p
                },
            ),
            (
                Some(next.frame),
                Point {
                    t: last.p.t,
                    ..next.p
                },
            ),
            (
                Some(next.frame),
                Point {
                    t: last.p.t - 1.0,
                    ..next.p
                },
            ),
            (Some(last.frame), next.p),
            (Some(last.frame - 5), next.p),
            (Some(last.frame + MAX_FRAME_GAP + 1), next.p),
        ];
        for (frame, p) in cases {
            let v = c.push(frame, p);
            assert!(matches!(v, Verdict::Invalid(_)), "{frame:?} {p:?}: {v:?}");
            assert_eq!(c.points(), &before[..]);
            assert_eq!(c.clock(), clock);
        }
        assert_eq!(
            c.push(Some(last.frame), next.p),
            Verdict::Invalid(InputError::FrameNotIncreasing {
                frame: last.frame,
                previous: last.frame
            })
        );
        assert_eq!(
            c.push(
                Some(next.frame),
                Point {
                    t: last.p.t,
                    ..next.p
                }
            ),
            Verdict::Invalid(InputError::TimeNotIncreasing {
                t: last.p.t,
                previous: last.p.t
            })
        );
        assert!(matches!(
            c.push(Some(next.frame), next.p),
            Verdict::Accepted { .. }
        ));
        // A point without a frame on a trajectory with frames gets an inferred one.
        let after = frames[22];
        let v = c.push(None, after.p);
        assert!(
            matches!(v, Verdict::Accepted { frame, missing_frames: 1, .. } if frame == (after.frame - frames[0].frame) as i64),
            "{v:?}"
        );
        // A frame on a trajectory whose first point had none is refused.
        let mut t = InputConditioner::with_capacity(4);
        assert!(matches!(
            t.push(None, frames[0].p),
            Verdict::Accepted { .. }
        ));
        assert_eq!(
            t.push(Some(3), frames[1].p),
            Verdict::Invalid(InputError::UnexpectedFrame { frame: 3 })
        );
    }

    #[test]
    fn no_allocation_below_capacity() {
        let frames = flight(&FlightSpec {
            jitter: 0.0005,
            drop: 0.1,
            ..FlightSpec::default()
        });
        let mut c = InputConditioner::with_capacity(frames.len());
        let capacities = |c: &InputConditioner| {
            [
                c.points.capacity(),
                c.samples.capacity(),
                c.clock.ts.capacity(),
                c.clock.ks.capacity(),
                c.clock.included.capacity(),
            ]
        };
        let before = capacities(&c);
        for f in &frames {
            c.push(None, f.p);
        }
        assert_eq!(c.len(), frames.len());
        assert_eq!(capacities(&c), before);
    }

    mod properties {
        use super::*;
        use proptest::prelude::*;

        fn any_value() -> impl Strategy<Value = f64> {
            prop_oneof![
                8 => -5.0..5.0f64,
                1 => Just(f64::NAN),
                1 => Just(f64::INFINITY),
                1 => -1e300..1e300f64,
            ]
        }

        proptest! {
            /// Whatever arrives, nothing panics and the accepted points stay finite with strictly
            /// increasing times.
            #[test]
            fn any_input_keeps_the_points_finite_and_increasing(
                steps in prop::collection::vec(
                    (0.0..0.05f64, any_value(), any_value(), any_value(), prop::option::of(0u64..4)),
                    0..120,
                ),
                with_frames in any::<bool>(),
            ) {
                let mut c = InputConditioner::with_capacity(8);
                let (mut t, mut frame) = (100.0, 5_000u64);
                for (dt, x, y, z, df) in steps {
                    t += dt;
                    frame += df.unwrap_or(1);
                    let f = (with_frames && df.is_some()).then_some(frame);
                    let _ = c.push(f, Point::new(t, x, y, z));
                    for w in c.points().windows(2) {
                        prop_assert!(w[1].t > w[0].t);
                    }
                    prop_assert!(c.points().iter().all(|p| p.t.is_finite() && p.x.is_finite()));
                }
            }

            /// A clean flight with jitter below a quarter period and any gaps loses no point and puts
            /// every frame where it was.
            #[test]
            fn clean_flights_lose_nothing(
                seed in 0u64..1_000,
                jitter in 0.0..0.0004f64,
                drop in 0.0..0.3f64,
                with_frames in any::<bool>(),
            ) {
                let spec = FlightSpec { jitter, drop, seed, frames: 100, ..FlightSpec::default() };
                let frames = flight(&spec);
                let (c, verdicts) = run(&frames, with_frames);
                prop_assert_eq!(c.len(), frames.len());
                let clean = verdicts.iter().all(|v| matches!(v, Verdict::Accepted { reinstated: 0, .. }));
                prop_assert!(clean, "a point was rejected: {:?}", verdicts);
                let truth: Vec<i64> = frames.iter().map(|f| (f.frame - spec.first_frame) as i64).collect();
                prop_assert_eq!(c.frames().collect::<Vec<_>>(), truth);
            }

            /// One false detection a metre or more away, anywhere in a noisy flight with gaps (its
            /// first points included): it never stays among the accepted points, and at most one real
            /// point (its neighbour among the trajectory's first two) goes with it.
            #[test]
            fn one_false_detection_never_stays(
                seed in 0u64..1_000,
                drop in 0.0..0.3f64,
                at in prop_oneof![0usize..5, 5usize..90],
                offset in (1.0..50.0f64, -1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64),
                with_frames in any::<bool>(),
            ) {
                let spec = FlightSpec { jitter: 0.0002, drop, seed, frames: 100, ..FlightSpec::default() };
                let mut frames = flight(&spec);
                let at = at.min(frames.len() - 1);
                let (size, dx, dy, dz) = offset;
                let norm = (dx * dx + dy * dy + dz * dz).sqrt().max(1e-3);
                let false_x = frames[at].p.x + size * dx / norm;
                frames[at].p.x = false_x;
                frames[at].p.y += size * dy / norm;
                frames[at].p.z += size * dz / norm;
                let (c, _) = run(&frames, with_frames);
                prop_assert!(c.points().iter().all(|p| p.x != false_x), "the false point stayed");
                let lost = frames.len() - 1 - c.len();
                prop_assert!(lost == 0 || (lost == 1 && at < 2), "{} real points lost", lost);
                prop_assert_eq!(c.len() + c.rejected(), frames.len());
            }
        }
    }
}
