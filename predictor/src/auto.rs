//! The `auto` method: every method predicts each update, and the answer is composed look-ahead by
//! look-ahead from the methods that have been forecasting best that far ahead.
//!
//! Each method m (seed-mlp, seed-fit, physics, parabola: [`AUTO_METHODS`]) has an error estimate
//! `e[m][k]` per look-ahead `LOOKAHEAD_S[k]` (50, 100, 200, 300, 400 ms). It starts at the model's
//! prior ([`AutoConstants::prior_error_m`]: the median 3D error of that method at that remaining time
//! on the model's training flights) and follows this flight's own forecasts: every
//! [`RECORD_EVERY_S`] the methods' predicted positions at each look-ahead are kept, and once the
//! observed flight has passed that time the 3D distance to the observed position (interpolated between
//! the two observed points around it) enters `e[m][k]` as an exponentially weighted mean with weight
//! [`AutoConstants::ewma_weight`] (0: the prior alone decides).
//!
//! The weights at look-ahead k are `w[m] ∝ (e_min / e[m][k])^sharpness` over the methods that produced a
//! prediction this update (large sharpness: the best one alone; 2: inverse-variance blending).
//! The predicted position `tau` after the latest point is `sum_m w_m(tau) p_m(tau)`, the weights
//! interpolated linearly in tau between look-aheads (held beyond the first and last); each method's
//! `p_m(tau)` is its own samples (quadratic interpolation between them, extrapolation past its landing).
//! The landing is where the composed flight crosses the landing plane. When one method has all the
//! weight at every look-ahead, its prediction is answered as it is.
//!
//! Fixed-size state: no allocation per update.
use crate::types::Point;

/// Methods auto runs, in the order of [`AutoConstants::prior_error_m`]'s rows.
pub const AUTO_METHODS: [crate::Method; 4] = [
    crate::Method::SeedMlp,
    crate::Method::SeedFit,
    crate::Method::Physics,
    crate::Method::Parabola,
];
/// Number of methods auto combines.
pub const METHODS: usize = AUTO_METHODS.len();
/// Look-aheads the forecasts are scored at, seconds (the remaining times of the accuracy metric).
pub const LOOKAHEAD_S: [f64; 5] = [0.05, 0.1, 0.2, 0.3, 0.4];
/// Number of look-aheads.
pub const LOOKAHEADS: usize = LOOKAHEAD_S.len();
/// Forecasts are kept at most this often (seconds of flight), which bounds the pending ones.
pub const RECORD_EVERY_S: f64 = 0.02;
/// Pending forecast records (0.4 s / 0.02 s = 20, plus slack; the oldest is dropped when full).
const PENDING: usize = 24;
/// Error estimates are floored here, metres (a perfect forecast does not get infinite weight).
const MIN_ERROR_M: f64 = 1e-5;

/// Per-ball-type constants of auto (optional `[auto]` table of model.toml; the defaults below when
/// absent).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutoConstants {
    /// Prior error of each method ([`AUTO_METHODS`] order) at each look-ahead ([`LOOKAHEAD_S`]),
    /// metres: the median 3D error at that remaining time on the model's training flights.
    pub prior_error_m: [[f64; LOOKAHEADS]; METHODS],
    /// Weight of each newly scored forecast in a method's running error, in [0, 1].
    pub ewma_weight: f64,
    /// Exponent of the error ratio in the weights, >= 0 (0: equal weights).
    pub sharpness: f64,
}

impl Default for AutoConstants {
    /// Without a calibrated prior: physics first (the most accurate method on both real data sets we
    /// have), then the seed forms, then the parabola; the flight's own forecasts decide from there.
    fn default() -> Self {
        let row = |f: f64| LOOKAHEAD_S.map(|t| f * (0.002 + 0.05 * t));
        Self {
            prior_error_m: [row(1.5), row(1.5), row(1.0), row(2.0)],
            ewma_weight: DEFAULT_EWMA_WEIGHT,
            sharpness: DEFAULT_SHARPNESS,
        }
    }
}

/// Default [`AutoConstants::ewma_weight`].
pub const DEFAULT_EWMA_WEIGHT: f64 = 0.1;
/// Default [`AutoConstants::sharpness`].
pub const DEFAULT_SHARPNESS: f64 = 4.0;

impl AutoConstants {
    /// Checks ranges; `Err((field, reason))`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        for (m, row) in self.prior_error_m.iter().enumerate() {
            for (k, e) in row.iter().enumerate() {
                if !(e.is_finite() && *e > 0.0 && *e <= 1e3) {
                    return Err((
                        format!("auto.prior_error_m[{m}][{k}]"),
                        format!("must be finite, > 0 and <= 1e3 m (got {e})"),
                    ));
                }
            }
        }
        let w = self.ewma_weight;
        if !(w.is_finite() && (0.0..=1.0).contains(&w)) {
            return Err((
                "auto.ewma_weight".into(),
                format!("must be in [0, 1] (got {w})"),
            ));
        }
        let s = self.sharpness;
        if !(s.is_finite() && (0.0..=1e3).contains(&s)) {
            return Err((
                "auto.sharpness".into(),
                format!("must be finite, >= 0 and <= 1e3 (got {s})"),
            ));
        }
        Ok(())
    }
}

/// The methods' forecasts made at one update.
#[derive(Debug, Clone, Copy, Default)]
struct Record {
    t0: f64,
    pos: [[[f64; 3]; LOOKAHEADS]; METHODS],
    /// Bit `m * LOOKAHEADS + k`: forecast (m, k) exists and is not scored yet.
    pending: u32,
}

/// The auto method's state for one trajectory.
#[derive(Debug, Clone, Copy)]
pub struct AutoState {
    records: [Record; PENDING],
    head: usize,
    len: usize,
    last_record_t: f64,
    /// Running error per method per look-ahead, metres; `None` until initialised from the prior.
    error: Option<[[f64; LOOKAHEADS]; METHODS]>,
    scored: [[u32; LOOKAHEADS]; METHODS],
}

impl Default for AutoState {
    fn default() -> Self {
        Self {
            records: [Record::default(); PENDING],
            head: 0,
            len: 0,
            last_record_t: f64::NEG_INFINITY,
            error: None,
            scored: [[0; LOOKAHEADS]; METHODS],
        }
    }
}

impl AutoState {
    fn errors(&mut self, c: &AutoConstants) -> &mut [[f64; LOOKAHEADS]; METHODS] {
        self.error.get_or_insert(c.prior_error_m)
    }

    /// Scores every pending forecast whose time the observed `points` (increasing t) have reached.
    pub fn observe(&mut self, c: &AutoConstants, points: &[Point]) {
        let (Some(first), Some(last)) = (points.first(), points.last()) else {
            return;
        };
        let (first_t, last_t) = (first.t, last.t);
        let w = c.ewma_weight;
        self.errors(c);
        while self.len > 0 {
            let r = &mut self.records[self.head];
            for (k, tau) in LOOKAHEAD_S.iter().enumerate() {
                let t = r.t0 + tau;
                if t > last_t {
                    break;
                }
                let obs = (t >= first_t).then(|| observed_at(points, t));
                for m in 0..METHODS {
                    let bit = 1u32 << (m * LOOKAHEADS + k);
                    if r.pending & bit == 0 {
                        continue;
                    }
                    r.pending &= !bit;
                    let Some(o) = obs else { continue };
                    let p = r.pos[m][k];
                    let e = ((p[0] - o[0]).powi(2) + (p[1] - o[1]).powi(2) + (p[2] - o[2]).powi(2))
                        .sqrt();
                    if e.is_finite() {
                        let est = &mut self.error.as_mut().expect("initialised above")[m][k];
                        *est += w * (e - *est);
                        self.scored[m][k] += 1;
                    }
                }
            }
            if r.pending != 0 {
                break;
            }
            self.head = (self.head + 1) % PENDING;
            self.len -= 1;
        }
    }

    /// Whether the update at `t0` should keep its forecasts (at most every [`RECORD_EVERY_S`]).
    pub fn wants_record(&self, t0: f64) -> bool {
        t0 >= self.last_record_t + RECORD_EVERY_S - 1e-9
    }

    /// Keeps the forecasts of the update at `t0`: `pos(m, k)` is method m's predicted position at
    /// `t0 + LOOKAHEAD_S[k]`, `None` when it made none.
    pub fn record(&mut self, t0: f64, mut pos: impl FnMut(usize, usize) -> Option<[f64; 3]>) {
        let mut r = Record {
            t0,
            ..Record::default()
        };
        for m in 0..METHODS {
            for k in 0..LOOKAHEADS {
                if let Some(p) = pos(m, k).filter(|p| p.iter().all(|v| v.is_finite())) {
                    r.pos[m][k] = p;
                    r.pending |= 1 << (m * LOOKAHEADS + k);
                }
            }
        }
        self.last_record_t = t0;
        if r.pending == 0 {
            return;
        }
        if self.len == PENDING {
            self.head = (self.head + 1) % PENDING;
            self.len -= 1;
        }
        self.records[(self.head + self.len) % PENDING] = r;
        self.len += 1;
    }

    /// Normalised weights of the methods at each look-ahead; methods with `ok[m] == false` get 0.
    /// All zero when no method is ok.
    pub fn weights(&mut self, c: &AutoConstants, ok: [bool; METHODS]) -> [[f64; METHODS]; LOOKAHEADS] {
        let e = *self.errors(c);
        let mut w = [[0.0; METHODS]; LOOKAHEADS];
        for (k, wk) in w.iter_mut().enumerate() {
            let e_min = (0..METHODS)
                .filter(|&m| ok[m])
                .map(|m| e[m][k].max(MIN_ERROR_M))
                .fold(f64::INFINITY, f64::min);
            if !e_min.is_finite() {
                continue;
            }
            let mut sum = 0.0;
            for m in (0..METHODS).filter(|&m| ok[m]) {
                let ratio = e_min / e[m][k].max(MIN_ERROR_M);
                let v = if c.sharpness >= 50.0 {
                    // Effectively the best one alone (a tie shares).
                    if ratio >= 1.0 { 1.0 } else { 0.0 }
                } else {
                    ratio.powf(c.sharpness)
                };
                wk[m] = v;
                sum += v;
            }
            for v in wk.iter_mut() {
                *v /= sum;
            }
        }
        w
    }

    /// (running error, scored forecasts) per method per look-ahead.
    pub fn scores(&self, c: &AutoConstants) -> [[(f64, u32); LOOKAHEADS]; METHODS] {
        let e = self.error.unwrap_or(c.prior_error_m);
        let mut out = [[(0.0, 0); LOOKAHEADS]; METHODS];
        for m in 0..METHODS {
            for k in 0..LOOKAHEADS {
                out[m][k] = (e[m][k], self.scored[m][k]);
            }
        }
        out
    }
}

/// The observed position at `t` (within the points' time span) by linear interpolation.
fn observed_at(points: &[Point], t: f64) -> [f64; 3] {
    let i = points.partition_point(|p| p.t < t).clamp(1, points.len().max(2) - 1);
    if points.len() < 2 {
        let p = points[0];
        return [p.x, p.y, p.z];
    }
    let (a, b) = (points[i - 1], points[i]);
    let u = if b.t > a.t { (t - a.t) / (b.t - a.t) } else { 1.0 };
    [
        a.x + u * (b.x - a.x),
        a.y + u * (b.y - a.y),
        a.z + u * (b.z - a.z),
    ]
}

/// The weights at `tau` seconds after the latest point: linear between look-aheads, held outside.
pub fn weights_at(w: &[[f64; METHODS]; LOOKAHEADS], tau: f64) -> [f64; METHODS] {
    if tau <= LOOKAHEAD_S[0] {
        return w[0];
    }
    for k in 1..LOOKAHEADS {
        if tau <= LOOKAHEAD_S[k] {
            let u = (tau - LOOKAHEAD_S[k - 1]) / (LOOKAHEAD_S[k] - LOOKAHEAD_S[k - 1]);
            let mut out = [0.0; METHODS];
            for (m, o) in out.iter_mut().enumerate() {
                *o = w[k - 1][m] + u * (w[k][m] - w[k - 1][m]);
            }
            return out;
        }
    }
    w[LOOKAHEADS - 1]
}

/// A method's predicted position `tau` after the latest observed point (time `t0`), from its samples:
/// quadratic (Lagrange) through the three samples nearest `tau`, extrapolated before the first and
/// past the last (its landing). `None` without samples.
pub fn position_at(samples: &[Point], t0: f64, step: f64, tau: f64) -> Option<[f64; 3]> {
    let n = samples.len();
    match n {
        0 => return None,
        1 => {
            let p = samples[0];
            return Some([p.x, p.y, p.z]);
        }
        2 => {
            let (a, b) = (samples[0], samples[1]);
            let u = (t0 + tau - a.t) / (b.t - a.t);
            return Some([
                a.x + u * (b.x - a.x),
                a.y + u * (b.y - a.y),
                a.z + u * (b.z - a.z),
            ]);
        }
        _ => {}
    }
    // Sample j is at tau = (j + 1) step (the landing, last, may be closer to the one before it).
    let k = (tau / step).round() as isize - 2;
    let a = k.clamp(0, n as isize - 3) as usize;
    let (p0, p1, p2) = (samples[a], samples[a + 1], samples[a + 2]);
    if (p0.t - (t0 + tau)).abs() < 1e-12 {
        return Some([p0.x, p0.y, p0.z]);
    }
    let t = t0 + tau;
    let l0 = (t - p1.t) * (t - p2.t) / ((p0.t - p1.t) * (p0.t - p2.t));
    let l1 = (t - p0.t) * (t - p2.t) / ((p1.t - p0.t) * (p1.t - p2.t));
    let l2 = (t - p0.t) * (t - p1.t) / ((p2.t - p0.t) * (p2.t - p1.t));
    Some([
        l0 * p0.x + l1 * p1.x + l2 * p2.x,
        l0 * p0.y + l1 * p1.y + l2 * p2.y,
        l0 * p0.z + l1 * p1.z + l2 * p2.z,
    ])
}

/// The landing search of the composed flight looks at most this far apart, seconds.
const SCAN_S: f64 = 0.005;

/// Writes the composed prediction of `preds` (the methods' predictions of the update whose latest
/// point is `last`; those with weight 0 are ignored) with weights `w` into `out`: samples every
/// `opts.step` until the composed flight's first downward crossing of `z = opts.landing_z` (the
/// crossing last, as `landing`) or the horizon. `out.method`, status and constants are those of the
/// method with the most weight at the landing (at the horizon without one).
pub(crate) fn compose(
    preds: &[crate::Prediction; METHODS],
    w: &[[f64; METHODS]; LOOKAHEADS],
    last: &Point,
    opts: &crate::PredictOptions,
    out: &mut crate::Prediction,
) {
    let t0 = last.t;
    let pos = |tau: f64| -> [f64; 3] {
        let wt = weights_at(w, tau);
        let mut p = [0.0; 3];
        for (m, pred) in preds.iter().enumerate() {
            if wt[m] > 0.0 {
                if let Some(q) = position_at(&pred.samples, t0, opts.step, tau) {
                    for a in 0..3 {
                        p[a] += wt[m] * q[a];
                    }
                }
            }
        }
        p
    };
    let zl = opts.landing_z;
    let h = |tau: f64| pos(tau)[2] - zl;
    out.samples.clear();
    out.landing = None;
    let sub = (opts.step / SCAN_S).ceil().max(1.0) as u64;
    let dt = opts.step / sub as f64;
    let mut prev_tau = 0.0;
    let mut prev_h = h(0.0);
    let mut landing_t = None;
    let mut j: u64 = 1;
    loop {
        let tau = j as f64 * dt;
        if tau > opts.horizon * (1.0 + 1e-12) {
            if prev_tau < opts.horizon && prev_h > 0.0 && h(opts.horizon) <= 0.0 {
                landing_t = Some(crate::seed::refine_crossing(h, prev_tau, opts.horizon));
            }
            break;
        }
        let p = pos(tau);
        let hz = p[2] - zl;
        if prev_h > 0.0 && hz <= 0.0 {
            landing_t = Some(crate::seed::refine_crossing(h, prev_tau, tau));
            break;
        }
        if j % sub == 0 {
            out.samples.push(Point::new(t0 + tau, p[0], p[1], p[2]));
        }
        prev_tau = tau;
        prev_h = hz;
        j += 1;
    }
    if let Some(tl) = landing_t {
        let p = pos(tl);
        let point = Point::new(t0 + tl, p[0], p[1], zl);
        out.samples.push(point);
        out.landing = Some(crate::Landing {
            point,
            time_to_landing: tl,
        });
    }
    let wt = weights_at(w, landing_t.unwrap_or(opts.horizon));
    let dominant = (0..METHODS)
        .max_by(|&a, &b| wt[a].total_cmp(&wt[b]))
        .unwrap_or(0);
    let d = &preds[dominant];
    out.method = d.method;
    out.status = d.status;
    out.points_used = d.points_used;
    out.constants = d.constants;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Method, PredictOptions, Prediction};

    fn consts(sharpness: f64, ewma: f64) -> AutoConstants {
        AutoConstants {
            prior_error_m: [[0.01; LOOKAHEADS]; METHODS],
            ewma_weight: ewma,
            sharpness,
        }
    }

    /// A straight flight along x at 1 m/s, z = 1 - t, sampled every 10 ms from t = 0.
    fn observed(n: usize) -> Vec<Point> {
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.01;
                Point::new(t, t, 0.0, 1.0 - t)
            })
            .collect()
    }

    #[test]
    fn the_method_that_forecasts_this_flight_better_gains_the_weight() {
        let c = consts(2.0, 0.2);
        let mut a = AutoState::default();
        let ok = [true; METHODS];
        // The prior is equal: equal weights.
        assert!(a.weights(&c, ok).iter().flatten().all(|&w| (w - 0.25).abs() < 1e-12));
        let pts = observed(100);
        for n in 1..=pts.len() {
            let last = pts[n - 1];
            a.observe(&c, &pts[..n]);
            if a.wants_record(last.t) {
                // Method 2 forecasts exactly, method 3 5 cm high, the others 2 cm high.
                a.record(last.t, |m, k| {
                    let t = last.t + LOOKAHEAD_S[k];
                    let off = match m {
                        2 => 0.0,
                        3 => 0.05,
                        _ => 0.02,
                    };
                    Some([t, 0.0, 1.0 - t + off])
                });
            }
        }
        let s = a.scores(&c);
        for k in 0..LOOKAHEADS {
            assert!(s[2][k].1 > 0, "look-ahead {k} scored");
            assert!(s[2][k].0 < s[0][k].0 && s[0][k].0 < s[3][k].0, "{s:?}");
        }
        // 0.99 s of flight: at 50 ms dozens of scores, the running errors are near the truth.
        assert!(s[3][0].1 >= 40 && (s[3][0].0 - 0.05).abs() < 1e-3, "{:?}", s[3][0]);
        assert!(s[2][0].0 < 1e-3, "{:?}", s[2][0]);
        let w = a.weights(&c, ok);
        for wk in &w {
            assert!(wk[2] > 0.9 && wk[3] < wk[0], "{wk:?}");
            assert!((wk.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
        // A method that did not predict this update gets no weight.
        let w = a.weights(&c, [true, true, false, true]);
        assert!(w.iter().all(|wk| wk[2] == 0.0 && wk[0] > wk[3]), "{w:?}");
        // Large sharpness: the best one alone.
        let w = a.weights(&consts(1e3, 0.2), ok);
        assert!(w.iter().all(|wk| wk == &[0.0, 0.0, 1.0, 0.0]), "{w:?}");
        assert_eq!(a.weights(&c, [false; METHODS]), [[0.0; METHODS]; LOOKAHEADS]);
    }

    #[test]
    fn with_ewma_weight_zero_the_prior_alone_decides_and_forecasts_before_the_points_are_dropped() {
        let mut c = consts(1e3, 0.0);
        c.prior_error_m[1] = [0.001; LOOKAHEADS];
        let mut a = AutoState::default();
        // A forecast made before the first observed point is dropped unscored.
        a.record(-1.0, |_, _| Some([9.0, 9.0, 9.0]));
        let pts = observed(60);
        a.observe(&c, &pts);
        assert!(a.scores(&c).iter().flatten().all(|s| s.1 == 0));
        for n in 20..=pts.len() {
            a.observe(&c, &pts[..n]);
            a.record(pts[n - 1].t, |m, _| (m != 1).then_some([0.0; 3]));
        }
        let w = a.weights(&c, [true; METHODS]);
        assert!(w.iter().all(|wk| wk[1] == 1.0), "{w:?}");
        assert_eq!(a.scores(&c)[1][0], (0.001, 0), "method 1 made no forecast");
        assert!(a.scores(&c)[0][0].1 > 0);
        // Non-finite forecasts are not kept.
        let before = a.len;
        a.record(10.0, |_, _| Some([f64::NAN, 0.0, 0.0]));
        assert_eq!(a.len, before);
    }

    #[test]
    fn weights_interpolate_between_look_aheads_and_hold_outside() {
        let mut w = [[0.0; METHODS]; LOOKAHEADS];
        for (k, wk) in w.iter_mut().enumerate() {
            wk[0] = k as f64 / 4.0;
            wk[1] = 1.0 - wk[0];
        }
        assert_eq!(weights_at(&w, 0.0), w[0]);
        assert_eq!(weights_at(&w, 1.0), w[4]);
        let mid = weights_at(&w, 0.25);
        assert!((mid[0] - 0.625).abs() < 1e-12 && (mid[1] - 0.375).abs() < 1e-12, "{mid:?}");
    }

    #[test]
    fn the_composed_flight_blends_positions_and_lands_where_the_blend_crosses() {
        let opts = PredictOptions {
            method: Method::Auto,
            landing_z: 0.0,
            step: 0.005,
            horizon: 2.0,
        };
        let last = Point::new(1.0, 0.0, 0.0, 1.0);
        // Method 0 flies along +x, method 1 along +y, both fall at 2 m/s (land at 0.5 s).
        let line = |vx: f64, vy: f64| {
            let mut p = Prediction::default();
            for j in 1..=100 {
                let tau = j as f64 * 0.005;
                p.samples.push(Point::new(1.0 + tau, vx * tau, vy * tau, 1.0 - 2.0 * tau));
            }
            p.method = if vx > 0.0 { Method::Physics } else { Method::SeedMlp };
            p
        };
        let mut preds: [Prediction; METHODS] = Default::default();
        preds[0] = line(0.0, 1.0);
        preds[2] = line(1.0, 0.0);
        let mut w = [[0.0; METHODS]; LOOKAHEADS];
        for wk in &mut w {
            wk[0] = 0.25;
            wk[2] = 0.75;
        }
        let mut out = Prediction::default();
        compose(&preds, &w, &last, &opts, &mut out);
        let l = out.landing.expect("lands");
        assert!((l.time_to_landing - 0.5).abs() < 1e-9, "{l:?}");
        assert!((l.point.x - 0.375).abs() < 1e-9 && (l.point.y - 0.125).abs() < 1e-9, "{l:?}");
        assert_eq!(out.samples.len(), 100, "99 samples before the landing, then the landing");
        let s = out.samples[9]; // tau = 0.05
        assert!((s.t - 1.05).abs() < 1e-12 && (s.x - 0.0375).abs() < 1e-12 && (s.z - 0.9).abs() < 1e-12);
        assert_eq!(out.method, Method::Physics, "the one with the most weight");
    }

    #[test]
    fn position_at_is_exact_on_samples_and_quadratic_between_and_beyond() {
        let q = |t: f64| 1.0 + 2.0 * t - 4.9 * t * t;
        let s: Vec<Point> = (1..=10)
            .map(|j| {
                let tau = j as f64 * 0.01;
                Point::new(5.0 + tau, q(tau), 0.0, 0.0)
            })
            .collect();
        for tau in [0.0, 0.01, 0.035, 0.1, 0.13] {
            let p = position_at(&s, 5.0, 0.01, tau).unwrap();
            assert!((p[0] - q(tau)).abs() < 1e-9, "tau {tau}: {} vs {}", p[0], q(tau));
        }
        assert_eq!(position_at(&[], 5.0, 0.01, 0.1), None);
        assert_eq!(position_at(&s[..1], 5.0, 0.01, 0.1), Some([s[0].x, 0.0, 0.0]));
    }
}
