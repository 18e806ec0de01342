//! `balltraj rebound-correction`: learns the served bounce's correction of the rebound velocity
//! (`[rebound_correction]` of model.toml, `balltraj_predictor::rebound_correction`) from training
//! shots of tt-aarinkhadpe.
//!
//! Each training shot's first `observe` points are streamed through the predictor in process as a
//! session does (the model's method, its `[bounce]` with its map and surface, the server's default
//! step and horizon, the model's own correction removed). Where the served post-bounce samples rise
//! through `crossing_z` is compared with where the recorded ball was at the data set's published
//! crossing time (the served protocol's truth, `bounce_crossing.rs`). The target is the horizontal
//! change of the rebound velocity, in the contact's axes, that moves the predicted crossing onto the
//! true one: `residual / (crossing time - contact time)`.
//!
//! The kernel ridge settings (RBF length, linear part, penalty, Huber-robust or not) are chosen by
//! leave-one-fold-out cross-validation over the training folds: each fold's shots are corrected by a
//! regression fitted on the other folds, their corrected crossings (the predicted crossing moved by
//! `dv * (crossing time - contact time)`) scored in 3D, and the setting with the lowest median error
//! wins, against the uncorrected chain's median on the same shots. The chosen setting is then
//! fitted on every training shot. No shot of another fold is read. Training-path code: it allocates.
//! It owns no CLI parsing; `render_table` and `write_table` give the TOML.
use std::path::Path;

use balltraj_predictor::Method;
use balltraj_predictor::bounce_predict::{KernelRidge, position_at, rising_crossing};
use balltraj_predictor::model::SeedModel;
use balltraj_predictor::rebound::{ReboundUncertainty, contact_axes};
use balltraj_predictor::rebound_correction::{
    FEATURE_NAMES, FEATURES, ReboundCorrection, features,
};
use nalgebra::{Rotation3, Vector3};
use serde::Serialize;

use crate::accuracy::{CoverageSample, coverage_at, percentile};
use crate::bounce_map::{served_bounce, served_bounce_params, served_setup};
use crate::crossing::{CrossingError, evaluated_shots};
use balltraj_predictor::rebound::BounceSetup;
use balltraj_predictor::{Point, PredictOptions};

/// What to learn from and which settings to try.
#[derive(Debug, Clone, PartialEq)]
pub struct ReboundCorrectionOptions {
    /// The folds (tt-aarinkhadpe `cv_fold`) whose shots are learned from: the training folds only.
    pub folds: Vec<usize>,
    /// Points of each shot streamed to the predictor (the served protocol's `--observe`).
    pub observe: usize,
    /// More numbers of points, each learned as a correction of its own ([`learn_staged`]): a
    /// session predicts at every point, and later updates need their own correction. Empty: the
    /// one correction of `observe`.
    pub stages: Vec<usize>,
    /// How the stages divide the updates between them ([`StageKey`]).
    pub stage_key: StageKey,
    /// Also learn from each training shot's updates this many points either side of the count
    /// (`observe - n ..= observe + n`; 0: the count only). Those rows train the regression but
    /// the cross-validation scores the rows at the count only.
    pub neighbours: usize,
    /// Height whose rising crossing after the bounce is scored (the protocol's `--crossing-z`).
    pub crossing_z: f64,
    /// The method whose served prediction is corrected (the bounce map's: physics).
    pub method: Method,
    /// Prediction grid and horizon (the server's defaults: 5 ms, 2 s).
    pub step: f64,
    pub horizon: f64,
    /// The grid the cross-validation searches.
    pub lengths: Vec<f64>,
    pub linears: Vec<f64>,
    pub lambdas: Vec<f64>,
    /// Clip factors ([`Setting::clip`]).
    pub clips: Vec<f64>,
    /// Also learn the crossing time's correction ([`ReboundCorrection::time`]), its own setting
    /// chosen on the same grid by the same cross-validation, on the crossing time's error.
    pub time: bool,
}

impl ReboundCorrectionOptions {
    /// The stages' numbers of points: `observe` and `stages`, in order, once each.
    pub fn stage_counts(&self) -> Vec<usize> {
        let mut counts = vec![self.observe];
        counts.extend(&self.stages);
        counts.sort_unstable();
        counts.dedup();
        counts
    }

    /// These options for the one stage of `observe` points.
    fn at_stage(&self, observe: usize) -> Self {
        ReboundCorrectionOptions {
            observe,
            stages: Vec::new(),
            ..self.clone()
        }
    }
}

impl Default for ReboundCorrectionOptions {
    fn default() -> Self {
        Self {
            folds: vec![0, 1, 2, 3],
            observe: 20,
            stages: Vec::new(),
            stage_key: StageKey::Points,
            neighbours: 0,
            crossing_z: 0.25,
            method: Method::Physics,
            step: 0.005,
            horizon: 2.0,
            lengths: vec![0.25, 0.35, 0.5, 0.7, 1.0, 2.0, 4.0],
            linears: vec![0.0, 1.0],
            lambdas: vec![0.01, 0.03, 0.1, 0.3, 1.0, 3.0],
            clips: vec![1.0, 1.5, 2.0, f64::INFINITY],
            time: true,
        }
    }
}

/// How staged corrections ([`learn_staged`]) divide the updates of a session between them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StageKey {
    /// By the trajectory's number of points: bounds halfway between consecutive stages' counts
    /// (20, 30, 40: below 25, 25 to 34, from 35). The default: a correction undoes what its
    /// number of points leaves in the pre-bounce fit.
    #[default]
    Points,
    /// By observed duration: bounds at the geometric means of consecutive stages' median
    /// durations (the first staged version; a 20-point update across dropped frames then takes
    /// the 30-point stage).
    Duration,
}

/// One training shot as the served chain (without a correction) predicts it.
#[derive(Debug, Clone)]
pub struct ShotRow {
    pub shot_id: String,
    pub fold: usize,
    pub features: [f64; FEATURES],
    /// World to the contact's axes.
    pub axes: Rotation3<f64>,
    pub predicted: Vector3<f64>,
    pub truth: Vector3<f64>,
    /// Predicted crossing time minus contact time, seconds.
    pub tau: f64,
    /// (side, forward) rebound velocity change that moves the crossing onto the truth, m/s.
    pub target: [f64; 2],
    /// The crossing time's error: the true crossing's time minus the predicted one, seconds (the
    /// time correction's target).
    pub time_target: f64,
    /// The observed points' duration (latest time minus the first), seconds.
    pub observed_s: f64,
    /// Whether this row is at the learned count (scored by the cross-validation) rather than a
    /// neighbouring one ([`ReboundCorrectionOptions::neighbours`], training only).
    pub scored: bool,
    /// The horizontal spread (m^2: xx, xy, yy) the served chain states at the crossing from its
    /// physics fit alone (no residual spread), when it states one.
    pub stated_fit: Option<[f64; 3]>,
    /// d(horizontal crossing) / d(rebound velocity in the contact's axes: side, forward, up), s:
    /// the crossing's time `tau` after the contact times the projection along the flight onto the
    /// crossing plane.
    pub jacobian: nalgebra::SMatrix<f64, 2, 3>,
    /// The rebound's spread the physics fit alone states (factor 1, no residual), and the
    /// flight's velocity at the crossing: what `stated_fit` is carried from, so that it can be
    /// stated at a moved crossing time ([`ShotRow::with_time_change`]).
    pub rebound: Option<ReboundUncertainty>,
    pub crossing_vel: Vector3<f64>,
    /// The time after the contact the spread is stated at, seconds: `tau`, or the moved crossing's
    /// ([`ShotRow::with_time_change`]).
    pub stated_tau: f64,
}

impl ShotRow {
    /// The row as the served stage states its spread when its time part moves the crossing `dt`
    /// seconds later (earlier when negative): the fit's spread (`stated_fit`) carried to the
    /// moved time `tau + dt` after the contact, and the velocity residual's `jacobian` scaled by
    /// `(tau + dt) / tau`. The place, the truth and `tau` stay (the time part moves no place, and
    /// the velocity change's place moves by the crossing's time as flown). Unchanged when `dt`
    /// is 0, not finite or would put the crossing within 1 ms of the contact.
    pub fn with_time_change(&self, dt: f64) -> ShotRow {
        let tau = self.tau + dt;
        let mut row = self.clone();
        if dt == 0.0 || !dt.is_finite() || tau <= 1e-3 {
            return row;
        }
        row.jacobian *= tau / self.tau;
        row.stated_tau = tau;
        row.stated_fit = self.rebound.as_ref().and_then(|u| {
            u.crossing_cov(tau, &self.crossing_vel, &Vector3::z())
                .map(|m| [m[(0, 0)], 0.5 * (m[(0, 1)] + m[(1, 0)]), m[(1, 1)]])
        });
        row
    }

    /// The crossing error after a velocity change `dv` (side, forward; contact axes), metres.
    fn corrected_error(&self, dv: [f64; 2]) -> f64 {
        let shift = self.axes.inverse() * Vector3::new(dv[0], dv[1], 0.0) * self.tau;
        (self.predicted + shift - self.truth).norm()
    }

    /// The crossing time's error after a time change `dt`, seconds (its size).
    fn corrected_time_error(&self, dt: f64) -> f64 {
        (self.time_target - dt).abs()
    }
}

/// One kernel ridge setting.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Setting {
    pub length: f64,
    pub linear: f64,
    pub lambda: f64,
    /// Huber-robust (3 rounds, threshold 1.5 x the median residual norm).
    pub robust: bool,
    /// The correction's norm is clipped at this times the 90th percentile of the training
    /// targets' norms (infinite: at the largest training target).
    pub clip: f64,
}

impl Setting {
    /// The clip norm for training targets `rows`.
    fn max_norm(&self, rows: &[&ShotRow]) -> f64 {
        let norms: Vec<f64> = rows
            .iter()
            .map(|r| r.target[0].hypot(r.target[1]))
            .collect();
        let largest = norms.iter().copied().fold(0.0, f64::max);
        if self.clip.is_finite() {
            (self.clip * percentile(&norms, 0.9).unwrap_or(largest)).min(largest)
        } else {
            largest
        }
    }
}

impl std::str::FromStr for Setting {
    type Err = String;

    /// `length:linear:lambda:robust|plain:clip` (`clip` a factor, or `inf`), as a table's comment
    /// names its setting ("length 0.5, linear 1, lambda 0.1, robust true, clip inf").
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(':').collect();
        let [length, linear, lambda, robust, clip] = parts[..] else {
            return Err(format!(
                "a setting is length:linear:lambda:robust|plain:clip, not {:?}",
                s.chars().take(80).collect::<String>()
            ));
        };
        let number = |name: &str, v: &str| -> Result<f64, String> {
            v.trim()
                .parse::<f64>()
                .map_err(|e| format!("the setting's {name} {v:?}: {e}"))
        };
        let setting = Setting {
            length: number("length", length)?,
            linear: number("linear", linear)?,
            lambda: number("lambda", lambda)?,
            robust: match robust.trim() {
                "robust" | "true" => true,
                "plain" | "false" => false,
                other => {
                    return Err(format!(
                        "the setting's robustness is robust or plain, not {other:?}"
                    ));
                }
            },
            clip: number("clip", clip)?,
        };
        if !(setting.length.is_finite() && setting.length > 0.0) {
            return Err(format!(
                "the setting's length {} must be positive",
                setting.length
            ));
        }
        if !(setting.linear.is_finite() && setting.linear >= 0.0) {
            return Err(format!(
                "the setting's linear {} must be 0 or more",
                setting.linear
            ));
        }
        if !(setting.lambda.is_finite() && setting.lambda > 0.0) {
            return Err(format!(
                "the setting's lambda {} must be positive",
                setting.lambda
            ));
        }
        if setting.clip.is_nan() || setting.clip <= 0.0 {
            return Err(format!(
                "the setting's clip {} must be positive (inf: none)",
                setting.clip
            ));
        }
        Ok(setting)
    }
}

/// `dv` with its norm clipped at `max_norm`.
fn clipped(dv: [f64; 2], max_norm: f64) -> [f64; 2] {
    let n = dv[0].hypot(dv[1]);
    if n > max_norm && n > 0.0 {
        [dv[0] * max_norm / n, dv[1] * max_norm / n]
    } else {
        dv
    }
}

/// A time correction setting's leave-one-fold-out score (seconds).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TimeScored {
    pub setting: Setting,
    pub median_s: f64,
    pub p90_s: f64,
}

/// A setting's leave-one-fold-out score.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Scored {
    pub setting: Setting,
    pub median_m: f64,
    pub p90_m: f64,
}

/// The learned correction and what the cross-validation said.
#[derive(Debug, Clone, Serialize)]
pub struct ReboundCorrectionReport {
    /// Shots of the folds with a published crossing.
    pub shots: usize,
    /// Of those, shots whose served prediction crossed after `observe` points (the scored rows).
    pub rows: usize,
    /// The regression's rows: `rows` and those at the neighbouring counts
    /// ([`ReboundCorrectionOptions::neighbours`]).
    pub training_rows: usize,
    pub folds: Vec<usize>,
    pub observe: usize,
    pub crossing_z: f64,
    pub method: String,
    /// The uncorrected chain on the rows: median and p90 crossing error, metres.
    pub uncorrected_median_m: f64,
    pub uncorrected_p90_m: f64,
    /// Median, 90th percentile and largest norm of the training targets, m/s.
    pub target_norm_m_per_s: [f64; 3],
    /// Median observed duration of the rows (the latest point's time minus the first's), seconds.
    pub median_observed_s: f64,
    /// The rebound velocity's residual spread the kept correction leaves (its `residual_std`),
    /// learned on the chosen setting's out-of-fold corrected crossings.
    pub residual_spread: Option<ResidualSpread>,
    /// Every setting tried, best first.
    pub scored: Vec<Scored>,
    /// The uncorrected crossing times' errors on the rows, median and p90, seconds.
    pub time_uncorrected_s: [f64; 2],
    /// Every time correction setting tried, best first (empty: not learned).
    pub time_scored: Vec<TimeScored>,
    #[serde(skip)]
    pub correction: Option<ReboundCorrection>,
}

/// Streams every shot of `opts.folds` through `model` (its correction removed) after `opts.observe`
/// points, and after each count within `opts.neighbours` of it, and keeps the updates whose served
/// prediction crosses `opts.crossing_z` after its bounce. Returns them (the ones at `opts.observe`
/// marked `scored`) and the number of shots with a published crossing.
pub fn shot_rows(
    data: &Path,
    model: &SeedModel,
    opts: &ReboundCorrectionOptions,
) -> Result<(Vec<ShotRow>, usize), CrossingError> {
    let mut rows = Vec::new();
    let mut shots = 0;
    let low = opts.observe.saturating_sub(opts.neighbours).max(3);
    for observe in low..=opts.observe + opts.neighbours {
        let (mut at, n) = shot_rows_at(
            data,
            model,
            &ReboundCorrectionOptions {
                observe,
                neighbours: 0,
                ..opts.clone()
            },
        )?;
        for r in &mut at {
            r.scored = observe == opts.observe;
        }
        if observe == opts.observe {
            shots = n;
        }
        rows.append(&mut at);
    }
    Ok((rows, shots))
}

/// [`shot_rows`] at `opts.observe` only.
fn shot_rows_at(
    data: &Path,
    model: &SeedModel,
    opts: &ReboundCorrectionOptions,
) -> Result<(Vec<ShotRow>, usize), CrossingError> {
    let bounce = fit_spread_bounce(model, opts.observe, "correct")?;
    let model = SeedModel {
        rebound_correction: Vec::new(),
        ..model.clone()
    };
    let (setup, popts) = served_setup(&model, bounce, opts.method, opts.step, opts.horizon);
    let shots: Vec<_> = evaluated_shots(data, opts.observe)?
        .into_iter()
        .filter(|s| opts.folds.contains(&s.fold))
        .filter_map(|s| {
            let t = s.crossing_t?;
            let p = position_at(&s.points, t)?;
            Some((s, Point::new(t, p.x, p.y, p.z)))
        })
        .collect();
    let mut rows = Vec::new();
    for (shot, truth) in &shots {
        // Only shots still in flight before their observed bounce after these points.
        if shot.bounce.is_some_and(|b| opts.observe >= b.lowest) {
            continue;
        }
        let obs = &shot.points[..opts.observe.min(shot.points.len())];
        let Some(row) = served_row(&model, &setup, &popts, obs, truth, opts.crossing_z) else {
            continue;
        };
        rows.push(ShotRow {
            shot_id: shot.shot_id.clone(),
            fold: shot.fold,
            ..row
        });
    }
    Ok((rows, shots.len()))
}

/// The `[bounce]` of `model` ([`served_bounce_params`]) stating the spread the physics fit alone
/// states after the bounce (factor 1, no residual): what the learners of that spread fit to.
pub fn fit_spread_bounce(
    model: &SeedModel,
    observe: usize,
    purpose: &str,
) -> Result<balltraj_predictor::model::BounceParams, CrossingError> {
    Ok(balltraj_predictor::model::BounceParams {
        rebound_velocity_std: [0.0; 3],
        rebound_fit_scale: 1.0,
        rebound_time_spread_scale: 1.0,
        rebound_ellipse_mahalanobis2: None,
        ..served_bounce_params(model, observe, purpose)?
    })
}

/// One shot's row as the served chain (`setup`, `popts`: [`served_setup`]) predicts it after the
/// observed points `obs`, against the true crossing `truth` of `crossing_z` (its place and time),
/// with an empty `shot_id` and fold 0. `None` when the served prediction does not rise through `crossing_z`
/// after its bounce.
pub fn served_row(
    model: &SeedModel,
    setup: &BounceSetup,
    popts: &PredictOptions,
    obs: &[Point],
    truth: &Point,
    crossing_z: f64,
) -> Option<ShotRow> {
    let truth_t = truth.t;
    let truth = &Vector3::new(truth.x, truth.y, truth.z);
    let cont = served_bounce(model, setup, popts, obs)?;
    let (Some(input), Some(contact)) = (cont.correction_input, cont.samples.first()) else {
        return None;
    };
    let crossing = rising_crossing(&cont.samples, crossing_z, contact.t)?;
    let tau = crossing.t - contact.t;
    if tau.is_nan() || tau <= 1e-3 {
        return None;
    }
    let predicted = Vector3::new(crossing.x, crossing.y, crossing.z);
    let axes = contact_axes(&input.vel_in);
    // The flight's velocity at the crossing (the samples either side of it) and the
    // projection along it onto the crossing plane.
    let vel = cont
        .samples
        .iter()
        .position(|p| p.t >= crossing.t)
        .filter(|&i| i > 0)
        .map(|i| {
            let (a, b) = (cont.samples[i - 1], cont.samples[i]);
            Vector3::new(b.x - a.x, b.y - a.y, b.z - a.z) / (b.t - a.t)
        })
        .filter(|v| v.z > 0.0)?;
    let g = nalgebra::Matrix3::identity() - vel * (Vector3::z().transpose() / vel.z);
    let full = g * axes.inverse().matrix() * tau;
    let jacobian = full.fixed_rows::<2>(0).into_owned();
    let rebound = cont.contact.and_then(|c| c.uncertainty);
    let stated_fit = rebound
        .as_ref()
        .and_then(|u| u.level_crossing_spread(&cont.samples, contact.t, &crossing));
    let d = axes * (truth - predicted);
    let f = features(&input);
    if f.iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some(ShotRow {
        shot_id: String::new(),
        fold: 0,
        features: f,
        axes,
        predicted,
        truth: *truth,
        tau,
        target: [d.x / tau, d.y / tau],
        time_target: truth_t - crossing.t,
        observed_s: obs[obs.len() - 1].t - obs[0].t,
        scored: true,
        stated_fit,
        jacobian,
        rebound,
        crossing_vel: vel,
        stated_tau: tau,
    })
}

/// Every setting of `grid` scored by [`cross_validate_time`] on `rows`, best first (median, then
/// p90; ties keep the grid's order).
fn score_time_settings(
    rows: &[ShotRow],
    grid: &[Setting],
) -> Result<Vec<TimeScored>, CrossingError> {
    Ok(score_grid(grid, |s| cross_validate_time(rows, s))?
        .into_iter()
        .map(|(setting, median_s, p90_s)| TimeScored {
            setting,
            median_s,
            p90_s,
        })
        .collect())
}

/// Every setting of `grid` with its `score` (median, p90), best first: by the median, then the
/// p90; ties keep the grid's order.
fn score_grid(
    grid: &[Setting],
    score: impl Fn(&Setting) -> Result<(f64, f64), CrossingError>,
) -> Result<Vec<(Setting, f64, f64)>, CrossingError> {
    let mut scored = Vec::with_capacity(grid.len());
    for setting in grid {
        let (median, p90) = score(setting)?;
        scored.push((*setting, median, p90));
    }
    scored.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.2.total_cmp(&b.2)));
    Ok(scored)
}

/// The stated spread of a stage `c` (its kernel kept with `setting`, its time part, if any, with
/// `time_setting`) learned on its `rows`: the place spread ([`learn_residual_spread`]) from the
/// out-of-fold corrected crossings, each stated at the crossing time the time part moves it to
/// ([`rows_as_stated`]), then the time spread's factor ([`learn_time_spread`]) from the
/// out-of-fold corrected crossing times.
fn learn_stage_spread(
    rows: &[ShotRow],
    c: &ReboundCorrection,
    setting: &Setting,
    time_setting: Option<&Setting>,
) -> Result<Option<ResidualSpread>, CrossingError> {
    let stated = rows_as_stated(rows, c);
    let Some(mut spread) = learn_residual_spread(&out_of_fold_residuals(&stated, setting)?) else {
        return Ok(None);
    };
    spread.time = learn_time_spread(
        &stated,
        &out_of_fold_time_residuals(rows, time_setting)?,
        spread.fit_scale,
        spread.residual_std,
        0.0,
    );
    Ok(Some(spread))
}

/// The rows as `c`'s stated spread sees them: each moved by the crossing-time change `c`'s time
/// part makes for its features (clipped, as served; [`ShotRow::with_time_change`]), or as they
/// are without a time part.
fn rows_as_stated(rows: &[ShotRow], c: &ReboundCorrection) -> Vec<ShotRow> {
    rows.iter()
        .map(|r| {
            let dt = c
                .regress_time(&r.features)
                .zip(c.time_max_s)
                .filter(|(t, _)| t.is_finite())
                .map_or(0.0, |(t, max)| t.clamp(-max, max));
            r.with_time_change(dt)
        })
        .collect()
}

fn fit_rows(rows: &[&ShotRow], s: &Setting) -> Result<KernelRidge, CrossingError> {
    fit_targets(rows, s, |r| r.target.to_vec())
}

/// The time correction's regression of `rows` with setting `s`.
fn fit_time_rows(rows: &[&ShotRow], s: &Setting) -> Result<KernelRidge, CrossingError> {
    fit_targets(rows, s, |r| vec![r.time_target])
}

/// The time change is clipped at `setting.clip` times the 90th percentile of the training rows'
/// time targets' sizes, or at the largest.
fn time_max(setting: &Setting, rows: &[&ShotRow]) -> f64 {
    let sizes: Vec<f64> = rows.iter().map(|r| r.time_target.abs()).collect();
    let largest = sizes.iter().copied().fold(0.0, f64::max);
    if setting.clip.is_finite() {
        (setting.clip * percentile(&sizes, 0.9).unwrap_or(largest)).min(largest)
    } else {
        largest
    }
}

fn fit_targets(
    rows: &[&ShotRow],
    s: &Setting,
    target: impl Fn(&ShotRow) -> Vec<f64>,
) -> Result<KernelRidge, CrossingError> {
    let x: Vec<Vec<f64>> = rows.iter().map(|r| r.features.to_vec()).collect();
    let y: Vec<Vec<f64>> = rows.iter().map(|r| target(r)).collect();
    let fitted = if s.robust {
        KernelRidge::fit_robust(&x, &y, (s.length, s.linear, s.lambda), 1.5, 3)
    } else {
        KernelRidge::fit(&x, &y, s.length, s.linear, s.lambda)
    };
    fitted.map_err(|e| CrossingError::Data(format!("rebound correction fit: {e}")))
}

fn median_p90(e: Vec<f64>) -> (f64, f64) {
    (
        percentile(&e, 0.5).unwrap_or(f64::NAN),
        percentile(&e, 0.9).unwrap_or(f64::NAN),
    )
}

/// The folds of `rows`, in order, once each; an error naming `what` is cross-validated when there
/// are fewer than 2.
fn cv_folds(rows: &[ShotRow], what: &str) -> Result<Vec<usize>, CrossingError> {
    let mut folds: Vec<usize> = rows.iter().map(|r| r.fold).collect();
    folds.sort_unstable();
    folds.dedup();
    if folds.len() < 2 {
        return Err(CrossingError::Data(format!(
            "cross-validating {what} needs shots of 2 folds or more"
        )));
    }
    Ok(folds)
}

/// Leave-one-fold-out score of `setting` on `rows`: median and p90 of the corrected crossing errors.
pub fn cross_validate(rows: &[ShotRow], setting: &Setting) -> Result<(f64, f64), CrossingError> {
    let folds = cv_folds(rows, "the rebound correction")?;
    let mut errors = Vec::with_capacity(rows.len());
    for g in &folds {
        let train: Vec<&ShotRow> = rows.iter().filter(|r| r.fold != *g).collect();
        let kr = fit_rows(&train, setting)?;
        let max_norm = setting.max_norm(&train);
        for r in rows.iter().filter(|r| r.fold == *g && r.scored) {
            let p = kr.predict(&r.features);
            errors.push(r.corrected_error(clipped([p[0], p[1]], max_norm)));
        }
    }
    Ok(median_p90(errors))
}

/// Leave-one-fold-out score of the time correction's `setting` on `rows`: median and p90 of the
/// corrected crossing times' errors, seconds.
pub fn cross_validate_time(
    rows: &[ShotRow],
    setting: &Setting,
) -> Result<(f64, f64), CrossingError> {
    let folds = cv_folds(rows, "the time correction")?;
    let mut errors = Vec::with_capacity(rows.len());
    for g in &folds {
        let train: Vec<&ShotRow> = rows.iter().filter(|r| r.fold != *g).collect();
        let kr = fit_time_rows(&train, setting)?;
        let max = time_max(setting, &train);
        for r in rows.iter().filter(|r| r.fold == *g && r.scored) {
            let dt = kr.predict(&r.features)[0].clamp(-max, max);
            errors.push(r.corrected_time_error(dt));
        }
    }
    Ok(median_p90(errors))
}

/// Leave-one-fold-out corrected crossings of `setting`: each scored row with its horizontal
/// residual (truth minus corrected crossing, m), from a regression fitted without its fold.
fn out_of_fold_residuals<'a>(
    rows: &'a [ShotRow],
    setting: &Setting,
) -> Result<Vec<(&'a ShotRow, [f64; 2])>, CrossingError> {
    let mut folds: Vec<usize> = rows.iter().map(|r| r.fold).collect();
    folds.sort_unstable();
    folds.dedup();
    let mut out = Vec::with_capacity(rows.len());
    for g in &folds {
        let train: Vec<&ShotRow> = rows.iter().filter(|r| r.fold != *g).collect();
        if train.is_empty() {
            continue;
        }
        let kr = fit_rows(&train, setting)?;
        let max_norm = setting.max_norm(&train);
        for r in rows.iter().filter(|r| r.fold == *g && r.scored) {
            let p = kr.predict(&r.features);
            let dv = clipped([p[0], p[1]], max_norm);
            let shift = r.axes.inverse() * Vector3::new(dv[0], dv[1], 0.0) * r.tau;
            let e = r.truth - (r.predicted + shift);
            out.push((r, [e.x, e.y]));
        }
    }
    Ok(out)
}

/// The spread after the bounce learned from out-of-fold corrected crossings
/// ([`learn_residual_spread`]) and how its stated ellipses cover them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ResidualSpread {
    /// Rows with a stated fit spread (the scored rows whose physics fit states one).
    pub n: usize,
    /// Maximum-likelihood factor on the fit's spread, and standard deviations of the rebound
    /// velocity's residual (side, forward, up; contact axes), m/s.
    pub ml_fit_scale: f64,
    pub ml_std: [f64; 3],
    /// The factor on both that puts 90 % of the rows inside the stated 90 % ellipse.
    pub factor: f64,
    /// `ml_fit_scale * factor` and `ml_std * factor`: what the correction stores as `fit_scale`
    /// and `residual_std`.
    pub fit_scale: f64,
    pub residual_std: [f64; 3],
    /// Fractions inside the stated 50 % and 90 % ellipses: with the fit's spread alone (as the
    /// chain states it without these), with the maximum-likelihood spread, and with the stored one.
    pub fit_only: [f64; 2],
    pub ml: [f64; 2],
    pub stored: [f64; 2],
    /// The rows' squared Mahalanobis distances in the stored spread (the truth's noise added):
    /// what the ellipses of each level are measured on ([`crate::accuracy::ellipse_quantiles`]).
    #[serde(skip)]
    pub stored_d2: Vec<f64>,
    /// The stated time spread's factor learned with it ([`learn_time_spread`]), when one was.
    pub time: Option<TimeSpread>,
}

/// How the stated spread's crossing times cover the out-of-fold crossing times
/// ([`learn_time_spread`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TimeSpread {
    /// Rows with a stated time spread.
    pub n: usize,
    /// The factor on the stated time std (`time_spread_scale`) that puts 90 % of the rows' time
    /// errors within the central 90 % stated.
    pub scale: f64,
    /// Fractions within the central 50 % and 90 %: with the place spread's time as it is (factor
    /// 1), and with `scale`.
    pub unscaled: [f64; 2],
    pub stored: [f64; 2],
}

/// The stated variance (s^2) of a row's crossing time when the fit's part of its rebound spread is
/// scaled by `fit_scale` and the rebound velocity's residual spread `std` (contact axes) added, at
/// its `stated_tau` after the contact, as the intercepts after the bounce state it (`n^T C n /
/// (n . v)^2`, n up). `None` without a stated rebound spread or where the flight does not rise.
fn stated_time_var(r: &ShotRow, fit_scale: f64, std: [f64; 3]) -> Option<f64> {
    let u = r.rebound.as_ref()?;
    let tau = r.stated_tau;
    let back = r.axes.inverse();
    let q = back.matrix()
        * nalgebra::Matrix3::from_diagonal(&Vector3::from(std.map(|s| s * s)))
        * back.matrix().transpose();
    let c = u.position_cov(tau) * (fit_scale * fit_scale) + q * (tau * tau);
    let vz = r.crossing_vel.z;
    let var = c[(2, 2)] / (vz * vz);
    (vz > 0.0 && var.is_finite() && var > 0.0).then_some(var)
}

/// Learns the factor on the stated time spread after the bounce: `rows` (as the stage states
/// their spread, [`rows_as_stated`]) with each scored row's out-of-fold crossing-time error
/// `time_residuals` (by index into `rows`; truth minus corrected prediction, seconds), the place
/// spread `fit_scale`, `std` as learned, and the true crossings' own position noise
/// `truth_noise_m` (m; its time part, the noise over the speed up through the plane, is added to
/// each row's variance, never stated). The factor is the smallest in 0.01-100 that puts at least
/// 90 % of the errors within the stated central 90 % (bisection on its logarithm; without the
/// truth's noise, the errors' sizes over their stated std at rank `ceil(0.9 n)`, over the Gaussian
/// 90 % half-width). `None` with fewer than 10 rows with a stated time spread.
pub fn learn_time_spread(
    rows: &[ShotRow],
    time_residuals: &[(usize, f64)],
    fit_scale: f64,
    std: [f64; 3],
    truth_noise_m: f64,
) -> Option<TimeSpread> {
    use crate::intercept_score::{GAUSSIAN_HALF_WIDTH_50, GAUSSIAN_HALF_WIDTH_90};
    let n2 = truth_noise_m * truth_noise_m;
    // (error, stated variance, truth's variance) per row.
    let e: Vec<(f64, f64, f64)> = time_residuals
        .iter()
        .filter_map(|&(i, e)| {
            let r = rows.get(i)?;
            let var = stated_time_var(r, fit_scale, std)?;
            let vz = r.crossing_vel.z;
            Some((e, var, n2 / (vz * vz))).filter(|(e, _, t)| e.is_finite() && t.is_finite())
        })
        .collect();
    if e.len() < 10 {
        return None;
    }
    let within = |k: f64| {
        [GAUSSIAN_HALF_WIDTH_50, GAUSSIAN_HALF_WIDTH_90].map(|w| {
            let inside = e
                .iter()
                .filter(|(err, var, t)| err.abs() <= w * (k * k * var + t).sqrt())
                .count();
            inside as f64 / e.len() as f64
        })
    };
    let holds = |k: f64| within(k)[1] >= 0.9;
    let (mut a, mut b) = (0.01f64.ln(), 100f64.ln());
    let scale = if holds(a.exp()) {
        a.exp()
    } else if !holds(b.exp()) {
        b.exp()
    } else {
        for _ in 0..60 {
            let m = 0.5 * (a + b);
            if holds(m.exp()) {
                b = m;
            } else {
                a = m;
            }
        }
        b.exp()
    };
    Some(TimeSpread {
        n: e.len(),
        scale,
        unscaled: within(1.0),
        stored: within(scale),
    })
}

/// Each scored row of `rows` (its index) with its out-of-fold crossing-time error: truth minus
/// the prediction corrected by the time regression of `setting` fitted without the row's fold
/// (clipped as served), or uncorrected without a setting.
fn out_of_fold_time_residuals(
    rows: &[ShotRow],
    setting: Option<&Setting>,
) -> Result<Vec<(usize, f64)>, CrossingError> {
    let Some(setting) = setting else {
        return Ok(rows
            .iter()
            .enumerate()
            .filter(|(_, r)| r.scored)
            .map(|(i, r)| (i, r.time_target))
            .collect());
    };
    let mut out = Vec::with_capacity(rows.len());
    for g in &cv_folds(rows, "the time correction")? {
        let train: Vec<&ShotRow> = rows.iter().filter(|r| r.fold != *g).collect();
        let kt = fit_time_rows(&train, setting)?;
        let max = time_max(setting, &train);
        for (i, r) in rows.iter().enumerate() {
            if r.fold == *g && r.scored {
                let dt = kt.predict(&r.features)[0].clamp(-max, max);
                out.push((i, r.time_target - dt));
            }
        }
    }
    out.sort_by_key(|&(i, _)| i);
    Ok(out)
}

/// The stated covariance of a row's horizontal crossing: the fit's part scaled by `fit_scale`,
/// plus the residual velocity spread `std` through the row's Jacobian.
fn residual_cov(
    fit: &[f64; 3],
    jac: &nalgebra::SMatrix<f64, 2, 3>,
    fit_scale: f64,
    std: [f64; 3],
) -> [f64; 3] {
    let q = nalgebra::Matrix3::from_diagonal(&Vector3::from(std.map(|s| s * s)));
    let c = jac * q * jac.transpose();
    let f2 = fit_scale * fit_scale;
    [
        f2 * fit[0] + c[(0, 0)],
        f2 * fit[1] + c[(0, 1)],
        f2 * fit[2] + c[(1, 1)],
    ]
}

/// Log-likelihood of the residuals `e` in covariances `c` (both per row), up to a constant.
fn log_likelihood(rows: &[([f64; 3], [f64; 2])]) -> f64 {
    rows.iter()
        .map(|(c, e)| {
            let det = c[0] * c[2] - c[1] * c[1];
            if det.is_nan() || det <= 0.0 {
                return f64::NEG_INFINITY;
            }
            let d2 = (c[2] * e[0] * e[0] - 2.0 * c[1] * e[0] * e[1] + c[0] * e[1] * e[1]) / det;
            -0.5 * (det.ln() + d2)
        })
        .sum()
}

/// Learns the spread after the bounce from out-of-fold corrected crossings `residuals` (rows
/// with their horizontal residual): the maximum-likelihood factor on each row's stated fit spread
/// (the correction undoes part of the fit's error, so after it the fit's spread can overstate the
/// error) and standard deviations (side, forward, up; contact axes) of a Gaussian rebound-velocity
/// error added to it (coordinate search in the logarithms, the factor within 0.01-10 and the
/// standard deviations within 1 mm/s to 10 m/s, to 0.1 % of a step), then one factor on both, by
/// bisection, that puts 90 % of the rows inside their stated 90 % ellipse (the residuals are
/// heavier-tailed than a Gaussian). The forward and vertical velocity errors both move the crossing
/// along the flight; they are told apart only by how the ratio of the crossing's horizontal to
/// vertical speed varies between rows. `None` with fewer than 10 rows with a stated fit spread.
pub fn learn_residual_spread(residuals: &[(&ShotRow, [f64; 2])]) -> Option<ResidualSpread> {
    learn_residual_spread_with_noise(residuals, 0.0)
}

/// [`learn_residual_spread`] where each true crossing carries its own noise, `truth_noise_m` (m)
/// per horizontal axis (the recording's, not the prediction's): added to every row's covariance
/// in the likelihood and in the coverage, never stated.
pub fn learn_residual_spread_with_noise(
    residuals: &[(&ShotRow, [f64; 2])],
    truth_noise_m: f64,
) -> Option<ResidualSpread> {
    let noise2 = truth_noise_m * truth_noise_m;
    let rows: Vec<(&ShotRow, [f64; 3], [f64; 2])> = residuals
        .iter()
        .filter_map(|(r, e)| Some((*r, r.stated_fit?, *e)))
        .collect();
    if rows.len() < 10 {
        return None;
    }
    // x = ln(fit_scale), ln(side), ln(forward), ln(up).
    let ll = |x: [f64; 4]| {
        let std = [x[1].exp(), x[2].exp(), x[3].exp()];
        let cs: Vec<([f64; 3], [f64; 2])> = rows
            .iter()
            .map(|(r, fit, e)| {
                let c = residual_cov(fit, &r.jacobian, x[0].exp(), std);
                ([c[0] + noise2, c[1], c[2] + noise2], *e)
            })
            .collect();
        log_likelihood(&cs)
    };
    let bounds = [
        (0.01f64.ln(), 10f64.ln()),
        (1e-3f64.ln(), 10f64.ln()),
        (1e-3f64.ln(), 10f64.ln()),
        (1e-3f64.ln(), 10f64.ln()),
    ];
    let mut x = [0.0, 0.3f64.ln(), 0.3f64.ln(), 0.3f64.ln()];
    let mut step = 1.0;
    while step > 1e-3 {
        let mut moved = false;
        for i in 0..4 {
            let here = ll(x);
            for dir in [-1.0, 1.0] {
                let mut y = x;
                y[i] = (y[i] + dir * step).clamp(bounds[i].0, bounds[i].1);
                if ll(y) > here {
                    x = y;
                    moved = true;
                    break;
                }
            }
        }
        if !moved {
            step *= 0.5;
        }
    }
    let ml_fit_scale = x[0].exp();
    let ml_std = [x[1].exp(), x[2].exp(), x[3].exp()];
    let cover = |fit_scale: f64, std: [f64; 3]| spread_coverage(&rows, fit_scale, std, noise2);
    let inside90 = |k: f64| cover(ml_fit_scale * k, ml_std.map(|s| s * k))[1];
    let (mut a, mut b) = (1e-2f64.ln(), 1e2f64.ln());
    let factor = if inside90(a.exp()) >= 0.9 {
        a.exp()
    } else if inside90(b.exp()) < 0.9 {
        b.exp()
    } else {
        for _ in 0..50 {
            let m = 0.5 * (a + b);
            if inside90(m.exp()) >= 0.9 {
                b = m;
            } else {
                a = m;
            }
        }
        b.exp()
    };
    let fit_scale = ml_fit_scale * factor;
    let residual_std = ml_std.map(|s| s * factor);
    let stored_d2 = rows
        .iter()
        .map(|(r, fit, e)| {
            CoverageSample {
                error: *e,
                stated: residual_cov(fit, &r.jacobian, fit_scale, residual_std),
                truth: [noise2, 0.0, noise2],
                time: None,
            }
            .mahalanobis2(1.0)
            .unwrap_or(f64::MAX)
        })
        .collect();
    Some(ResidualSpread {
        n: rows.len(),
        ml_fit_scale,
        ml_std,
        factor,
        fit_scale,
        residual_std,
        fit_only: cover(1.0, [0.0; 3]),
        ml: cover(ml_fit_scale, ml_std),
        stored: cover(fit_scale, residual_std),
        stored_d2,
        time: None,
    })
}

/// The fractions of `rows` (a row, its stated fit spread, its horizontal error) inside their 50 %
/// and 90 % ellipses when the fit's part is scaled by `fit_scale` and the residual velocity spread
/// `std` added, with the truth's variance `noise2` (m^2 per horizontal axis).
pub(crate) fn spread_coverage(
    rows: &[(&ShotRow, [f64; 3], [f64; 2])],
    fit_scale: f64,
    std: [f64; 3],
    noise2: f64,
) -> [f64; 2] {
    let s: Vec<CoverageSample> = rows
        .iter()
        .map(|(r, fit, e)| CoverageSample {
            error: *e,
            stated: residual_cov(fit, &r.jacobian, fit_scale, std),
            truth: [noise2, 0.0, noise2],
            time: None,
        })
        .collect();
    [0.5, 0.9].map(|q| coverage_at(&s, 1.0, q).unwrap_or(f64::NAN))
}

/// Stores the time regression `kt` (fitted on the rows of `kr`, the correction `c`'s own fit) as
/// `c`'s time part, clipped at `max_s`.
fn attach_time_part(
    c: &mut ReboundCorrection,
    kr: &KernelRidge,
    kt: &KernelRidge,
    max_s: f64,
) -> Result<(), CrossingError> {
    if kt.mean != kr.mean || kt.scale != kr.scale || kt.rows() != kr.rows() {
        return Err(CrossingError::Data(
            "the time correction's rows are not the correction's".into(),
        ));
    }
    c.time_intercept = Some(kt.intercept[0]);
    c.time_length = Some(kt.length);
    c.time_linear = Some(kt.linear);
    c.time_max_s = Some(max_s);
    c.time_alpha = Some(
        (0..kt.alpha().nrows())
            .map(|i| kt.alpha()[(i, 0)])
            .collect(),
    );
    Ok(())
}

/// The stored form of a kernel ridge fit.
fn to_correction(kr: &KernelRidge, max_norm: f64, crossing_z: f64) -> ReboundCorrection {
    let arr = |v: &[f64]| -> [f64; FEATURES] { std::array::from_fn(|j| v[j]) };
    ReboundCorrection {
        crossing_z,
        features: FEATURE_NAMES.iter().map(|s| s.to_string()).collect(),
        mean: arr(&kr.mean),
        scale: arr(&kr.scale),
        intercept: [kr.intercept[0], kr.intercept[1]],
        length: kr.length,
        linear: kr.linear,
        max_norm,
        rows: (0..kr.rows().nrows())
            .map(|i| std::array::from_fn(|j| kr.rows()[(i, j)]))
            .collect(),
        alpha: (0..kr.alpha().nrows())
            .map(|i| [kr.alpha()[(i, 0)], kr.alpha()[(i, 1)]])
            .collect(),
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

/// Every setting of the options' grid, in the order the search tries them (length, linear, lambda,
/// robustness, clip; ties keep it).
fn settings_grid(opts: &ReboundCorrectionOptions) -> Vec<Setting> {
    let mut grid = Vec::new();
    for &length in &opts.lengths {
        for &linear in &opts.linears {
            for &lambda in &opts.lambdas {
                for robust in [false, true] {
                    for &clip in &opts.clips {
                        grid.push(Setting {
                            length,
                            linear,
                            lambda,
                            robust,
                            clip,
                        });
                    }
                }
            }
        }
    }
    grid
}

/// Learns the correction for `model` (which must have a `[bounce]`) from the shots of `opts.folds`
/// of the tt-aarinkhadpe data set at `data`. `correction` is `None` when no setting beats the
/// uncorrected chain's cross-validated median.
pub fn learn_rebound_correction(
    data: &Path,
    model: &SeedModel,
    opts: &ReboundCorrectionOptions,
) -> Result<ReboundCorrectionReport, CrossingError> {
    let (rows, shots) = shot_rows(data, model, opts)?;
    let at_count = rows.iter().filter(|r| r.scored).count();
    if at_count < 10 {
        return Err(CrossingError::Data(format!(
            "only {at_count} training shots crossed z = {}: too few to learn a correction",
            opts.crossing_z
        )));
    }
    let (uncorrected_median_m, uncorrected_p90_m) = median_p90(
        rows.iter()
            .filter(|r| r.scored)
            .map(|r| r.corrected_error([0.0, 0.0]))
            .collect(),
    );
    let grid = settings_grid(opts);
    let scored: Vec<Scored> = score_grid(&grid, |s| cross_validate(&rows, s))?
        .into_iter()
        .map(|(setting, median_m, p90_m)| Scored {
            setting,
            median_m,
            p90_m,
        })
        .collect();
    let (t_median, t_p90) = median_p90(
        rows.iter()
            .filter(|r| r.scored)
            .map(|r| r.corrected_time_error(0.0))
            .collect(),
    );
    let time_scored = if opts.time {
        score_time_settings(&rows, &grid)?
    } else {
        Vec::new()
    };
    let mut residual_spread = None;
    let correction = match scored.first() {
        Some(best) if best.median_m < uncorrected_median_m => {
            let all: Vec<&ShotRow> = rows.iter().collect();
            let kr = fit_rows(&all, &best.setting)?;
            let mut c = to_correction(&kr, best.setting.max_norm(&all), opts.crossing_z);
            let time_setting = time_scored
                .first()
                .filter(|t| t.median_s < t_median)
                .map(|t| t.setting);
            if let Some(t) = &time_setting {
                let kt = fit_time_rows(&all, t)?;
                attach_time_part(&mut c, &kr, &kt, time_max(t, &all))?;
            }
            residual_spread = learn_stage_spread(&rows, &c, &best.setting, time_setting.as_ref())?;
            c.residual_std = residual_spread.as_ref().map(|r| r.residual_std);
            c.fit_scale = residual_spread.as_ref().map(|r| r.fit_scale);
            c.time_spread_scale = residual_spread
                .as_ref()
                .and_then(|r| r.time.as_ref())
                .map(|t| t.scale);
            c.validate()
                .map_err(|(f, r)| CrossingError::Data(format!("{f}: {r}")))?;
            Some(c)
        }
        _ => None,
    };
    let norms: Vec<f64> = rows
        .iter()
        .filter(|r| r.scored)
        .map(|r| r.target[0].hypot(r.target[1]))
        .collect();
    let target_norm_m_per_s = [
        percentile(&norms, 0.5).unwrap_or(f64::NAN),
        percentile(&norms, 0.9).unwrap_or(f64::NAN),
        norms.iter().copied().fold(0.0, f64::max),
    ];
    let observed: Vec<f64> = rows
        .iter()
        .filter(|r| r.scored)
        .map(|r| r.observed_s)
        .collect();
    Ok(ReboundCorrectionReport {
        target_norm_m_per_s,
        median_observed_s: percentile(&observed, 0.5).unwrap_or(f64::NAN),
        shots,
        rows: at_count,
        training_rows: rows.len(),
        folds: opts.folds.clone(),
        observe: opts.observe,
        crossing_z: opts.crossing_z,
        method: opts.method.as_str().to_string(),
        uncorrected_median_m,
        uncorrected_p90_m,
        residual_spread,
        scored,
        time_uncorrected_s: [t_median, t_p90],
        time_scored,
        correction,
    })
}

/// [`learn_rebound_correction`] at `opts.observe` and at every count of `opts.stages`, each on its
/// own rows with its own cross-validated setting, ordered by the number of points. Each stage's
/// correction serves the updates most like its rows, by `opts.stage_key`: with
/// [`StageKey::Points`] the bounds between consecutive stages are halfway between their counts
/// (rounded up), with [`StageKey::Duration`] the geometric means of their rows' median observed
/// durations; the first stage has no lower bound, the last no upper one. A stage whose
/// cross-validation kept no correction leaves its range uncorrected.
pub fn learn_staged(
    data: &Path,
    model: &SeedModel,
    opts: &ReboundCorrectionOptions,
) -> Result<Vec<ReboundCorrectionReport>, CrossingError> {
    let counts = opts.stage_counts();
    let mut reports = counts
        .iter()
        .map(|&observe| learn_rebound_correction(data, model, &opts.at_stage(observe)))
        .collect::<Result<Vec<_>, _>>()?;
    for i in 1..reports.len() {
        let (a, b) = (
            reports[i - 1].median_observed_s,
            reports[i].median_observed_s,
        );
        if a.partial_cmp(&b) != Some(std::cmp::Ordering::Less) {
            return Err(CrossingError::Data(format!(
                "the stages' median observed durations must grow with the points: {} points {a} s, {} points {b} s",
                counts[i - 1],
                counts[i]
            )));
        }
        match opts.stage_key {
            StageKey::Points => {
                let bound = u32::try_from(counts[i - 1] + (counts[i] - counts[i - 1]).div_ceil(2))
                    .map_err(|_| {
                        CrossingError::Data(format!("{} points is too many", counts[i]))
                    })?;
                if let Some(c) = reports[i - 1].correction.as_mut() {
                    c.points_below = Some(bound);
                }
                if let Some(c) = reports[i].correction.as_mut() {
                    c.points_from = Some(bound);
                }
            }
            StageKey::Duration => {
                // The geometric mean (durations are a ratio scale). Not the midpoint: at a steady
                // frame rate durations sit on a lattice of frame periods, and the midpoint of 19
                // and 29 periods is the lattice point of 24 (a 20-point update with 5 dropped
                // frames), where rounding alone would pick the stage; the geometric mean falls
                // between lattice points.
                let bound = (a * b).sqrt();
                if let Some(c) = reports[i - 1].correction.as_mut() {
                    c.observed_below_s = Some(bound);
                }
                if let Some(c) = reports[i].correction.as_mut() {
                    c.observed_from_s = Some(bound);
                }
            }
        }
    }
    Ok(reports)
}

/// The `[rebound_correction]` tables of staged `reports` ([`learn_staged`]): one table when one
/// stage kept a correction, else one `[[rebound_correction]]` per stage that did; `None` when none
/// did.
pub fn render_tables(reports: &[ReboundCorrectionReport], command: &str) -> Option<String> {
    let kept: Vec<&ReboundCorrectionReport> =
        reports.iter().filter(|r| r.correction.is_some()).collect();
    let array = kept.len() > 1;
    let tables: Vec<String> = kept
        .iter()
        .filter_map(|r| render_table(r, command, array))
        .collect();
    (!tables.is_empty()).then(|| tables.join("\n"))
}

/// The `[rebound_correction]` table of `report` (which must have a correction), with a comment
/// naming the command and what the cross-validation said; `array`: as one `[[rebound_correction]]`
/// of several.
pub fn render_table(
    report: &ReboundCorrectionReport,
    command: &str,
    array: bool,
) -> Option<String> {
    let c = report.correction.as_ref()?;
    let best = report.scored.first()?;
    let folds: Vec<String> = report.folds.iter().map(|f| f.to_string()).collect();
    let list = |v: &[f64]| {
        let cells: Vec<String> = v.iter().map(|x| format!("{x:.6e}")).collect();
        format!("[{}]", cells.join(", "))
    };
    let names: Vec<String> = c.features.iter().map(|n| format!("\"{n}\"")).collect();
    let mut s = format!(
        "# The learned correction of the rebound velocity (predictor/MODEL_FORMAT.md), written by\n\
         # `{command}`\n\
         # from {} training shots (tt-aarinkhadpe cv folds {}): the served {} method's bounce from their first\n\
         # {} points{}, targets the horizontal rebound-velocity change that puts its rising crossing of z = {} m\n\
         # on the published one. Kernel ridge length {}, linear {}, lambda {}, robust {}, clip {} x the targets' p90\n\
         # chosen by leave-one-fold-out CV: crossing median {:.1} mm, p90 {:.1} mm (uncorrected {:.1} / {:.1} mm).\n\
         {}\ncrossing_z = {}\nfeatures = [{}]\nmean = {}\nscale = {}\nintercept = {}\n\
         length = {}\nlinear = {}\nmax_norm = {:.6e}\n",
        report.rows,
        folds.join(", "),
        report.method,
        report.observe,
        if report.training_rows > report.rows {
            format!(
                " (and neighbouring counts: {} rows in all)",
                report.training_rows
            )
        } else {
            String::new()
        },
        report.crossing_z,
        best.setting.length,
        best.setting.linear,
        best.setting.lambda,
        best.setting.robust,
        best.setting.clip,
        best.median_m * 1e3,
        best.p90_m * 1e3,
        report.uncorrected_median_m * 1e3,
        report.uncorrected_p90_m * 1e3,
        if array {
            "[[rebound_correction]]"
        } else {
            "[rebound_correction]"
        },
        c.crossing_z,
        names.join(", "),
        list(&c.mean),
        list(&c.scale),
        list(&c.intercept),
        c.length,
        c.linear,
        c.max_norm,
    );
    for (key, v) in [
        ("observed_from_s", c.observed_from_s),
        ("observed_below_s", c.observed_below_s),
    ] {
        if let Some(v) = v {
            s.push_str(&format!("{key} = {v:.6e}\n"));
        }
    }
    for (key, v) in [
        ("points_from", c.points_from),
        ("points_below", c.points_below),
    ] {
        if let Some(v) = v {
            s.push_str(&format!("{key} = {v}\n"));
        }
    }
    if let (Some(_), Some(_), Some(spread)) =
        (c.residual_std, c.fit_scale, report.residual_spread.as_ref())
    {
        s.push_str(&spread_block(spread, None));
    }
    if let (Some(t), Some(best)) = (c.time(), report.time_scored.first()) {
        s.push_str(&format!(
            "# The crossing time's correction (time truth minus predicted, s): kernel ridge length {}, linear {},\n\
             # lambda {}, robust {}, clip {} x the targets' p90, chosen by the same CV on the time's error:\n\
             # median {:.1} ms, p90 {:.1} ms (uncorrected {:.1} / {:.1} ms).\n\
             time_intercept = {:.6e}\ntime_length = {}\ntime_linear = {}\ntime_max_s = {:.6e}\n",
            best.setting.length,
            best.setting.linear,
            best.setting.lambda,
            best.setting.robust,
            best.setting.clip,
            best.median_s * 1e3,
            best.p90_s * 1e3,
            report.time_uncorrected_s[0] * 1e3,
            report.time_uncorrected_s[1] * 1e3,
            t.intercept,
            t.length,
            t.linear,
            t.max_s,
        ));
    }
    s.push_str("rows = [\n");
    for r in &c.rows {
        s.push_str(&format!("    {},\n", list(r)));
    }
    s.push_str("]\nalpha = [\n");
    for a in &c.alpha {
        s.push_str(&format!("    {},\n", list(a)));
    }
    s.push_str("]\n");
    if let Some(t) = c.time() {
        s.push_str(&format!("time_alpha = {}\n", list(t.alpha)));
    }
    Some(s)
}

/// The stated-spread lines of a correction table: the comment saying how `spread` was learned
/// (and `relearned`, the command that relearned it for a kept kernel), then `fit_scale` and
/// `residual_std`.
fn spread_block(spread: &ResidualSpread, relearned: Option<&str>) -> String {
    let r = spread.residual_std;
    let time = spread.time.as_ref().map_or((String::new(), String::new()), |t| {
        (
            format!(
                "# The stated time spread after the bounce: its std times time_spread_scale, the smallest factor that\n\
                 # puts 90 % of the {} out-of-fold corrected crossing times within the central 90 % (within 50 % /\n\
                 # 90 %: unscaled {:.2} / {:.2}, stored {:.2} / {:.2}).\n",
                t.n, t.unscaled[0], t.unscaled[1], t.stored[0], t.stored[1]
            ),
            format!("time_spread_scale = {:.6e}\n", t.scale),
        )
    });
    let block = format!(
        "# The stated spread after the bounce: the fit's part times fit_scale, plus the rebound velocity's\n\
         # residual spread (side, forward, up; m/s). Maximum likelihood on the {} out-of-fold corrected\n\
         # crossings ({:.3}; {:.3e}, {:.3e}, {:.3e}), times {:.3} for 90 % inside the 90 % ellipse (inside\n\
         # 50 % / 90 %: fit alone {:.2} / {:.2}, stored {:.2} / {:.2}).\n\
         {}fit_scale = {:.6e}\nresidual_std = [{:.6e}, {:.6e}, {:.6e}]\n",
        spread.n,
        spread.ml_fit_scale,
        spread.ml_std[0],
        spread.ml_std[1],
        spread.ml_std[2],
        spread.factor,
        spread.fit_only[0],
        spread.fit_only[1],
        spread.stored[0],
        spread.stored[1],
        relearned.map_or(String::new(), |c| format!(
            "# Relearned for the kernel above, which was kept, by\n# `{c}`.\n"
        )),
        spread.fit_scale,
        r[0],
        r[1],
        r[2]
    );
    // The time's comment goes above the keys, so that the block's keys stay together.
    format!("{}{block}{}", time.0, time.1)
}

/// One stage's stated spread relearned for its kept kernel ([`relearn_stage_spreads`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageSpread {
    /// The stage's number of points.
    pub observe: usize,
    /// Its training shots that crossed.
    pub rows: usize,
    /// The setting its kernel was chosen with (checked against the stored length and linear).
    pub setting: Setting,
    /// The stored `fit_scale` and `residual_std` before.
    pub before_fit_scale: Option<f64>,
    pub before_residual_std: Option<[f64; 3]>,
    pub spread: ResidualSpread,
}

/// Relearns the stated spread after the bounce (`fit_scale`, `residual_std`) of each correction
/// stage `model` already has, for its kernel as it is: on the same rows and out-of-fold corrected
/// crossings as [`learn_staged`] learns it from, with `settings[i]` (the setting stage `i` was
/// chosen with; the stored tables keep no lambda) instead of a search. What a change of the spread
/// the physics fit states going into the bounce (its `uncertainty_scale`, `model_error_accel`)
/// needs; the kernels, and so the served predictions, stay. The stages are `opts.observe` and
/// `opts.stages`, in order of points, one per stored table and setting.
pub fn relearn_stage_spreads(
    data: &Path,
    model: &SeedModel,
    opts: &ReboundCorrectionOptions,
    settings: &[Setting],
) -> Result<Vec<StageSpread>, CrossingError> {
    let counts = opts.stage_counts();
    let stored = &model.rebound_correction;
    if stored.len() != counts.len() || settings.len() != counts.len() {
        return Err(CrossingError::Data(format!(
            "relearning the spreads needs one stored correction table and one setting per stage: {} stages ({counts:?} points), {} tables, {} settings",
            counts.len(),
            stored.len(),
            settings.len()
        )));
    }
    // Every stage checked before any data is read.
    for ((&observe, table), setting) in counts.iter().zip(stored).zip(settings) {
        if table.length != setting.length || table.linear != setting.linear {
            return Err(CrossingError::Data(format!(
                "the {observe}-point stage's table has length {} and linear {}, the setting given length {} and linear {}: not the setting it was learned with",
                table.length, table.linear, setting.length, setting.linear
            )));
        }
        let n = u32::try_from(observe).unwrap_or(u32::MAX);
        if table.points_from.is_some_and(|p| n < p) || table.points_below.is_some_and(|b| n >= b) {
            return Err(CrossingError::Data(format!(
                "the {observe}-point stage's table serves points {:?} to {:?}, which do not hold {observe}",
                table.points_from, table.points_below
            )));
        }
    }
    let mut out = Vec::with_capacity(counts.len());
    for ((&observe, table), setting) in counts.iter().zip(stored).zip(settings) {
        let stage_opts = opts.at_stage(observe);
        let (rows, _) = shot_rows(data, model, &stage_opts)?;
        // The time part's setting is not stored whole (no lambda): the same search that chose it.
        let time_setting = match table.time() {
            Some(t) => {
                let best = score_time_settings(&rows, &settings_grid(&stage_opts))?
                    .first()
                    .map(|b| b.setting)
                    .filter(|b| b.length == t.length && b.linear == t.linear)
                    .ok_or_else(|| {
                        CrossingError::Data(format!(
                            "the {observe}-point stage's time part (length {}, linear {}) is not what its search chooses on these rows: relearn the stages whole",
                            t.length, t.linear
                        ))
                    })?;
                Some(best)
            }
            None => None,
        };
        let spread =
            learn_stage_spread(&rows, table, setting, time_setting.as_ref())?.ok_or_else(|| {
                CrossingError::Data(format!(
                    "the {observe}-point stage: fewer than 10 crossings with a stated spread"
                ))
            })?;
        out.push(StageSpread {
            observe,
            rows: rows.iter().filter(|r| r.scored).count(),
            setting: *setting,
            before_fit_scale: table.fit_scale,
            before_residual_std: table.residual_std,
            spread,
        });
    }
    Ok(out)
}

/// The ellipses at the levels 50 / 75 / 90 / 95 / 99 % of the stages' stated spreads, measured on
/// all their training rows together (each stage's rows in its own relearned spread).
pub fn stage_ellipses(spreads: &[StageSpread]) -> Option<[f64; 5]> {
    let d2: Vec<f64> = spreads
        .iter()
        .flat_map(|s| s.spread.stored_d2.iter().copied())
        .collect();
    crate::accuracy::ellipse_quantiles(&d2)
}

/// The comment `write_rebound_ellipses` puts above its key.
const ELLIPSES_COMMENT: &str = "# The stated spread's ellipses at 50 / 75 / 90 / 95 / 99 % (rebound-correction --spreads-only --write):";

/// `toml` with `[bounce] rebound_ellipse_mahalanobis2 = table` (measured on `rows` training
/// crossings; `command` named), an earlier one and its comment replaced.
pub fn write_rebound_ellipses(
    toml: &str,
    table: &[f64; 5],
    rows: usize,
    command: &str,
) -> Result<String, CrossingError> {
    let key = crate::rebound_spread::ELLIPSES_LINE;
    let block = format!(
        "{ELLIPSES_COMMENT}\n#   the squared Mahalanobis distances that held them of {rows} training crossings:\n#   {command}\n{key} = {}\n",
        crate::calibrate_auto::toml_array(table)
    );
    crate::calibrate_auto::rewrite_table_keys(
        toml,
        "bounce",
        &[key],
        ELLIPSES_COMMENT,
        &block,
        "the spread's ellipses",
        true,
    )
    .map_err(|e| CrossingError::Data(e.to_string()))
}

/// `toml` with the stated-spread lines of its correction tables (`fit_scale`, `residual_std`,
/// `time_spread_scale` and the comment lines right above the first of them) replaced, table by table in order, by those of
/// `spreads` ([`relearn_stage_spreads`]), with `command` named. Nothing else is touched. An error
/// when the tables are not one per spread or one has no spread lines.
pub fn write_stage_spreads(
    toml: &str,
    spreads: &[StageSpread],
    command: &str,
) -> Result<String, CrossingError> {
    let lines: Vec<&str> = toml.lines().collect();
    let mut out: Vec<String> = Vec::with_capacity(lines.len());
    // The correction table the lines are in (its index), and whether its block was written.
    let mut table: Option<usize> = None;
    let mut tables = 0;
    let mut written = vec![false; spreads.len()];
    for line in &lines {
        if crate::recording::is_toml_table_header(line) {
            table = matches!(
                line.trim(),
                "[rebound_correction]" | "[[rebound_correction]]"
            )
            .then(|| {
                tables += 1;
                tables - 1
            });
        }
        let key = line.trim_start();
        if let Some(k) = table
            && (key.starts_with("fit_scale ")
                || key.starts_with("residual_std ")
                || key.starts_with("time_spread_scale "))
        {
            let Some(spread) = spreads.get(k) else {
                return Err(CrossingError::Data(format!(
                    "the model has more correction tables than the {} spreads relearned",
                    spreads.len()
                )));
            };
            if !written[k] {
                while out.last().is_some_and(|p| p.trim_start().starts_with('#')) {
                    out.pop();
                }
                out.extend(
                    spread_block(&spread.spread, Some(command))
                        .lines()
                        .map(str::to_string),
                );
                written[k] = true;
            }
            continue;
        }
        out.push(line.to_string());
    }
    if tables != spreads.len() || written.iter().any(|w| !w) {
        return Err(CrossingError::Data(format!(
            "the model has {tables} correction tables with {} spread blocks; {} spreads were relearned",
            written.iter().filter(|w| **w).count(),
            spreads.len()
        )));
    }
    let mut s = out.join("\n");
    s.push('\n');
    Ok(s)
}

/// `toml` with its `[rebound_correction]` table or `[[rebound_correction]]` tables, and the comment
/// lines right above each, removed and `table` appended at the end. Nothing else is touched.
pub fn write_table(toml: &str, table: &str) -> String {
    let lines: Vec<&str> = toml.lines().collect();
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        if matches!(
            lines[i].trim(),
            "[rebound_correction]" | "[[rebound_correction]]"
        ) {
            let (keep, next) = crate::recording::drop_toml_table(&lines, i, &mut out);
            out.extend(lines[keep..next].iter().map(|s| s.to_string()));
            i = next;
            continue;
        }
        out.push(lines[i].to_string());
        i += 1;
    }
    while out.last().is_some_and(|l| l.trim().is_empty()) {
        out.pop();
    }
    out.push(String::new());
    out.extend(table.lines().map(str::to_string));
    let mut s = out.join("\n");
    s.push('\n');
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_setting_reads_as_its_tables_comment_names_it() {
        let s: Setting = "0.5:1:0.1:robust:inf".parse().unwrap();
        assert_eq!(
            s,
            Setting {
                length: 0.5,
                linear: 1.0,
                lambda: 0.1,
                robust: true,
                clip: f64::INFINITY,
            }
        );
        let p: Setting = "2:0:0.03:plain:1.5".parse().unwrap();
        assert!(!p.robust && p.clip == 1.5);
        for bad in [
            "0.5:1:0.1:robust",
            "0.5:1:0.1:robust:inf:1",
            "x:1:0.1:robust:inf",
            "0:1:0.1:robust:inf",
            "0.5:-1:0.1:robust:inf",
            "0.5:1:0:robust:inf",
            "0.5:1:0.1:sturdy:inf",
            "0.5:1:0.1:robust:0",
            "0.5:1:0.1:robust:nan",
        ] {
            assert!(bad.parse::<Setting>().is_err(), "{bad}");
        }
    }

    fn spread(fit_scale: f64) -> StageSpread {
        let r = ResidualSpread {
            n: 120,
            ml_fit_scale: fit_scale,
            ml_std: [0.1, 0.2, 0.3],
            factor: 1.0,
            fit_scale,
            residual_std: [0.1, 0.2, 0.3],
            fit_only: [0.9, 0.97],
            ml: [0.6, 0.9],
            stored: [0.6, 0.9],
            stored_d2: vec![0.5, 1.0, 2.0, 4.0, 8.0],
            time: Some(TimeSpread {
                n: 120,
                scale: 0.75 * fit_scale,
                unscaled: [0.7, 0.95],
                stored: [0.6, 0.9],
            }),
        };
        StageSpread {
            observe: 20,
            rows: 120,
            setting: "0.5:1:0.1:robust:inf".parse().unwrap(),
            before_fit_scale: Some(0.5),
            before_residual_std: Some([0.0; 3]),
            spread: r,
        }
    }

    /// The shipped table-tennis model's three stages need three settings, each naming its stage's
    /// length and linear, before any data is read.
    #[test]
    fn relearning_the_spreads_checks_the_settings_against_the_stored_stages() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/table_tennis/1");
        let model = crate::calibrate_auto::load_model(&dir).unwrap();
        assert_eq!(model.rebound_correction.len(), 3);
        let opts = ReboundCorrectionOptions {
            stages: vec![30, 40],
            ..ReboundCorrectionOptions::default()
        };
        let nowhere = Path::new("/nonexistent/balltraj-data");
        let s = |v: &str| v.parse::<Setting>().unwrap();
        let two = [s("0.7:0:0.1:plain:1.5"), s("0.35:1:1:robust:1")];
        let e = relearn_stage_spreads(nowhere, &model, &opts, &two).unwrap_err();
        assert!(e.to_string().contains("one setting per stage"), "{e}");
        let wrong = [two[0], two[1], s("4:1:0.01:robust:1")];
        let e = relearn_stage_spreads(nowhere, &model, &opts, &wrong).unwrap_err();
        assert!(
            e.to_string()
                .contains("the 40-point stage's table has length 1"),
            "{e}"
        );
        let shifted = ReboundCorrectionOptions {
            stages: vec![40, 50],
            ..ReboundCorrectionOptions::default()
        };
        let right = [two[0], two[1], s("1:0:0.1:plain:2")];
        let e = relearn_stage_spreads(nowhere, &model, &shifted, &right).unwrap_err();
        assert!(e.to_string().contains("serve"), "{e}");
        // The right settings get as far as the data.
        let e = relearn_stage_spreads(nowhere, &model, &opts, &right).unwrap_err();
        assert!(e.to_string().contains("nonexistent"), "{e}");
    }

    /// Relearning the spreads rewrites each table's spread lines (the comment above them too) and
    /// nothing else, in order; tables and spreads must pair up.
    #[test]
    fn relearned_spreads_replace_only_the_spread_lines_of_each_table() {
        let toml = "format = 1\n\n# a\n[[rebound_correction]]\nlength = 0.5\n# The stated spread after the bounce: stale\n# stale too\nfit_scale = 1.0\nresidual_std = [1.0, 1.0, 1.0]\nrows = [\n    [1.0],\n]\n\n# b\n[[rebound_correction]]\nlength = 2\nfit_scale = 2.0\nresidual_std = [2.0, 2.0, 2.0]\nrows = [\n    [2.0],\n]\n\n[auto]\nfit_scale = 9\n";
        let out = write_stage_spreads(toml, &[spread(0.25), spread(0.125)], "cmd").unwrap();
        assert!(!out.contains("stale"), "{out}");
        assert!(
            !out.contains("fit_scale = 1.0") && !out.contains("fit_scale = 2.0"),
            "{out}"
        );
        let first = out
            .find("fit_scale = 2.500000e-1")
            .expect("the first stage's");
        let second = out
            .find("fit_scale = 1.250000e-1")
            .expect("the second stage's");
        assert!(out.find("length = 0.5").unwrap() < first);
        assert!(first < out.find("length = 2").unwrap());
        assert!(out.find("length = 2").unwrap() < second);
        assert_eq!(out.matches("residual_std = [1.000000e-1").count(), 2);
        // The time spread's factor with them, its comment above the keys, once per table.
        assert!(first < out.find("time_spread_scale = 1.875000e-1").unwrap());
        assert!(second < out.find("time_spread_scale = 9.375000e-2").unwrap());
        assert_eq!(out.matches("time_spread_scale = ").count(), 2);
        assert_eq!(
            out.matches("# The stated time spread after the bounce")
                .count(),
            2
        );
        assert_eq!(out.matches("# Relearned for the kernel above").count(), 2);
        assert_eq!(out.matches("`cmd`").count(), 2);
        // Everything else as it was: the rows, the comments above the tables, other tables' keys.
        for keep in [
            "# a\n[[rebound_correction]]",
            "# b\n",
            "    [2.0],",
            "[auto]\nfit_scale = 9\n",
        ] {
            assert!(out.contains(keep), "{keep:?} in {out}");
        }
        // Again: the same.
        assert_eq!(
            write_stage_spreads(&out, &[spread(0.25), spread(0.125)], "cmd").unwrap(),
            out
        );
        assert!(write_stage_spreads(toml, &[spread(0.25)], "cmd").is_err());
        assert!(
            write_stage_spreads(toml, &[spread(0.25), spread(0.25), spread(0.25)], "cmd").is_err()
        );
        assert!(
            write_stage_spreads(
                "[[rebound_correction]]\nlength = 1\n",
                &[spread(0.25)],
                "cmd"
            )
            .is_err()
        );
    }

    #[test]
    fn the_table_replaces_an_old_one_and_keeps_the_rest() {
        let toml = "format = 1\n[bounce]\nx = 1\n\n# old comment\n[rebound_correction]\nlength = 1\nrows = [\n    [1.0],\n]\n\n# The auto method\n[auto]\ny = 2\n";
        let out = write_table(toml, "# new\n[rebound_correction]\nlength = 2\n");
        assert!(
            !out.contains("old comment") && !out.contains("length = 1"),
            "{out}"
        );
        assert!(out.contains("# The auto method\n[auto]\ny = 2\n"), "{out}");
        assert!(
            out.ends_with("# new\n[rebound_correction]\nlength = 2\n"),
            "{out}"
        );
        // Appended when there is none, once.
        let again = write_table(&out, "# new\n[rebound_correction]\nlength = 2\n");
        assert_eq!(again, out);
        // Staged corrections (arrays of tables) replace a single one, and are replaced whole.
        let staged =
            "# a\n[[rebound_correction]]\nlength = 3\n\n# b\n[[rebound_correction]]\nlength = 4\n";
        let out = write_table(&again, staged);
        assert!(
            !out.contains("length = 2") && out.ends_with(staged),
            "{out}"
        );
        assert!(out.contains("# The auto method\n[auto]\ny = 2\n"), "{out}");
        let back = write_table(&out, "# new\n[rebound_correction]\nlength = 2\n");
        assert_eq!(back, again);
    }

    fn row(fold: usize, f0: f64, target: [f64; 2]) -> ShotRow {
        let mut features = [0.0; FEATURES];
        features[0] = f0;
        features[1] = 1.0 + 0.1 * f0;
        ShotRow {
            shot_id: format!("s{fold}-{f0}"),
            fold,
            features,
            axes: Rotation3::identity(),
            predicted: Vector3::new(0.0, 0.0, 0.25),
            truth: Vector3::new(target[0] * 0.1, target[1] * 0.1, 0.25),
            tau: 0.1,
            target,
            time_target: 0.0,
            observed_s: 0.15,
            scored: true,
            stated_fit: None,
            jacobian: nalgebra::SMatrix::zeros(),
            rebound: None,
            crossing_vel: Vector3::new(0.0, 3.0, 2.0),
            stated_tau: 0.1,
        }
    }

    /// Residuals drawn from a known velocity spread (side 0.2, forward 0.5, up 0.3 m/s) through
    /// rows whose crossings see it 0.03-0.33 s after the contact and at different headings, on top
    /// of a fit error of 10 mm that the rows state as 20 mm (the two are told apart by how the
    /// error grows with that time): maximum likelihood recovers the spread and the fit's factor,
    /// and the coverage factor keeps them near where they are.
    #[test]
    fn the_residual_spread_is_recovered_from_residuals_drawn_with_it() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut gauss = || {
            let u: f64 = rng.random::<f64>().max(1e-300);
            let v: f64 = rng.random();
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        let truth = [0.2, 0.5, 0.3];
        let mut rows = Vec::new();
        let mut errs = Vec::new();
        for i in 0..800 {
            let mut r = row(i % 4, 0.0, [0.0, 0.0]);
            let tau = 0.03 + 0.006 * (i % 50) as f64;
            let heading = 0.1 * (i % 13) as f64;
            let axes = Rotation3::from_axis_angle(&Vector3::z_axis(), heading);
            // Horizontal displacement per contact-axes velocity, with the crossing time's part of
            // the vertical error along the flight (forward: the ratio of the crossing's
            // horizontal to vertical speed, which varies from shot to shot and so tells the
            // vertical spread from the forward one).
            let up = 0.3 + 0.05 * (i % 31) as f64;
            let m = nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, up, 0.0, 0.0, 0.0);
            let full = axes.inverse().matrix() * m * tau;
            r.jacobian = full.fixed_rows::<2>(0).into_owned();
            // The fit states 20 mm where its error is 10 mm (a factor 0.5).
            r.stated_fit = Some([4e-4, 0.0, 4e-4]);
            let dv = Vector3::new(truth[0] * gauss(), truth[1] * gauss(), truth[2] * gauss());
            let e = r.jacobian * dv + nalgebra::Vector2::new(0.01 * gauss(), 0.01 * gauss());
            errs.push([e.x, e.y]);
            rows.push(r);
        }
        let pairs: Vec<(&ShotRow, [f64; 2])> = rows.iter().zip(errs).collect();
        let spread = learn_residual_spread(&pairs).expect("enough rows");
        eprintln!("{spread:?}");
        for (i, (got, want)) in spread.ml_std.iter().zip(truth).enumerate() {
            let ratio = got / want;
            assert!((0.8..1.25).contains(&ratio), "axis {i}: {spread:?}");
        }
        assert!((0.8..1.25).contains(&spread.factor), "{spread:?}");
        assert!((0.4..0.6).contains(&spread.ml_fit_scale), "{spread:?}");
        assert!((0.85..0.95).contains(&spread.ml[1]), "{spread:?}");
        assert!((spread.stored[1] - 0.9).abs() < 0.01, "{spread:?}");
        assert!(spread.fit_only[1] < 0.6, "{spread:?}");
        // Too few rows with a stated spread: none.
        assert!(learn_residual_spread(&pairs[..9]).is_none());
    }

    /// A row moved in time states its spread at the moved crossing: the fit's part carried to
    /// `tau + dt`, the velocity residual's Jacobian scaled with it, the place and `tau` kept.
    #[test]
    fn a_row_moved_in_time_states_its_spread_at_the_moved_crossing() {
        let mut r = row(0, 0.0, [0.0, 0.0]);
        let m = nalgebra::Matrix6::from_diagonal(&nalgebra::Vector6::new(
            1e-6, 1e-6, 1e-6, 0.04, 0.09, 0.16,
        ));
        let u = ReboundUncertainty::from_matrix(&m);
        r.rebound = Some(u);
        r.jacobian = nalgebra::SMatrix::<f64, 2, 3>::new(0.1, 0.0, 0.0, 0.0, 0.1, 0.15);
        r.stated_fit = Some([0.0; 3]);
        let moved = r.with_time_change(-0.02);
        let c = u
            .crossing_cov(0.08, &r.crossing_vel, &Vector3::z())
            .expect("it rises");
        assert_eq!(moved.stated_fit, Some([c[(0, 0)], c[(0, 1)], c[(1, 1)]]));
        assert!((moved.jacobian - r.jacobian * 0.8).norm() < 1e-15);
        assert_eq!((moved.tau, moved.stated_tau), (0.1, 0.08));
        assert_eq!((moved.predicted, moved.truth), (r.predicted, r.truth));
        for dt in [0.0, f64::NAN, -0.0995] {
            let same = r.with_time_change(dt);
            assert_eq!((same.stated_fit, same.stated_tau), (r.stated_fit, 0.1));
        }
    }

    /// Time errors drawn 1.5 times as wide as the rows' stated time spread: the learned factor
    /// is about 1.5 and puts at least 90 % of them, and fewer than 91 %, within the central 90 %.
    #[test]
    fn the_time_spreads_factor_covers_90_percent_of_the_crossing_times() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut gauss = || {
            let u: f64 = rng.random::<f64>().max(1e-300);
            let v: f64 = rng.random();
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        let (fit_scale, std) = (0.5, [0.1, 0.2, 0.3]);
        let mut rows = Vec::new();
        let mut residuals = Vec::new();
        for i in 0..2000 {
            let mut r = row(i % 4, 0.0, [0.0, 0.0]);
            let var_z = 1e-6 * (1 + i % 7) as f64;
            let m = nalgebra::Matrix6::from_diagonal(&nalgebra::Vector6::new(
                1e-6, 1e-6, var_z, 0.01, 0.01, 0.04,
            ));
            r.rebound = Some(ReboundUncertainty::from_matrix(&m));
            r.crossing_vel = Vector3::new(0.0, 3.0, 1.0 + 0.2 * (i % 5) as f64);
            r.stated_tau = 0.05 + 0.01 * (i % 11) as f64;
            let var = stated_time_var(&r, fit_scale, std).expect("a time spread");
            residuals.push((i, 1.5 * var.sqrt() * gauss()));
            rows.push(r);
        }
        // The stated variance: the fit's part scaled, the residual's velocity spread added.
        let r = &rows[3];
        let u = r.rebound.expect("set");
        let c = u.position_cov(r.stated_tau)[(2, 2)] * 0.25 + 0.09 * r.stated_tau * r.stated_tau;
        let want = c / (r.crossing_vel.z * r.crossing_vel.z);
        let got = stated_time_var(r, fit_scale, std).expect("a time spread");
        assert!((got - want).abs() < 1e-12 * want, "{got} vs {want}");
        let t = learn_time_spread(&rows, &residuals, fit_scale, std, 0.0).expect("enough rows");
        assert_eq!(t.n, 2000);
        assert!((1.4..1.6).contains(&t.scale), "{t:?}");
        assert!(t.unscaled[1] < 0.8, "{t:?}");
        assert!((0.9..0.91).contains(&t.stored[1]), "{t:?}");
        assert!((0.45..0.55).contains(&t.stored[0]), "{t:?}");
        // The truth's own time noise, added to every row, leaves less for the stated spread.
        let noisy = learn_time_spread(&rows, &residuals, fit_scale, std, 1e-3).expect("enough");
        assert!(noisy.scale < t.scale && noisy.stored[1] >= 0.9, "{noisy:?}");
        // A row without a stated rebound spread is left out; too few rows: none.
        let mut some = rows[..12].to_vec();
        some[0].rebound = None;
        assert!(learn_time_spread(&some, &residuals[..12], fit_scale, std, 0.0).is_some());
        some[1].rebound = None;
        some[2].rebound = None;
        assert!(learn_time_spread(&some, &residuals[..12], fit_scale, std, 0.0).is_none());
    }

    /// 40 rows over 4 folds whose side correction is 0.2 * f0: learnable from the other folds.
    fn smooth_rows() -> Vec<ShotRow> {
        (0..40)
            .map(|i| {
                let f0 = f64::from(i) / 10.0 - 2.0;
                row(i as usize % 4, f0, [0.2 * f0, -0.1])
            })
            .collect()
    }

    /// A kernel setting that learns `smooth_rows`.
    const SMOOTH: Setting = Setting {
        length: 1.0,
        linear: 1.0,
        lambda: 0.01,
        robust: false,
        clip: f64::INFINITY,
    };

    #[test]
    fn cross_validation_learns_a_smooth_dependence_and_scores_it_out_of_fold() {
        let rows = smooth_rows();
        let none = median_p90(rows.iter().map(|r| r.corrected_error([0.0, 0.0])).collect());
        let s = SMOOTH;
        let (median, _) = cross_validate(&rows, &s).expect("cv");
        assert!(
            median < 0.2 * none.0,
            "corrected {median} vs uncorrected {}",
            none.0
        );
        // The stored form predicts what the fit does.
        let all: Vec<&ShotRow> = rows.iter().collect();
        let kr = fit_rows(&all, &s).expect("fit");
        let c = to_correction(&kr, s.max_norm(&all), 0.25);
        c.validate().expect("valid");
        let x = rows[7].features;
        let (a, b) = (kr.predict(&x), c.regress(&x));
        assert!((a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12);
    }

    /// Rows whose crossing time's error depends smoothly on a feature: the time part's
    /// cross-validation scores its out-of-fold corrections well below the uncorrected errors; the
    /// stored time part predicts what its fit does; the written table carries it and reads back.
    #[test]
    fn the_time_part_learns_the_crossing_times_error_and_is_written_with_the_correction() {
        let rows: Vec<ShotRow> = smooth_rows()
            .into_iter()
            .map(|r| ShotRow {
                time_target: 0.01 * r.features[0] - 0.008,
                ..r
            })
            .collect();
        let none = median_p90(rows.iter().map(|r| r.corrected_time_error(0.0)).collect());
        let (median, p90) = cross_validate_time(&rows, &SMOOTH).expect("cv");
        assert!(median < 0.2 * none.0, "corrected {median} vs {}", none.0);
        let all: Vec<&ShotRow> = rows.iter().collect();
        let kr = fit_rows(&all, &SMOOTH).expect("fit");
        let kt = fit_time_rows(&all, &SMOOTH).expect("time fit");
        let mut c = to_correction(&kr, SMOOTH.max_norm(&all), 0.25);
        assert_eq!(c.time(), None);
        attach_time_part(&mut c, &kr, &kt, time_max(&SMOOTH, &all)).expect("same rows");
        c.validate().expect("valid");
        let x = rows[11].features;
        let want = kt.predict(&x)[0];
        assert!((c.regress_time(&x).expect("a time part") - want).abs() < 1e-12);
        // The largest training target's size clips it.
        assert!(
            (c.time_max_s.expect("set") - 0.028).abs() < 1e-9,
            "{:?}",
            c.time_max_s
        );
        // A time fit on other rows is refused.
        let other = fit_time_rows(&all[..30], &SMOOTH).expect("fit");
        assert!(attach_time_part(&mut c.clone(), &kr, &other, 0.01).is_err());
        let report = ReboundCorrectionReport {
            shots: rows.len(),
            rows: rows.len(),
            training_rows: rows.len(),
            folds: vec![0, 1, 2, 3],
            observe: 20,
            crossing_z: 0.25,
            method: "physics".into(),
            uncorrected_median_m: 0.1,
            uncorrected_p90_m: 0.2,
            target_norm_m_per_s: [0.1, 0.2, 0.3],
            median_observed_s: 0.15,
            residual_spread: None,
            scored: vec![Scored {
                setting: SMOOTH,
                median_m: 0.01,
                p90_m: 0.02,
            }],
            time_uncorrected_s: [none.0, none.1],
            time_scored: vec![TimeScored {
                setting: SMOOTH,
                median_s: median,
                p90_s: p90,
            }],
            correction: Some(c.clone()),
        };
        let table = render_table(&report, "cmd", false).expect("a table");
        assert!(
            table.contains("# The crossing time's correction"),
            "{table}"
        );
        #[derive(serde::Deserialize)]
        struct File {
            rebound_correction: ReboundCorrection,
        }
        let back: File = toml::from_str(&table).expect("reads back");
        let b = back.rebound_correction;
        b.validate().expect("valid");
        let (t, u) = (b.time().expect("written"), c.time().expect("kept"));
        assert_eq!((t.length, t.linear), (u.length, u.linear));
        assert!((t.intercept / u.intercept - 1.0).abs() < 1e-6);
        assert_eq!(t.alpha.len(), u.alpha.len());
        for (a, b) in t.alpha.iter().zip(u.alpha) {
            assert!((a - b).abs() <= 1e-6 * b.abs(), "{a} vs {b}");
        }
        assert!((b.regress_time(&x).expect("a time part") - want).abs() < 1e-6);
        // Without its time part, nothing of it is written.
        let plain = ReboundCorrectionReport {
            correction: Some(to_correction(&kr, SMOOTH.max_norm(&all), 0.25)),
            ..report
        };
        let table = render_table(&plain, "cmd", false).expect("a table");
        assert!(!table.contains("time_"), "{table}");
    }

    #[test]
    fn neighbouring_rows_train_but_are_not_scored() {
        let s = SMOOTH;
        let rows = smooth_rows();
        let alone = cross_validate(&rows, &s).expect("cv");
        // Unscored rows whose crossings are far off (and whose targets agree with the scored
        // rows') leave the score alone: they are not scored, and they teach the same dependence.
        let mut with = rows.clone();
        for r in &rows {
            let mut n = r.clone();
            n.scored = false;
            n.features[0] += 0.01;
            n.target = [0.2 * n.features[0], -0.1];
            n.predicted.x += 5.0;
            n.truth = n.predicted + Vector3::new(n.target[0] * n.tau, n.target[1] * n.tau, 0.0);
            with.push(n);
        }
        let both = cross_validate(&with, &s).expect("cv");
        assert!(both.0 < 2.0 * alone.0 + 1e-3, "{both:?} vs {alone:?}");
        assert!(both.1 < 1.0, "far-off unscored rows were scored: {both:?}");
        // Wrong unscored targets do change the fit (they train it).
        for r in with.iter_mut().filter(|r| !r.scored) {
            r.target = [-3.0, 3.0];
        }
        let wrong = cross_validate(&with, &s).expect("cv");
        assert!(wrong.0 > alone.0 + 0.01, "{wrong:?} vs {alone:?}");
    }

    #[test]
    fn one_fold_is_refused() {
        let rows: Vec<ShotRow> = (0..5).map(|i| row(0, f64::from(i), [0.0, 0.0])).collect();
        let s = Setting {
            length: 1.0,
            linear: 0.0,
            lambda: 1.0,
            robust: false,
            clip: 1.0,
        };
        assert!(cross_validate(&rows, &s).is_err());
    }

    /// The stages' ellipses are the quantiles of all their rows' distances together.
    #[test]
    fn the_stages_ellipses_pool_their_rows() {
        let (a, mut b) = (spread(0.25), spread(0.25));
        b.spread.stored_d2 = vec![16.0, 32.0];
        let pooled: Vec<f64> = vec![0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0];
        assert_eq!(
            stage_ellipses(&[a.clone(), b]),
            crate::accuracy::ellipse_quantiles(&pooled)
        );
        assert_eq!(
            stage_ellipses(&[a]),
            crate::accuracy::ellipse_quantiles(&[0.5, 1.0, 2.0, 4.0, 8.0])
        );
        assert_eq!(stage_ellipses(&[]), None);
    }

    /// The carried flight's ellipses go into `[bounce]` once under their comment, however often
    /// they are written, and the rest of the file stays.
    #[test]
    fn the_carried_flights_ellipses_are_written_into_bounce_once() {
        let toml = "format = 1\n\n[bounce]\nrestitution = 0.9\n\n# about the surface\n[bounce.surface]\nz0 = 0.0\n";
        let once = write_rebound_ellipses(toml, &[1.0, 2.0, 4.6, 6.5, 15.0], 374, "cmd A")
            .expect("written");
        assert_eq!(
            once,
            "format = 1\n\n[bounce]\nrestitution = 0.9\n# The stated spread's ellipses at 50 / 75 / 90 / 95 / 99 % (rebound-correction --spreads-only --write):\n#   the squared Mahalanobis distances that held them of 374 training crossings:\n#   cmd A\nrebound_ellipse_mahalanobis2 = [1.0, 2.0, 4.6, 6.5, 15.0]\n\n# about the surface\n[bounce.surface]\nz0 = 0.0\n"
        );
        let twice = write_rebound_ellipses(&once, &[1.1, 2.0, 4.6, 6.5, 15.0], 374, "cmd B")
            .expect("written");
        assert_eq!(
            twice,
            once.replace("cmd A", "cmd B")
                .replace("[1.0, 2.0", "[1.1, 2.0")
        );
        assert!(write_rebound_ellipses("[constants]\n", &[1.0; 5], 1, "cmd").is_err());
    }
}
