//! A learned correction of the rebound's horizontal velocity (`[rebound_correction]` of model.toml).
//!
//! The served bounce (`crate::rebound`) maps the predicted contact state to a rebound and flies it on.
//! Its error where a robot strikes comes mostly from the spin going in, which twenty frames measure
//! poorly, and from the contact the pre-bounce fit predicts. On training shots both show up as a
//! residual of the predicted strike crossing that depends smoothly on the predicted contact state.
//! This correction is a kernel ridge regression (the posterior mean of a Gaussian process,
//! `bounce_predict::KernelRidge`, fitted by `balltraj rebound-correction`) from that state
//! ([`FEATURE_NAMES`]) to the change of the rebound's horizontal velocity, in the contact's axes,
//! that moves the predicted crossing of the training shots onto the observed one: `dv = residual /
//! (crossing time - contact time)` (a horizontal change leaves the height, so the crossing time, as
//! it was). It is applied to the rebound velocity before the flight after the bounce, so every
//! post-bounce sample and the second landing follow it.
//!
//! A correction may also carry a second regression on the same rows (its own kernel length and
//! linear weight: [`ReboundCorrection::time`]) to the error of the crossing's *time*, truth minus
//! prediction. The served rise through `crossing_z` after the bounce came late on the table-tennis
//! shots (8 ms median by 5-fold cross-validation after 20 points), most of it a late flight before
//! the bounce. The change is applied as a shift in time along the flight's own path
//! (`rebound::shift_along_path`): every place the flight after the bounce passes through stays, so
//! the horizontal correction above still holds, and from the crossing on every time moves by the
//! regressed change.
//!
//! A model may carry several corrections, each learned from a different number of observed points
//! and given the range of updates it serves: by the number of points the trajectory has
//! ([`ReboundCorrection::points_from`], [`ReboundCorrection::points_below`]), by its observed
//! duration (the latest point's time minus the trajectory's first;
//! [`ReboundCorrection::observed_from_s`], [`ReboundCorrection::observed_below_s`]), or both (an
//! update must then be in both ranges). A session predicts at every point, and the residual after
//! twenty frames is not the residual after forty (a correction learned at twenty frames alone made
//! the crossing error 20 % worse at forty, by cross-validation). Each update is served by the
//! correction learned on updates like it. [`select`] picks the first whose ranges hold the update.
//!
//! Points are the key `balltraj rebound-correction --stages` writes: what the correction undoes
//! depends on how many points the pre-bounce fit had (the weight of its spin prior against the
//! data), and a 20-point update that spans dropped frames is still a 20-point fit. Routed by
//! duration such updates took the 30-point stage and cost 2.3 mm of median crossing error at 20
//! points by cross-validation.
//!
//! Evaluation is on the per-point hot path: fixed-size features, no allocation, one exponential
//! per training row of the one correction selected (~120 rows: about 2 µs).
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Number of features.
pub const FEATURES: usize = 15;

/// The features, in order. `side`, `fwd`, `up` are the contact's own axes
/// (`rebound::contact_axes` of the velocity going in: x to the side, y along its horizontal
/// direction, z up); positions are world axes.
pub const FEATURE_NAMES: [&str; FEATURES] = [
    "vel_in_side",
    "vel_in_fwd",
    "vel_in_up",
    "magnus_in_side",
    "magnus_in_fwd",
    "magnus_in_up",
    "vel_out_side",
    "vel_out_fwd",
    "vel_out_up",
    "drag_k",
    "contact_x",
    "contact_y",
    "lead_s",
    "heading_cos",
    "heading_sin",
];

/// Most training rows a file may carry (the evaluation costs one exponential per row).
pub const MAX_ROWS: usize = 2000;

/// Most corrections (stages) a model may carry.
pub const MAX_CORRECTIONS: usize = 16;

/// What the correction sees of one predicted bounce (world axes, SI).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectionInput {
    pub contact: Vector3<f64>,
    pub vel_in: Vector3<f64>,
    /// Magnus vector going in (magnus_k * spin), 1/s.
    pub magnus_in: Vector3<f64>,
    /// The rebound velocity before the correction.
    pub vel_out: Vector3<f64>,
    pub drag_k: f64,
    /// Contact time minus the latest observed point's time, seconds.
    pub lead_s: f64,
}

/// The feature row of `input` ([`FEATURE_NAMES`] order).
pub fn features(input: &CorrectionInput) -> [f64; FEATURES] {
    let r = crate::rebound::contact_axes(&input.vel_in);
    let (vi, mi, vo) = (r * input.vel_in, r * input.magnus_in, r * input.vel_out);
    let horizontal = input.vel_in.x.hypot(input.vel_in.y);
    let (cos, sin) = if horizontal > 0.0 {
        (input.vel_in.x / horizontal, input.vel_in.y / horizontal)
    } else {
        (0.0, 1.0)
    };
    [
        vi.x,
        vi.y,
        vi.z,
        mi.x,
        mi.y,
        mi.z,
        vo.x,
        vo.y,
        vo.z,
        input.drag_k,
        input.contact.x,
        input.contact.y,
        input.lead_s,
        cos,
        sin,
    ]
}

/// The correction as stored (`[rebound_correction]`): a kernel ridge regression on standardised
/// features, kernel `linear * a.b / d + exp(-|a - b|^2 / (2 length^2 d))`, two outputs (the side
/// and forward change of the rebound velocity, m/s, contact axes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReboundCorrection {
    /// Height (world z, m) of the crossing whose residuals the targets were made from
    /// (provenance; the correction applies to the whole post-bounce flight).
    pub crossing_z: f64,
    /// Must be [`FEATURE_NAMES`] (so a file of another feature set is refused, not misread).
    pub features: Vec<String>,
    pub mean: [f64; FEATURES],
    pub scale: [f64; FEATURES],
    pub intercept: [f64; 2],
    pub length: f64,
    pub linear: f64,
    /// The correction's norm is clipped here, m/s (the largest training target's norm: the
    /// regression is not trusted to extrapolate beyond what it was fitted on).
    pub max_norm: f64,
    /// Standardised training rows.
    pub rows: Vec<[f64; FEATURES]>,
    /// Dual coefficients, one pair per row.
    pub alpha: Vec<[f64; 2]>,
    /// The correction serves updates whose observed duration (the latest point's time minus the
    /// trajectory's first point's, seconds) is at least this; `None`: no lower bound.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub observed_from_s: Option<f64>,
    /// ... and below this; `None`: no upper bound.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub observed_below_s: Option<f64>,
    /// The correction serves updates of trajectories that have at least this many points; `None`:
    /// no lower bound.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub points_from: Option<u32>,
    /// ... and fewer than this; `None`: no upper bound.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub points_below: Option<u32>,
    /// Standard deviation of the rebound velocity's error that this correction leaves, beyond the
    /// pre-bounce fit's spread, in the contact's axes (side, forward, up), m/s: learned on the
    /// training shots' out-of-fold corrected crossings. For the updates this correction serves it
    /// replaces `[bounce] rebound_velocity_std` in the served bounce's spread. `None`: that one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_std: Option<[f64; 3]>,
    /// Factor on the pre-bounce fit's part of the served bounce's stated spread for the updates
    /// this correction serves: the correction undoes part of the fit's error (it is learned on
    /// the same chain's features), so after it the fit's spread overstates the error. Learned with
    /// `residual_std`. `None`: 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit_scale: Option<f64>,
    /// Factor on the stated time spread of the flight after the bounce for the updates this
    /// correction serves (the crossing times of intercepts after the bounce and the second
    /// landing's `time_std`): learned on the training shots' out-of-fold crossing times, after the
    /// time part, so that 90 % of them fall within the central 90 % it states. The place spread
    /// (`fit_scale`, `residual_std`) is learned on places, and the rebound's vertical velocity
    /// error, which sets most of the time spread, is hardly told apart there from the forward one.
    /// `None`: 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_spread_scale: Option<f64>,
    /// The crossing time's correction ([`TimeCorrection`]): a second kernel ridge regression on
    /// the same standardised rows, of its own kernel length and linear weight, to the change of
    /// the time the rebound rises through `crossing_z` (truth minus prediction, seconds). All
    /// five keys or none; none: the time is left as the bounce model has it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_intercept: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_length: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_linear: Option<f64>,
    /// The time change is clipped to within this, seconds (the largest training target's size).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_max_s: Option<f64>,
    /// Dual coefficients, one per row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_alpha: Option<Vec<f64>>,
}

/// The time part of a [`ReboundCorrection`], when it has one (borrowed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeCorrection<'a> {
    pub intercept: f64,
    pub length: f64,
    pub linear: f64,
    pub max_s: f64,
    pub alpha: &'a [f64],
}

/// How much of its flight an update has observed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observed {
    /// The latest point's time minus the trajectory's first point's, seconds.
    pub seconds: f64,
    /// The trajectory's points so far, the latest included.
    pub points: usize,
}

impl Observed {
    /// Nothing observed yet (for callers without corrections).
    pub const NONE: Observed = Observed {
        seconds: 0.0,
        points: 0,
    };
}

/// The correction of `corrections` that serves an update that has observed `observed` of its
/// flight: the first whose ranges hold it. `None` when none does (or the duration is not finite).
pub fn select(corrections: &[ReboundCorrection], observed: Observed) -> Option<&ReboundCorrection> {
    if !observed.seconds.is_finite() {
        return None;
    }
    corrections.iter().find(|c| c.serves(observed))
}

/// Checks every correction of a model (`validate`) and that their ranges do not overlap;
/// `Err((field, reason))`, the field indexed when there are several.
pub fn validate_all(corrections: &[ReboundCorrection]) -> Result<(), (String, String)> {
    if corrections.len() > MAX_CORRECTIONS {
        return Err((
            "rebound_correction".into(),
            format!(
                "at most {MAX_CORRECTIONS} corrections (got {})",
                corrections.len()
            ),
        ));
    }
    let indexed = |i: usize, field: String| {
        if corrections.len() > 1 {
            field.replacen("rebound_correction", &format!("rebound_correction[{i}]"), 1)
        } else {
            field
        }
    };
    for (i, c) in corrections.iter().enumerate() {
        c.validate().map_err(|(f, r)| (indexed(i, f), r))?;
    }
    for (i, a) in corrections.iter().enumerate() {
        for (j, b) in corrections.iter().enumerate().skip(i + 1) {
            let (a0, a1) = a.range();
            let (b0, b1) = b.range();
            let (p0, p1) = a.points_range();
            let (q0, q1) = b.points_range();
            // Two corrections may serve the same update only when both their ranges overlap.
            if a0 < b1 && b0 < a1 && p0 < q1 && q0 < p1 {
                let field = if b.points_from.is_some() || b.points_below.is_some() {
                    "rebound_correction.points_from"
                } else {
                    "rebound_correction.observed_from_s"
                };
                return Err((
                    indexed(j, field.into()),
                    format!(
                        "it serves updates that rebound_correction[{i}] serves too: points [{q0}, {}) and observed durations [{b0}, {b1}) s, against points [{p0}, {}) and [{a0}, {a1}) s",
                        bound_text(q1),
                        bound_text(p1)
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// An upper bound of a points range as written in messages.
fn bound_text(below: u64) -> String {
    if below == u64::MAX {
        "inf".into()
    } else {
        below.to_string()
    }
}

impl ReboundCorrection {
    /// The observed durations it serves, seconds, `[from, below)` (infinite where unbounded).
    pub fn range(&self) -> (f64, f64) {
        (
            self.observed_from_s.unwrap_or(f64::NEG_INFINITY),
            self.observed_below_s.unwrap_or(f64::INFINITY),
        )
    }

    /// The numbers of points it serves, `[from, below)` (`u64::MAX` where unbounded above).
    pub fn points_range(&self) -> (u64, u64) {
        (
            self.points_from.map_or(0, u64::from),
            self.points_below.map_or(u64::MAX, u64::from),
        )
    }

    /// Whether it serves an update that has observed `observed` of its flight.
    pub fn serves(&self, observed: Observed) -> bool {
        let (from, below) = self.range();
        let (p0, p1) = self.points_range();
        let points = observed.points as u64;
        from <= observed.seconds && observed.seconds < below && p0 <= points && points < p1
    }

    /// Checks shapes and ranges; `Err((field, reason))`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let err = |f: &str, r: String| Err((format!("rebound_correction.{f}"), r));
        for (field, v) in [
            ("observed_from_s", self.observed_from_s),
            ("observed_below_s", self.observed_below_s),
        ] {
            if let Some(v) = v
                && !v.is_finite()
            {
                return err(field, format!("must be finite when given (got {v})"));
            }
        }
        let (from, below) = self.range();
        if from >= below {
            return err(
                "observed_below_s",
                format!("must be above observed_from_s ({from} s; got {below} s)"),
            );
        }
        let (p0, p1) = self.points_range();
        if p0 >= p1 {
            return err(
                "points_below",
                format!("must be above points_from ({p0}; got {p1})"),
            );
        }
        if self.features.len() != FEATURES
            || self.features.iter().zip(FEATURE_NAMES).any(|(a, b)| a != b)
        {
            return err(
                "features",
                format!(
                    "must be {FEATURE_NAMES:?} (this build's feature set; got {:?})",
                    self.features
                ),
            );
        }
        if let Some(v) = &self.residual_std
            && let Err(r) = crate::model::validate_velocity_std("residual_std", v)
        {
            return err("residual_std", r);
        }
        if let Some(f) = self.fit_scale
            && !(f.is_finite() && (0.0..=100.0).contains(&f))
        {
            return err(
                "fit_scale",
                format!("must be finite and within [0, 100] (got {f})"),
            );
        }
        if let Some(f) = self.time_spread_scale
            && !(f.is_finite() && f > 0.0 && f <= 100.0)
        {
            return err(
                "time_spread_scale",
                format!("must be finite and within (0, 100] (got {f})"),
            );
        }
        if !self.crossing_z.is_finite() {
            return err(
                "crossing_z",
                format!("must be finite (got {})", self.crossing_z),
            );
        }
        if let Some(v) = self.mean.iter().find(|v| !v.is_finite()) {
            return err("mean", format!("must be finite (got {v})"));
        }
        if let Some(v) = self.scale.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
            return err("scale", format!("must be finite and > 0 (got {v})"));
        }
        if let Some(v) = self
            .intercept
            .iter()
            .find(|v| !(v.is_finite() && v.abs() <= 100.0))
        {
            return err(
                "intercept",
                format!("must be finite, within ±100 m/s (got {v})"),
            );
        }
        if !(self.length.is_finite() && self.length > 0.0) {
            return err(
                "length",
                format!("must be finite and > 0 (got {})", self.length),
            );
        }
        if !(self.linear.is_finite() && self.linear >= 0.0) {
            return err(
                "linear",
                format!("must be finite and >= 0 (got {})", self.linear),
            );
        }
        if !(self.max_norm.is_finite() && (0.0..=100.0).contains(&self.max_norm)) {
            return err(
                "max_norm",
                format!("must be finite, within 0-100 m/s (got {})", self.max_norm),
            );
        }
        if self.rows.is_empty() || self.rows.len() > MAX_ROWS {
            return err(
                "rows",
                format!("must have 1 to {MAX_ROWS} rows (got {})", self.rows.len()),
            );
        }
        if self.alpha.len() != self.rows.len() {
            return err(
                "alpha",
                format!(
                    "must have one pair per row ({} rows, {} pairs)",
                    self.rows.len(),
                    self.alpha.len()
                ),
            );
        }
        if let Some(v) = self.rows.iter().flatten().find(|v| !v.is_finite()) {
            return err("rows", format!("must be finite (got {v})"));
        }
        if let Some(v) = self.alpha.iter().flatten().find(|v| !v.is_finite()) {
            return err("alpha", format!("must be finite (got {v})"));
        }
        let keys = [
            self.time_intercept.is_some(),
            self.time_length.is_some(),
            self.time_linear.is_some(),
            self.time_max_s.is_some(),
            self.time_alpha.is_some(),
        ];
        if keys.iter().any(|k| *k) && !keys.iter().all(|k| *k) {
            return err(
                "time_alpha",
                "the time correction needs all of time_intercept, time_length, time_linear, time_max_s and time_alpha, or none".into(),
            );
        }
        if let Some(t) = self.time() {
            if !(t.intercept.is_finite() && t.intercept.abs() <= 1.0) {
                return err(
                    "time_intercept",
                    format!("must be finite, within ±1 s (got {})", t.intercept),
                );
            }
            if !(t.length.is_finite() && t.length > 0.0) {
                return err(
                    "time_length",
                    format!("must be finite and > 0 (got {})", t.length),
                );
            }
            if !(t.linear.is_finite() && t.linear >= 0.0) {
                return err(
                    "time_linear",
                    format!("must be finite and >= 0 (got {})", t.linear),
                );
            }
            if !(t.max_s.is_finite() && (0.0..=1.0).contains(&t.max_s)) {
                return err(
                    "time_max_s",
                    format!("must be finite, within 0-1 s (got {})", t.max_s),
                );
            }
            if t.alpha.len() != self.rows.len() {
                return err(
                    "time_alpha",
                    format!(
                        "must have one value per row ({} rows, {} values)",
                        self.rows.len(),
                        t.alpha.len()
                    ),
                );
            }
            if let Some(v) = t.alpha.iter().find(|v| !v.is_finite()) {
                return err("time_alpha", format!("must be finite (got {v})"));
            }
        }
        Ok(())
    }

    /// The time part, when the correction has all of its keys.
    pub fn time(&self) -> Option<TimeCorrection<'_>> {
        Some(TimeCorrection {
            intercept: self.time_intercept?,
            length: self.time_length?,
            linear: self.time_linear?,
            max_s: self.time_max_s?,
            alpha: self.time_alpha.as_deref()?,
        })
    }

    /// Both regressions' outputs for a feature row, in one pass over the rows (the distances are
    /// shared; each kernel has its own length and linear weight): the (side, forward) change of
    /// the rebound velocity, m/s, contact axes, and the time part's change of the crossing time,
    /// seconds (`None` without a time part), before clipping.
    pub fn regress_both(&self, f: &[f64; FEATURES]) -> ([f64; 2], Option<f64>) {
        let mut xs = [0.0; FEATURES];
        for j in 0..FEATURES {
            xs[j] = (f[j] - self.mean[j]) / self.scale[j];
        }
        let d = FEATURES as f64;
        let inv = 1.0 / (2.0 * self.length * self.length * d);
        let time = self.time();
        let time_inv = time.map_or(0.0, |t| 1.0 / (2.0 * t.length * t.length * d));
        let mut out = self.intercept;
        let mut out_t = time.map_or(0.0, |t| t.intercept);
        for (i, (row, a)) in self.rows.iter().zip(&self.alpha).enumerate() {
            let (mut dot, mut dist2) = (0.0, 0.0);
            for j in 0..FEATURES {
                dot += xs[j] * row[j];
                let e = xs[j] - row[j];
                dist2 += e * e;
            }
            let k = self.linear * dot / d + (-dist2 * inv).exp();
            out[0] += k * a[0];
            out[1] += k * a[1];
            if let Some(t) = &time {
                out_t += (t.linear * dot / d + (-dist2 * time_inv).exp()) * t.alpha[i];
            }
        }
        (out, time.map(|_| out_t))
    }

    /// The velocity regression's output for a feature row ([`ReboundCorrection::regress_both`]).
    pub fn regress(&self, f: &[f64; FEATURES]) -> [f64; 2] {
        self.regress_both(f).0
    }

    /// The time regression's output for a feature row (seconds, before clipping); `None` without a
    /// time part.
    pub fn regress_time(&self, f: &[f64; FEATURES]) -> Option<f64> {
        self.regress_both(f).1
    }

    /// What the correction changes for one predicted bounce: the rebound velocity (world axes,
    /// m/s; the regression's output clipped to `max_norm`, turned out of the contact's axes; zero
    /// when the input or the output is not finite) and the rising crossing's time (seconds,
    /// clipped to `time_max_s`; `None` without a time part or when not finite).
    pub fn changes(&self, input: &CorrectionInput) -> (Vector3<f64>, Option<f64>) {
        let f = features(input);
        if f.iter().any(|v| !v.is_finite()) {
            return (Vector3::zeros(), None);
        }
        let ([side, fwd], time) = self.regress_both(&f);
        let time = time
            .zip(self.time_max_s)
            .filter(|(t, _)| t.is_finite())
            .map(|(t, max)| t.clamp(-max, max));
        let mut dv = Vector3::new(side, fwd, 0.0);
        let n = dv.norm();
        if !n.is_finite() {
            return (Vector3::zeros(), time);
        }
        if n > self.max_norm {
            dv *= self.max_norm / n;
        }
        (
            crate::rebound::contact_axes(&input.vel_in).inverse() * dv,
            time,
        )
    }

    /// The change of the rebound velocity ([`ReboundCorrection::changes`]).
    pub fn velocity_change(&self, input: &CorrectionInput) -> Vector3<f64> {
        self.changes(input).0
    }

    /// The change of the rising crossing's time ([`ReboundCorrection::changes`]).
    pub fn time_change(&self, input: &CorrectionInput) -> Option<f64> {
        self.changes(input).1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input() -> CorrectionInput {
        CorrectionInput {
            contact: Vector3::new(0.3, 1.2, 0.02),
            vel_in: Vector3::new(0.5, -4.0, -2.0),
            magnus_in: Vector3::new(0.3, 0.0, 0.05),
            vel_out: Vector3::new(0.4, -3.5, 1.8),
            drag_k: 0.14,
            lead_s: 0.2,
        }
    }

    fn correction(alpha: [f64; 2], intercept: [f64; 2]) -> ReboundCorrection {
        ReboundCorrection {
            crossing_z: 0.25,
            features: FEATURE_NAMES.iter().map(|s| s.to_string()).collect(),
            mean: [0.0; FEATURES],
            scale: [1.0; FEATURES],
            intercept,
            length: 1.0,
            linear: 0.0,
            max_norm: 0.5,
            rows: vec![features(&input())],
            alpha: vec![alpha],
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
        }
    }

    fn seen(seconds: f64) -> Observed {
        Observed {
            seconds,
            points: 20,
        }
    }

    #[test]
    fn the_first_correction_whose_range_holds_the_observed_duration_serves_it() {
        let mut late = correction([0.1, 0.0], [0.0, 0.0]);
        late.observed_from_s = Some(0.25);
        let mut early = correction([0.2, 0.0], [0.0, 0.0]);
        early.observed_below_s = Some(0.25);
        let both = [late.clone(), early.clone()];
        assert!(validate_all(&both).is_ok());
        assert_eq!(select(&both, seen(0.3)), Some(&late));
        assert_eq!(select(&both, seen(0.25)), Some(&late));
        assert_eq!(select(&both, seen(0.1)), Some(&early));
        assert_eq!(select(&both, seen(f64::NAN)), None);
        // Only the late one: an early update gets no correction.
        assert_eq!(select(&both[..1], seen(0.1)), None);
        // Overlapping ranges are refused, naming the later correction.
        early.observed_below_s = Some(0.3);
        let e = validate_all(&[late.clone(), early]).unwrap_err();
        assert_eq!(e.0, "rebound_correction[1].observed_from_s", "{e:?}");
        late.observed_below_s = Some(0.1);
        let e = validate_all(&[late]).unwrap_err();
        assert_eq!(e.0, "rebound_correction.observed_below_s", "{e:?}");
        // A bounded number of stages.
        let many: Vec<ReboundCorrection> = (0..=MAX_CORRECTIONS)
            .map(|i| {
                let mut c = correction([0.1, 0.0], [0.0, 0.0]);
                c.observed_from_s = Some(i as f64);
                c.observed_below_s = Some(i as f64 + 1.0);
                c
            })
            .collect();
        assert!(validate_all(&many[..MAX_CORRECTIONS]).is_ok());
        assert_eq!(validate_all(&many).unwrap_err().0, "rebound_correction");
    }

    #[test]
    fn stages_by_points_serve_by_the_count_whatever_the_duration() {
        let mut early = correction([0.2, 0.0], [0.0, 0.0]);
        early.points_below = Some(25);
        let mut mid = correction([0.1, 0.0], [0.0, 0.0]);
        mid.points_from = Some(25);
        mid.points_below = Some(35);
        let mut late = correction([0.3, 0.0], [0.0, 0.0]);
        late.points_from = Some(35);
        let all = [early.clone(), mid.clone(), late.clone()];
        assert!(validate_all(&all).is_ok());
        let at = |seconds, points| Observed { seconds, points };
        // A 20-point update that spans dropped frames (as long as a 30-point one) is still early.
        assert_eq!(select(&all, at(0.24, 20)), Some(&early));
        assert_eq!(select(&all, at(0.1, 24)), Some(&early));
        assert_eq!(select(&all, at(0.1, 25)), Some(&mid));
        assert_eq!(select(&all, at(0.3, 34)), Some(&mid));
        assert_eq!(select(&all, at(0.3, 35)), Some(&late));
        assert_eq!(select(&all, at(9.0, 10_000)), Some(&late));
        // Both keys on one correction: the update must be in both ranges.
        let mut both = mid.clone();
        both.observed_below_s = Some(0.2);
        assert_eq!(select(&[both.clone()], at(0.3, 30)), None);
        assert_eq!(select(&[both.clone()], at(0.19, 30)), Some(&both));
        // Overlapping point ranges are refused, naming the later correction's field.
        let mut wide = late.clone();
        wide.points_from = Some(30);
        let e = validate_all(&[early.clone(), mid.clone(), wide]).unwrap_err();
        assert_eq!(e.0, "rebound_correction[2].points_from", "{e:?}");
        // Overlapping point ranges with disjoint durations serve different updates: accepted.
        let mut short = mid.clone();
        short.observed_below_s = Some(0.2);
        let mut long = mid.clone();
        long.observed_from_s = Some(0.2);
        assert!(validate_all(&[short, long]).is_ok());
        // An empty range is refused.
        let mut empty = mid.clone();
        empty.points_below = Some(25);
        assert_eq!(
            validate_all(&[empty]).unwrap_err().0,
            "rebound_correction.points_below"
        );
    }

    #[test]
    fn features_are_in_the_contact_axes() {
        let f = features(&input());
        // Speed and its horizontal part are kept by the rotation; the forward axis carries all of
        // the horizontal velocity going in.
        assert!(f[0].abs() < 1e-12, "{f:?}");
        assert!((f[1] - 0.5f64.hypot(4.0)).abs() < 1e-12, "{f:?}");
        assert!((f[2] + 2.0).abs() < 1e-12);
        assert!((f[13] - 0.5 / 0.5f64.hypot(4.0)).abs() < 1e-12);
        assert_eq!(f.len(), FEATURE_NAMES.len());
    }

    #[test]
    fn a_training_row_gets_its_kernel_weight_and_the_output_is_clipped_and_turned_back() {
        // At its own training row the RBF part of the kernel is 1: output = intercept + alpha.
        let c = correction([0.1, 0.2], [0.0, 0.05]);
        let out = c.regress(&features(&input()));
        assert!(
            (out[0] - 0.1).abs() < 1e-12 && (out[1] - 0.25).abs() < 1e-12,
            "{out:?}"
        );
        let dv = c.velocity_change(&input());
        // Horizontal only, norm as regressed (below max_norm), forward along the velocity going in.
        assert!(dv.z.abs() < 1e-12);
        assert!((dv.norm() - 0.1f64.hypot(0.25)).abs() < 1e-12);
        let heading = Vector3::new(0.5, -4.0, 0.0).normalize();
        assert!((dv.dot(&heading) - 0.25).abs() < 1e-12, "{dv:?}");
        let big = correction([3.0, 4.0], [0.0, 0.0]);
        assert!((big.velocity_change(&input()).norm() - 0.5).abs() < 1e-12);
    }

    #[test]
    fn validation_names_the_field() {
        let mut c = correction([0.1, 0.2], [0.0, 0.0]);
        assert!(c.validate().is_ok());
        c.features[3] = "spin".into();
        assert_eq!(c.validate().unwrap_err().0, "rebound_correction.features");
        let mut c = correction([0.1, 0.2], [0.0, 0.0]);
        c.alpha.push([0.0, 0.0]);
        assert_eq!(c.validate().unwrap_err().0, "rebound_correction.alpha");
        let mut c = correction([0.1, 0.2], [0.0, 0.0]);
        c.scale[2] = 0.0;
        assert_eq!(c.validate().unwrap_err().0, "rebound_correction.scale");
        let mut c = correction([f64::NAN, 0.2], [0.0, 0.0]);
        assert_eq!(c.validate().unwrap_err().0, "rebound_correction.alpha");
        c.alpha[0][0] = 0.0;
        c.length = 0.0;
        assert_eq!(c.validate().unwrap_err().0, "rebound_correction.length");
    }

    /// The time part: all five keys or none, each in range, one value per row; its output at
    /// its own training row is intercept + alpha, clipped to `time_max_s`.
    #[test]
    fn the_time_part_is_validated_and_clipped() {
        let mut c = correction([0.1, 0.2], [0.0, 0.0]);
        assert_eq!(c.time(), None);
        assert_eq!(c.time_change(&input()), None);
        c.time_intercept = Some(-0.004);
        assert_eq!(c.validate().unwrap_err().0, "rebound_correction.time_alpha");
        c.time_length = Some(1.0);
        c.time_linear = Some(0.0);
        c.time_max_s = Some(0.01);
        c.time_alpha = Some(vec![-0.003]);
        assert!(c.validate().is_ok());
        assert!((c.regress_time(&features(&input())).unwrap() + 0.007).abs() < 1e-12);
        assert!((c.time_change(&input()).unwrap() + 0.007).abs() < 1e-12);
        let mut big = c.clone();
        big.time_alpha = Some(vec![-0.3]);
        assert_eq!(big.time_change(&input()), Some(-0.01));
        for (field, spoil) in [
            (
                "time_intercept",
                (|c: &mut ReboundCorrection| c.time_intercept = Some(2.0))
                    as fn(&mut ReboundCorrection),
            ),
            ("time_length", |c| c.time_length = Some(0.0)),
            ("time_linear", |c| c.time_linear = Some(-1.0)),
            ("time_max_s", |c| c.time_max_s = Some(f64::NAN)),
            ("time_alpha", |c| c.time_alpha = Some(vec![0.0, 0.0])),
            ("time_alpha", |c| c.time_alpha = Some(vec![f64::INFINITY])),
            ("time_spread_scale", |c| c.time_spread_scale = Some(0.0)),
            ("time_spread_scale", |c| c.time_spread_scale = Some(-1.0)),
            ("time_spread_scale", |c| c.time_spread_scale = Some(101.0)),
            ("time_spread_scale", |c| {
                c.time_spread_scale = Some(f64::NAN)
            }),
        ] {
            let mut bad = c.clone();
            spoil(&mut bad);
            assert_eq!(
                bad.validate().unwrap_err().0,
                format!("rebound_correction.{field}")
            );
        }
        let mut nan = input();
        nan.lead_s = f64::NAN;
        assert_eq!(c.time_change(&nan), None);
        // The time spread's factor needs no time part.
        let mut scaled = correction([0.1, 0.2], [0.0, 0.0]);
        scaled.time_spread_scale = Some(0.9);
        assert!(scaled.validate().is_ok());
    }

    #[test]
    fn non_finite_input_gives_no_change() {
        let c = correction([0.1, 0.2], [0.0, 0.0]);
        let mut bad = input();
        bad.drag_k = f64::NAN;
        assert_eq!(c.velocity_change(&bad), Vector3::zeros());
    }
}
