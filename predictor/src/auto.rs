//! The `auto` method: every method predicts each update, and the answer is composed look-ahead by
//! look-ahead from the methods that have been forecasting best that far ahead.
//!
//! Each method m (seed-mlp, seed-fit, physics, parabola: [`AUTO_METHODS`]) has two error estimates
//! per look-ahead `LOOKAHEAD_S[k]` (50, 100, 200, 300, 400 ms): horizontal `e[H][m][k]` and vertical
//! `e[V][m][k]`. They start at the model's prior ([`AutoConstants::prior_horizontal_m`],
//! [`AutoConstants::prior_vertical_m`]: the median horizontal and vertical error of that method's
//! predicted position at the last point before the bounce, at that remaining time, on the model's
//! training flights) and follow this flight's own forecasts: every [`RECORD_EVERY_S`] the methods'
//! predicted positions at each look-ahead are kept, and once the observed flight has passed that time
//! the horizontal and vertical distances to the observed position (interpolated between the two
//! observed points around it) enter the estimates as exponentially weighted means with weight
//! [`AutoConstants::ewma_weight`] (0: the prior alone decides).
//!
//! The weights at look-ahead k are `w[m] ∝ (e_min / e[m][k])^sharpness` over the methods that produced a
//! prediction this update (large sharpness: the best one alone; 2: inverse-variance blending), for x
//! and y from the horizontal errors and for z from the vertical ones: one method may place the ball
//! over the court while another says better when it comes down. The predicted position `tau` after
//! the latest point is `sum_m w_m(tau) p_m(tau)` per axis, the weights interpolated linearly in tau
//! between look-aheads (held beyond the first and last); each method's `p_m(tau)` is its own samples
//! (quadratic interpolation between them, extrapolation past its landing).
//! The landing is where the composed flight crosses the landing plane. When one method has all the
//! weight at every look-ahead, its prediction is answered as it is.
//!
//! The shipped models use `ewma_weight` 0 and `sharpness` 1000 (chosen on their training flights:
//! every blend and every weight on the flight's own forecasts tried did worse somewhere): auto then
//! answers each look-ahead's x, y with the method of lowest horizontal prior there and its z with the
//! one of lowest vertical prior, and runs only those methods (the others too when one of them fails).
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
/// Index of physics in [`AUTO_METHODS`].
const PHYSICS: usize = 2;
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

/// Error of each method ([`AUTO_METHODS`] order) at each look-ahead ([`LOOKAHEAD_S`]), metres.
pub type MethodErrors = [[f64; LOOKAHEADS]; METHODS];
/// Index of the horizontal (x, y) and of the vertical (z) axis group.
pub const H: usize = 0;
pub const V: usize = 1;

/// Per-ball-type constants of auto (optional `[auto]` table of model.toml; the defaults below when
/// absent).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutoConstants {
    /// Prior horizontal error of each method at each look-ahead, metres: the median horizontal
    /// distance of its predicted position at the last point before the bounce to that point, that long
    /// before it, on the model's training flights.
    pub prior_horizontal_m: MethodErrors,
    /// The same for the vertical distance.
    pub prior_vertical_m: MethodErrors,
    /// Weight of each newly scored forecast in a method's running error, in [0, 1].
    pub ewma_weight: f64,
    /// Physics' error estimates are multiplied by this before the methods are compared, in (0, 1]:
    /// below 1, another method must beat physics (the most accurate method overall on both data
    /// sets) by that factor to take its place (priors from a few dozen flights are noisy).
    pub physics_margin: f64,
    /// Width of the change from one look-ahead's weights to the next one's around their midpoint,
    /// seconds (0.05 or more: linear between look-aheads).
    pub transition_s: f64,
    /// Exponent of the error ratio in the weights, >= 0 (0: equal weights; 50 or more: the best
    /// method alone).
    pub sharpness: f64,
    /// Fixed blend weights, `[horizontal, vertical][method][look-ahead]`, each look-ahead's column
    /// summing to 1 (stacking: fitted on the training flights by `balltraj calibrate-auto`). When
    /// present they replace the prior rule: a look-ahead's weights are renormalised over the methods
    /// that answered; if none of the methods with weight there answered, the prior rule decides.
    pub fixed_weights: Option<[MethodErrors; 2]>,
}

impl Default for AutoConstants {
    /// Without a calibrated prior: physics first (the most accurate method on both real data sets we
    /// have), then the seed forms, then the parabola; with the default weighting auto is then physics.
    fn default() -> Self {
        let row = |f: f64| LOOKAHEAD_S.map(|t| f * (0.002 + 0.05 * t));
        let prior = [row(1.5), row(1.5), row(1.0), row(2.0)];
        Self {
            prior_horizontal_m: prior,
            prior_vertical_m: prior,
            ewma_weight: DEFAULT_EWMA_WEIGHT,
            physics_margin: DEFAULT_PHYSICS_MARGIN,
            transition_s: DEFAULT_TRANSITION_S,
            sharpness: DEFAULT_SHARPNESS,
            fixed_weights: None,
        }
    }
}

/// Default [`AutoConstants::ewma_weight`]: 0, the prior alone. On the training flights of both shipped
/// models every weight tried (0.01, 0.02, 0.05, 0.1, 0.2) made auto worse at most remaining times
/// (this flight's earlier forecasts, made from fewer points, say little about the later ones).
pub const DEFAULT_EWMA_WEIGHT: f64 = 0.0;
/// Default [`AutoConstants::physics_margin`].
pub const DEFAULT_PHYSICS_MARGIN: f64 = 1.0;
/// Default [`AutoConstants::transition_s`].
pub const DEFAULT_TRANSITION_S: f64 = 0.02;
/// Default [`AutoConstants::sharpness`]: the best method alone per look-ahead and axis group. Chosen on
/// the training flights from {1, 2, 4, 8, 16, 32, 1000}: only this one was at least as accurate as
/// every method at every remaining time on both (horizontal and 3D medians).
pub const DEFAULT_SHARPNESS: f64 = 1000.0;

impl AutoConstants {
    /// Checks ranges; `Err((field, reason))`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        for (name, prior) in [
            ("prior_horizontal_m", &self.prior_horizontal_m),
            ("prior_vertical_m", &self.prior_vertical_m),
        ] {
            for (m, row) in prior.iter().enumerate() {
                for (k, e) in row.iter().enumerate() {
                    if !(e.is_finite() && *e > 0.0 && *e <= 1e3) {
                        return Err((
                            format!("auto.{name}[{m}][{k}]"),
                            format!("must be finite, > 0 and <= 1e3 m (got {e})"),
                        ));
                    }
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
        let pm = self.physics_margin;
        if !(pm.is_finite() && pm > 0.0 && pm <= 1.0) {
            return Err((
                "auto.physics_margin".into(),
                format!("must be in (0, 1] (got {pm})"),
            ));
        }
        let t = self.transition_s;
        if !(t.is_finite() && (0.0..=1.0).contains(&t)) {
            return Err((
                "auto.transition_s".into(),
                format!("must be in [0, 1] s (got {t})"),
            ));
        }
        let s = self.sharpness;
        if !(s.is_finite() && (0.0..=1e3).contains(&s)) {
            return Err((
                "auto.sharpness".into(),
                format!("must be finite, >= 0 and <= 1e3 (got {s})"),
            ));
        }
        if let Some(fixed) = &self.fixed_weights {
            for (table, name) in fixed.iter().zip(["weights_horizontal", "weights_vertical"]) {
                for k in 0..LOOKAHEADS {
                    let mut sum = 0.0;
                    for (m, row) in table.iter().enumerate() {
                        let w = row[k];
                        if !(w.is_finite() && (0.0..=1.0).contains(&w)) {
                            return Err((
                                format!("auto.{name}[{m}][{k}]"),
                                format!("must be in [0, 1] (got {w})"),
                            ));
                        }
                        sum += w;
                    }
                    if (sum - 1.0).abs() > 1e-3 {
                        return Err((
                            format!("auto.{name}[..][{k}]"),
                            format!("the weights of a look-ahead must sum to 1 (got {sum})"),
                        ));
                    }
                }
            }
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
    /// Running horizontal and vertical error per method per look-ahead, metres; `None` until
    /// initialised from the prior.
    error: Option<[MethodErrors; 2]>,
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
    fn errors(&mut self, c: &AutoConstants) -> &mut [MethodErrors; 2] {
        self.error
            .get_or_insert([c.prior_horizontal_m, c.prior_vertical_m])
    }

    /// Scores every pending forecast whose time the observed `points` (increasing t) have reached.
    pub fn observe(&mut self, c: &AutoConstants, points: &[Point]) {
        let (Some(first), Some(last)) = (points.first(), points.last()) else {
            return;
        };
        let (first_t, last_t) = (first.t, last.t);
        let w = c.ewma_weight;
        self.errors(c);
        // Every pending record (oldest first; a later one's short look-aheads mature before an
        // earlier one's long ones), then the fully scored ones leave the ring.
        for j in 0..self.len {
            let r = &mut self.records[(self.head + j) % PENDING];
            if r.t0 + LOOKAHEAD_S[0] > last_t {
                break; // this and every later record: nothing has matured yet.
            }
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
                    let eh = (p[0] - o[0]).hypot(p[1] - o[1]);
                    let ev = (p[2] - o[2]).abs();
                    if eh.is_finite() && ev.is_finite() {
                        // Initialised at the top of `observe`.
                        if let Some(est) = self.error.as_mut() {
                            est[H][m][k] += w * (eh - est[H][m][k]);
                            est[V][m][k] += w * (ev - est[V][m][k]);
                        }
                        self.scored[m][k] += 1;
                    }
                }
            }
        }
        while self.len > 0 && self.records[self.head].pending == 0 {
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

    /// Normalised weights of the methods at each look-ahead, horizontal ([`H`]) and vertical ([`V`]);
    /// methods with `ok[m] == false` get 0. All zero when no method is ok.
    pub fn weights(&mut self, c: &AutoConstants, ok: [bool; METHODS]) -> [Weights; 2] {
        let e = *self.errors(c);
        [H, V].map(|axis| {
            let mut w = weights_of(&e[axis], c, ok);
            if let Some(fixed) = &c.fixed_weights {
                fixed_weights_into(&fixed[axis], ok, &mut w);
            }
            w
        })
    }

    /// (running horizontal error, running vertical error, scored forecasts) per method per
    /// look-ahead.
    pub fn scores(&self, c: &AutoConstants) -> [[(f64, f64, u32); LOOKAHEADS]; METHODS] {
        let e = self
            .error
            .unwrap_or([c.prior_horizontal_m, c.prior_vertical_m]);
        let mut out = [[(0.0, 0.0, 0); LOOKAHEADS]; METHODS];
        for (m, row) in out.iter_mut().enumerate() {
            for (k, v) in row.iter_mut().enumerate() {
                *v = (e[H][m][k], e[V][m][k], self.scored[m][k]);
            }
        }
        out
    }
}

/// Weights of the methods (normalised per look-ahead).
pub type Weights = [[f64; METHODS]; LOOKAHEADS];

fn weights_of(e: &MethodErrors, c: &AutoConstants, ok: [bool; METHODS]) -> Weights {
    let mut e = *e;
    for v in &mut e[PHYSICS] {
        *v *= c.physics_margin;
    }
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

/// Overwrites each look-ahead of `w` (the prior rule's weights) with `fixed`'s column renormalised over
/// the methods that answered (`ok`); a look-ahead where none of the weighted methods answered keeps
/// the prior rule's.
fn fixed_weights_into(fixed: &MethodErrors, ok: [bool; METHODS], w: &mut Weights) {
    for (k, wk) in w.iter_mut().enumerate() {
        let sum: f64 = (0..METHODS).filter(|&m| ok[m]).map(|m| fixed[m][k]).sum();
        if sum > 0.0 {
            for (m, v) in wk.iter_mut().enumerate() {
                *v = if ok[m] { fixed[m][k] / sum } else { 0.0 };
            }
        }
    }
}

/// The observed position at `t` (within the points' time span) by linear interpolation.
fn observed_at(points: &[Point], t: f64) -> [f64; 3] {
    let i = points
        .partition_point(|p| p.t < t)
        .clamp(1, points.len().max(2) - 1);
    if points.len() < 2 {
        let p = points[0];
        return [p.x, p.y, p.z];
    }
    let (a, b) = (points[i - 1], points[i]);
    let u = if b.t > a.t {
        (t - a.t) / (b.t - a.t)
    } else {
        1.0
    };
    [
        a.x + u * (b.x - a.x),
        a.y + u * (b.y - a.y),
        a.z + u * (b.z - a.z),
    ]
}

/// The weights at `tau` seconds after the latest point: those of the nearest look-ahead, changing
/// linearly over `transition` seconds around the midpoint between two look-aheads (half the gap or
/// more: linear between look-aheads), held beyond the first and the last.
pub fn weights_at(w: &Weights, tau: f64, transition: f64) -> [f64; METHODS] {
    for k in 1..LOOKAHEADS {
        let (a, b) = (LOOKAHEAD_S[k - 1], LOOKAHEAD_S[k]);
        let mid = 0.5 * (a + b);
        let half = (0.5 * transition).min(0.5 * (b - a));
        if tau <= mid + half {
            if tau <= mid - half {
                return w[k - 1];
            }
            let u = (tau - (mid - half)) / (2.0 * half);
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
    w: &[Weights; 2],
    transition: f64,
    last: &Point,
    opts: &crate::PredictOptions,
    out: &mut crate::Prediction,
) {
    let t0 = last.t;
    let pos = |tau: f64| -> [f64; 3] {
        let (wh, wv) = (
            weights_at(&w[H], tau, transition),
            weights_at(&w[V], tau, transition),
        );
        let mut p = [0.0; 3];
        for (m, pred) in preds.iter().enumerate() {
            if (wh[m] > 0.0 || wv[m] > 0.0)
                && let Some(q) = position_at(&pred.samples, t0, opts.step, tau)
            {
                p[0] += wh[m] * q[0];
                p[1] += wh[m] * q[1];
                p[2] += wv[m] * q[2];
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
        if j.is_multiple_of(sub) {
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
            uncertainty: None,
        });
    }
    let wt = weights_at(&w[H], landing_t.unwrap_or(opts.horizon), transition);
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
            prior_horizontal_m: [[0.01; LOOKAHEADS]; METHODS],
            prior_vertical_m: [[0.01; LOOKAHEADS]; METHODS],
            ewma_weight: ewma,
            physics_margin: 1.0,
            transition_s: 0.02,
            sharpness,
            fixed_weights: None,
        }
    }

    #[test]
    fn fixed_weights_replace_the_prior_rule_and_renormalise_over_the_methods_that_answered() {
        let mut c = consts(1e3, 0.0);
        // The prior rule alone: method 1 everywhere.
        c.prior_horizontal_m[1] = [0.001; LOOKAHEADS];
        c.prior_vertical_m[1] = [0.001; LOOKAHEADS];
        let mut h = [[0.0; LOOKAHEADS]; METHODS];
        let mut v = [[0.0; LOOKAHEADS]; METHODS];
        for k in 0..LOOKAHEADS {
            h[2][k] = 0.6;
            h[3][k] = 0.4;
            v[0][k] = 1.0;
        }
        c.fixed_weights = Some([h, v]);
        assert!(c.validate().is_ok());
        let mut a = AutoState::default();
        let [wh, wv] = a.weights(&c, [true; METHODS]);
        for k in 0..LOOKAHEADS {
            assert_eq!(wh[k], [0.0, 0.0, 0.6, 0.4], "look-ahead {k}");
            assert_eq!(wv[k], [1.0, 0.0, 0.0, 0.0], "look-ahead {k}");
        }
        // Parabola did not answer: physics takes its share. Seed did not answer: no weighted method
        // is left for the vertical, so the prior rule decides there (method 1).
        let [wh, wv] = a.weights(&c, [false, true, true, false]);
        for k in 0..LOOKAHEADS {
            assert_eq!(wh[k], [0.0, 0.0, 1.0, 0.0], "look-ahead {k}");
            assert_eq!(wv[k], [0.0, 1.0, 0.0, 0.0], "look-ahead {k}");
        }
        // A column that does not sum to 1 is refused.
        let mut bad = c;
        if let Some(f) = bad.fixed_weights.as_mut() {
            f[0][3][2] = 0.1;
        }
        let (field, _) = bad.validate().unwrap_err();
        assert_eq!(field, "auto.weights_horizontal[..][2]");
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
        assert!(
            a.weights(&c, ok)
                .iter()
                .flatten()
                .flatten()
                .all(|&w| (w - 0.25).abs() < 1e-12)
        );
        let pts = observed(100);
        for n in 1..=pts.len() {
            let last = pts[n - 1];
            a.observe(&c, &pts[..n]);
            if a.wants_record(last.t) {
                // Method 2 forecasts exactly, method 3 5 cm high, the others 2 cm high; method 1
                // is 1 cm off sideways, method 3 2 cm, method 0 3 cm.
                a.record(last.t, |m, k| {
                    let t = last.t + LOOKAHEAD_S[k];
                    let (side, up) = [(0.03, 0.02), (0.01, 0.02), (0.0, 0.0), (0.02, 0.05)][m];
                    Some([t, side, 1.0 - t + up])
                });
            }
        }
        let s = a.scores(&c);
        for k in 0..LOOKAHEADS {
            assert!(s[2][k].2 > 0, "look-ahead {k} scored");
            assert!(
                s[2][k].1 < s[0][k].1 && s[0][k].1 < s[3][k].1,
                "vertical {s:?}"
            );
            assert!(
                s[2][k].0 < s[1][k].0 && s[1][k].0 < s[0][k].0,
                "horizontal {s:?}"
            );
        }
        // 0.99 s of flight: at 50 ms dozens of scores, the running errors are near the truth.
        assert!(
            s[3][0].2 >= 40 && (s[3][0].1 - 0.05).abs() < 1e-3,
            "{:?}",
            s[3][0]
        );
        assert!((s[1][0].0 - 0.01).abs() < 1e-3, "{:?}", s[1][0]);
        assert!(s[2][0].0 < 1e-3 && s[2][0].1 < 1e-3, "{:?}", s[2][0]);
        let [wh, wv] = a.weights(&c, ok);
        for (h, v) in wh.iter().zip(&wv) {
            assert!(h[2] > 0.9 && h[0] < h[1], "{h:?}");
            assert!(v[2] > 0.9 && v[3] < v[0], "{v:?}");
            assert!((h.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
        // A method that did not predict this update gets no weight; the horizontal and the vertical
        // weights then follow different methods.
        let [wh, wv] = a.weights(&c, [true, true, false, true]);
        assert!(
            wh.iter().all(|w| w[2] == 0.0 && w[1] > w[0] && w[1] > w[3]),
            "{wh:?}"
        );
        assert!(wv.iter().all(|w| w[2] == 0.0 && w[0] > w[3]), "{wv:?}");
        // Large sharpness: the best one alone.
        let w = a.weights(&consts(1e3, 0.2), ok);
        assert!(
            w.iter().flatten().all(|wk| wk == &[0.0, 0.0, 1.0, 0.0]),
            "{w:?}"
        );
        assert_eq!(
            a.weights(&c, [false; METHODS]),
            [[[0.0; METHODS]; LOOKAHEADS]; 2]
        );
    }

    #[test]
    fn with_ewma_weight_zero_the_prior_alone_decides_and_forecasts_before_the_points_are_dropped() {
        let mut c = consts(1e3, 0.0);
        c.prior_horizontal_m[1] = [0.001; LOOKAHEADS];
        c.prior_vertical_m[1] = [0.001; LOOKAHEADS];
        let mut a = AutoState::default();
        // A forecast made before the first observed point is dropped unscored.
        a.record(-1.0, |_, _| Some([9.0, 9.0, 9.0]));
        let pts = observed(60);
        a.observe(&c, &pts);
        assert!(a.scores(&c).iter().flatten().all(|s| s.2 == 0));
        for n in 20..=pts.len() {
            a.observe(&c, &pts[..n]);
            a.record(pts[n - 1].t, |m, _| (m != 1).then_some([0.0; 3]));
        }
        let w = a.weights(&c, [true; METHODS]);
        assert!(w.iter().flatten().all(|wk| wk[1] == 1.0), "{w:?}");
        assert_eq!(
            a.scores(&c)[1][0],
            (0.001, 0.001, 0),
            "method 1 made no forecast"
        );
        assert!(a.scores(&c)[0][0].2 > 0);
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
        assert_eq!(weights_at(&w, 0.0, 0.02), w[0]);
        assert_eq!(weights_at(&w, 1.0, 0.02), w[4]);
        // Linear between look-aheads with a wide transition.
        let mid = weights_at(&w, 0.25, 1.0);
        assert!(
            (mid[0] - 0.625).abs() < 1e-12 && (mid[1] - 0.375).abs() < 1e-12,
            "{mid:?}"
        );
        // A narrow one: the nearest look-ahead's, changing only around the midpoint (0.25 s).
        assert_eq!(weights_at(&w, 0.23, 0.02), w[2]);
        assert_eq!(weights_at(&w, 0.27, 0.02), w[3]);
        let mid = weights_at(&w, 0.255, 0.02);
        assert!((mid[0] - (0.5 + 0.75 * 0.25)).abs() < 1e-12, "{mid:?}");
    }

    #[test]
    fn the_composed_flight_blends_positions_and_lands_where_the_blend_crosses() {
        let opts = PredictOptions {
            method: Method::Auto,
            landing_z: 0.0,
            step: 0.005,
            horizon: 2.0,
            ..PredictOptions::default()
        };
        let last = Point::new(1.0, 0.0, 0.0, 1.0);
        // Method 0 flies along +x, method 1 along +y, both fall at 2 m/s (land at 0.5 s).
        let line = |vx: f64, vy: f64| {
            let mut p = Prediction::default();
            for j in 1..=100 {
                let tau = j as f64 * 0.005;
                p.samples
                    .push(Point::new(1.0 + tau, vx * tau, vy * tau, 1.0 - 2.0 * tau));
            }
            p.method = if vx > 0.0 {
                Method::Physics
            } else {
                Method::SeedMlp
            };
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
        compose(&preds, &[w, w], 0.02, &last, &opts, &mut out);
        let l = out.landing.expect("lands");
        assert!((l.time_to_landing - 0.5).abs() < 1e-9, "{l:?}");
        assert!(
            (l.point.x - 0.375).abs() < 1e-9 && (l.point.y - 0.125).abs() < 1e-9,
            "{l:?}"
        );
        assert_eq!(
            out.samples.len(),
            100,
            "99 samples before the landing, then the landing"
        );
        let s = out.samples[9]; // tau = 0.05
        assert!(
            (s.t - 1.05).abs() < 1e-12 && (s.x - 0.0375).abs() < 1e-12 && (s.z - 0.9).abs() < 1e-12
        );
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
            assert!(
                (p[0] - q(tau)).abs() < 1e-9,
                "tau {tau}: {} vs {}",
                p[0],
                q(tau)
            );
        }
        assert_eq!(position_at(&[], 5.0, 0.01, 0.1), None);
        assert_eq!(
            position_at(&s[..1], 5.0, 0.01, 0.1),
            Some([s[0].x, 0.0, 0.0])
        );
    }
}
