//! `balltraj served-crossing-cv`: the served chain on the published table-tennis comparison of
//! tt-aarinkhadpe by cross-validation over its folds, every learned part refitted per fold.
//!
//! For each published fold k, a copy of the base model is refitted on the other folds' shots only,
//! in the order the shipped model was built:
//! 1. the table plane: least squares through the observed first contacts of the training shots
//!    (`bounce_predict::fit_plane`), as `[bounce.surface]` (with `level_surface`, gravity follows it);
//! 2. the physics priors (`physics::fit::calibrate_priors` on the training shots' whole pre-bounce
//!    flights, in that gravity): Magnus mean and spread, drag mean and spread (the post-bounce drag
//!    without a fit is the drag mean);
//! 3. the linear bounce map (`bounce_map::learn_bounce_map`, ridge lambda of the options);
//! 4. the rebound correction (`rebound_correction::learn_rebound_correction`, its own inner
//!    leave-one-fold-out choice of settings over the training folds).
//!
//! Fold k's shots are then streamed through the refitted model in process as a session does (their
//! first `observe` points) and scored as `balltraj replay --protocol bounce-crossing` scores them:
//! the 3D distance from where the served post-bounce samples rise through `crossing_z` to where the
//! recorded ball was at the published crossing time. A shot with a truth whose prediction never
//! crosses is missing. The base model's other constants (spin decay, position noise, the fit
//! window, the bounce map's lambda) are not refitted. Training-path code: it allocates.
use std::path::Path;

use balltraj_predictor::bounce_predict::{fit_plane, position_at, rising_crossing};
use balltraj_predictor::model::{SeedModel, SurfacePlane};
use balltraj_predictor::physics::fit::{PhysicsParams, calibrate_priors};
use balltraj_predictor::{Method, Point};
use nalgebra::Vector3;
use serde::Serialize;

use crate::accuracy::{CoverageSample, first_bounce, percentile};
use crate::bounce_map::{
    BounceMapOptions, learn_bounce_map, served_bounce, served_bounce_params, served_setup,
};
use crate::crossing::{CrossingError, evaluated_shots};
use crate::intercept_score::{GAUSSIAN_HALF_WIDTH_50, GAUSSIAN_HALF_WIDTH_90, share_within};
use crate::rebound_correction::{ReboundCorrectionOptions, StageKey, learn_staged};

/// What to cross-validate.
#[derive(Debug, Clone, PartialEq)]
pub struct ServedCvOptions {
    /// Points of each shot the learned parts are learned from (the protocol's `--observe`).
    pub observe: usize,
    /// Points of each test shot streamed to the predictor when it is scored; `None`: `observe`.
    /// A session predicts at every point, so a correction learned at 20 points serves later updates
    /// too: this scores them. A test shot whose first bounce is seen within these points is left
    /// out (counted in `bounced_before`), as `balltraj replay --protocol bounce-crossing` leaves it
    /// out: its prediction would start after the bounce.
    pub score_observe: Option<usize>,
    /// Height whose rising crossing after the bounce is scored.
    pub crossing_z: f64,
    /// The served method that is scored and that the map and the correction are learned on.
    pub method: Method,
    /// Learn the map and the correction on this method's chain instead (`None`: `method`): how the
    /// shipped model, learned on physics, serves auto.
    pub learn_method: Option<Method>,
    /// Ridge lambda of the bounce map.
    pub map_lambda: f64,
    /// Learn and apply the rebound correction (off: the chain without it).
    pub correction: bool,
    /// More numbers of points the correction is learned at, each a correction of its own for the
    /// updates that have observed as much (`ReboundCorrectionOptions::stages`).
    pub correction_stages: Vec<usize>,
    /// How the stages divide the updates (`ReboundCorrectionOptions::stage_key`).
    pub correction_stage_key: StageKey,
    /// `ReboundCorrectionOptions::neighbours`.
    pub correction_neighbours: usize,
    /// Learn the correction's crossing time part too (`ReboundCorrectionOptions::time`).
    pub time_correction: bool,
    /// Height of the ball's centre at the surface, for splitting off each training flight's
    /// pre-bounce part for the physics priors (the data set's `surface_z`).
    pub surface_z: f64,
}

impl Default for ServedCvOptions {
    fn default() -> Self {
        Self {
            observe: 20,
            score_observe: None,
            crossing_z: 0.25,
            method: Method::Physics,
            learn_method: None,
            map_lambda: 1e-3,
            correction: true,
            correction_stages: Vec::new(),
            correction_stage_key: StageKey::Points,
            correction_neighbours: 0,
            time_correction: true,
            surface_z: 0.0,
        }
    }
}

/// One test fold.
#[derive(Debug, Clone, Serialize)]
pub struct FoldScore {
    pub fold: usize,
    pub train_shots: usize,
    pub test_shots: usize,
    /// Test shots scored, and those with a truth whose prediction never crossed.
    pub scored: usize,
    pub missing: usize,
    /// Test shots left out because they bounce within the scored points.
    pub bounced_before: usize,
    pub median_m: Option<f64>,
    /// The refitted parts: plane (z0, slope_x, slope_y), Magnus prior mean and spread, drag mean
    /// and spread, rows of the correction (0: none learned).
    pub plane: [f64; 3],
    pub magnus_prior_mean: [f64; 3],
    pub magnus_prior_std: f64,
    pub drag_k: f64,
    pub drag_prior_std: f64,
    pub correction_rows: usize,
}

/// One scored shot.
#[derive(Debug, Clone, Serialize)]
pub struct ShotScore {
    pub shot_id: String,
    pub fold: usize,
    /// `None`: missing.
    pub error_m: Option<f64>,
    /// The horizontal crossing error's squared Mahalanobis distance in the spread the served
    /// bounce states there, when it states one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mahalanobis2: Option<f64>,
    /// The crossing time's error, truth (the published crossing time) minus prediction, seconds.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub time_error_s: Option<f64>,
    /// The crossing time's error over the time spread the served bounce states there (as the
    /// intercepts after the bounce state it), when it states one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub time_z: Option<f64>,
}

/// The whole cross-validation.
#[derive(Debug, Clone, Serialize)]
pub struct ServedCvReport {
    pub method: String,
    pub observe: usize,
    /// Points of each test shot scored.
    pub score_observe: usize,
    pub crossing_z: f64,
    pub correction: bool,
    pub scored: usize,
    /// Test shots left out because they bounce within the scored points.
    pub bounced_before: usize,
    pub missing: usize,
    pub median_m: Option<f64>,
    pub p90_m: Option<f64>,
    /// The crossing time's error over the scored shots: median and 90th percentile of its size,
    /// and the median of truth minus prediction (positive: the prediction is early), ms.
    pub time_median_ms: Option<f64>,
    pub time_p90_ms: Option<f64>,
    pub time_bias_ms: Option<f64>,
    /// Of the scored shots, those whose served bounce stated its spread, and the fractions of
    /// those inside the stated 50 % and 90 % ellipses of the crossing (horizontal).
    pub uncertainty_n: usize,
    pub within_50: Option<f64>,
    pub within_90: Option<f64>,
    /// Of the scored shots, those whose served bounce stated a time spread at the crossing, and
    /// the fractions of those whose time error is within its central 50 % and 90 %.
    pub time_uncertainty_n: usize,
    pub time_within_50: Option<f64>,
    pub time_within_90: Option<f64>,
    pub folds: Vec<FoldScore>,
    pub shots: Vec<ShotScore>,
}

/// The base model refitted on the shots of `train` folds (see the module documentation).
fn refit(
    data: &Path,
    base: &SeedModel,
    train: &[usize],
    contacts: &[Vector3<f64>],
    flights: &[&[Point]],
    opts: &ServedCvOptions,
) -> Result<SeedModel, CrossingError> {
    let mut bounce = served_bounce_params(base, opts.observe, "cross-validate")?;
    let plane = fit_plane(contacts)
        .map_err(|e| CrossingError::Data(format!("table plane from the training bounces: {e}")))?;
    bounce.surface = Some(SurfacePlane {
        z0: plane.a,
        slope_x: plane.b,
        slope_y: plane.c,
    });
    bounce.map = None;
    let mut model = SeedModel {
        bounce: Some(bounce),
        rebound_correction: Vec::new(),
        ..base.clone()
    };
    let priors = calibrate_priors(
        flights,
        &PhysicsParams::from_model(&model),
        model.frame_gravity(),
    )
    .map_err(|e| CrossingError::Data(format!("physics priors: {e}")))?;
    model.physics.magnus_prior_mean = priors.magnus_prior_mean;
    model.physics.magnus_prior_std = priors.magnus_prior_std;
    model.physics.drag_prior_std = priors.drag_prior_std;
    model.drag_k = priors.drag_k;
    bounce.drag_k = priors.drag_k;
    model.bounce = Some(bounce);
    let map = learn_bounce_map(
        data,
        &model,
        &BounceMapOptions {
            folds: train.to_vec(),
            observe: opts.observe,
            lambda: opts.map_lambda,
            method: opts.learn_method.unwrap_or(opts.method),
            ..BounceMapOptions::default()
        },
    )?;
    bounce.map = Some(map.map);
    model.bounce = Some(bounce);
    if opts.correction {
        let reports = learn_staged(
            data,
            &model,
            &ReboundCorrectionOptions {
                folds: train.to_vec(),
                observe: opts.observe,
                stages: opts.correction_stages.clone(),
                stage_key: opts.correction_stage_key,
                neighbours: opts.correction_neighbours,
                crossing_z: opts.crossing_z,
                time: opts.time_correction,
                method: opts.learn_method.unwrap_or(opts.method),
                ..ReboundCorrectionOptions::default()
            },
        )?;
        model.rebound_correction = reports.into_iter().filter_map(|r| r.correction).collect();
    }
    model
        .validate()
        .map_err(|e| CrossingError::Data(format!("refitted model: {e}")))?;
    Ok(model)
}

/// Runs the cross-validation over every published fold of the data set at `data`, refitting
/// `base` (which must have a `[bounce]`) for each.
pub fn served_cv(
    data: &Path,
    base: &SeedModel,
    opts: &ServedCvOptions,
) -> Result<ServedCvReport, CrossingError> {
    served_bounce_params(base, opts.observe, "cross-validate")?;
    let score_observe = opts.score_observe.unwrap_or(opts.observe);
    if score_observe < 2 {
        return Err(CrossingError::Data(format!(
            "scoring needs 2 observed points or more, got {score_observe}"
        )));
    }
    let shots = evaluated_shots(data, opts.observe)?;
    let mut folds: Vec<usize> = shots.iter().map(|s| s.fold).collect();
    folds.sort_unstable();
    folds.dedup();
    if folds.len() < 2 {
        return Err(CrossingError::Data(
            "cross-validation needs shots of 2 folds or more".into(),
        ));
    }
    let mut fold_scores = Vec::new();
    let mut scores = Vec::new();
    for &k in &folds {
        let train: Vec<usize> = folds.iter().copied().filter(|f| *f != k).collect();
        let train_shots: Vec<_> = shots.iter().filter(|s| s.fold != k).collect();
        let contacts: Vec<Vector3<f64>> = train_shots
            .iter()
            .filter_map(|s| s.bounce.map(|b| b.pos))
            .collect();
        let flights: Vec<&[Point]> = train_shots
            .iter()
            .filter_map(|s| {
                first_bounce(&s.points, opts.surface_z).map(|t| &s.points[..=t.last_index])
            })
            .collect();
        let model = refit(data, base, &train, &contacts, &flights, opts)
            .map_err(|e| CrossingError::Data(format!("fold {k}: {e}")))?;
        let bounce = served_bounce_params(&model, opts.observe, "cross-validate")?;
        let (setup, popts) = served_setup(&model, bounce, opts.method, 0.005, 2.0);
        let test: Vec<_> = shots.iter().filter(|s| s.fold == k).collect();
        let mut errors = Vec::new();
        let mut missing = 0;
        let mut bounced_before = 0;
        for shot in &test {
            let Some((t_true, truth)) = shot
                .crossing_t
                .and_then(|t| Some((t, position_at(&shot.points, t)?)))
            else {
                continue;
            };
            let seen = score_observe.min(shot.points.len());
            if score_observe != opts.observe
                && first_bounce(&shot.points, opts.surface_z)
                    .is_some_and(|b| b.last_index + 1 < seen)
            {
                bounced_before += 1;
                continue;
            }
            let obs = &shot.points[..seen];
            let cont = served_bounce(&model, &setup, &popts, obs);
            let crossing = cont.as_ref().and_then(|cont| {
                let contact = cont.samples.first()?;
                rising_crossing(&cont.samples, opts.crossing_z, contact.t)
            });
            let error_m = crossing.map(|c| (Vector3::new(c.x, c.y, c.z) - truth).norm());
            let time_error_s = crossing.map(|c| t_true - c.t);
            let stated = match (&cont, crossing) {
                (Some(cont), Some(c)) => cont
                    .contact
                    .and_then(|k| Some((k.point.t, k.uncertainty?)))
                    .map(|(t_c, u)| (u, t_c, cont, c)),
                _ => None,
            };
            let time_z = stated.and_then(|(u, t_c, cont, c)| {
                let (var, _) = u.level_crossing_time(&cont.samples, t_c, &c)?;
                let z = (t_true - c.t) / var.sqrt();
                (var > 0.0 && z.is_finite()).then_some(z)
            });
            let mahalanobis2 = match (&cont, crossing) {
                (Some(cont), Some(c)) => cont
                    .contact
                    .and_then(|k| Some((k.point.t, k.uncertainty?)))
                    .and_then(|(t_c, u)| u.level_crossing_spread(&cont.samples, t_c, &c))
                    .and_then(|stated| {
                        CoverageSample {
                            error: [truth.x - c.x, truth.y - c.y],
                            stated,
                            truth: [0.0; 3],
                            time: None,
                        }
                        .mahalanobis2(1.0)
                    }),
                _ => None,
            };
            match error_m {
                Some(e) => errors.push(e),
                None => missing += 1,
            }
            scores.push(ShotScore {
                shot_id: shot.shot_id.clone(),
                fold: k,
                error_m,
                mahalanobis2,
                time_error_s,
                time_z,
            });
        }
        let p = &model.physics;
        // The refit always sets the surface.
        let surface = bounce.surface.unwrap_or(SurfacePlane {
            z0: f64::NAN,
            slope_x: f64::NAN,
            slope_y: f64::NAN,
        });
        fold_scores.push(FoldScore {
            fold: k,
            train_shots: train_shots.len(),
            test_shots: test.len(),
            scored: errors.len(),
            missing,
            bounced_before,
            median_m: percentile(&errors, 0.5),
            plane: [surface.z0, surface.slope_x, surface.slope_y],
            magnus_prior_mean: p.magnus_prior_mean,
            magnus_prior_std: p.magnus_prior_std,
            drag_k: model.drag_k,
            drag_prior_std: p.drag_prior_std,
            correction_rows: model.rebound_correction.iter().map(|c| c.rows.len()).sum(),
        });
    }
    let errors: Vec<f64> = scores.iter().filter_map(|s| s.error_m).collect();
    let d2: Vec<f64> = scores.iter().filter_map(|s| s.mahalanobis2).collect();
    let dt: Vec<f64> = scores.iter().filter_map(|s| s.time_error_s).collect();
    let dt_abs: Vec<f64> = dt.iter().map(|e| e.abs()).collect();
    let within = |q: f64| {
        let limit = -2.0 * (1.0 - q).ln();
        (!d2.is_empty())
            .then(|| d2.iter().filter(|&&d| d <= limit).count() as f64 / d2.len() as f64)
    };
    let time_z: Vec<f64> = scores.iter().filter_map(|s| s.time_z).collect();
    Ok(ServedCvReport {
        time_uncertainty_n: time_z.len(),
        time_within_50: share_within(&time_z, GAUSSIAN_HALF_WIDTH_50),
        time_within_90: share_within(&time_z, GAUSSIAN_HALF_WIDTH_90),
        uncertainty_n: d2.len(),
        within_50: within(0.5),
        within_90: within(0.9),
        method: opts.method.as_str().to_string(),
        observe: opts.observe,
        score_observe,
        crossing_z: opts.crossing_z,
        correction: opts.correction,
        scored: errors.len(),
        bounced_before: fold_scores.iter().map(|f| f.bounced_before).sum(),
        missing: scores.len() - errors.len(),
        median_m: percentile(&errors, 0.5),
        p90_m: percentile(&errors, 0.9),
        time_median_ms: percentile(&dt_abs, 0.5).map(|s| s * 1e3),
        time_p90_ms: percentile(&dt_abs, 0.9).map(|s| s * 1e3),
        time_bias_ms: percentile(&dt, 0.5).map(|s| s * 1e3),
        folds: fold_scores,
        shots: scores,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use balltraj_predictor::model::{BallConstants, BounceParams};
    use balltraj_predictor::physics::balls;

    fn base() -> SeedModel {
        let mut m = SeedModel::with_constant_targets(
            "table_tennis",
            BallConstants {
                c_y2: -4.6,
                c_z3: -53.0,
            },
            [0.0; 3],
        );
        m.drag_k = balls::TABLE_TENNIS.aero().drag_k;
        m.bounce = Some(BounceParams::from_spec(&balls::TABLE_TENNIS));
        m
    }

    /// Staged: a second correction learned at 24 points, each serving its own range of updates (by
    /// points, or by observed duration), and the folds scored after 24 points.
    #[test]
    fn staged_corrections_are_learned_per_fold_and_later_updates_are_scored() {
        let dir = tempfile::tempdir().expect("temp dir");
        crate::crossing::tests::synthetic_dataset_of(dir.path(), 25);
        let opts = ServedCvOptions {
            surface_z: 0.03,
            correction_stages: vec![24],
            score_observe: Some(24),
            ..ServedCvOptions::default()
        };
        let report = served_cv(dir.path(), &base(), &opts).expect("cross-validation");
        assert_eq!(report.score_observe, 24);
        assert_eq!(
            report.scored + report.missing + report.bounced_before,
            25,
            "{report:?}"
        );
        assert!(report.scored > 0, "{report:?}");
        // The shipped learner's stages: ordered, adjacent, non-overlapping ranges.
        let data = dir.path();
        let mut model = base();
        model.bounce.as_mut().expect("bounce").surface = Some(SurfacePlane {
            z0: 0.03,
            slope_x: 0.0,
            slope_y: 0.0,
        });
        let learn = |stage_key| {
            learn_staged(
                data,
                &model,
                &ReboundCorrectionOptions {
                    stages: vec![24],
                    stage_key,
                    ..ReboundCorrectionOptions::default()
                },
            )
            .expect("staged")
        };
        let kept_of = |reports: &[crate::rebound_correction::ReboundCorrectionReport]| {
            let kept: Vec<_> = reports
                .iter()
                .filter_map(|r| r.correction.clone())
                .collect();
            balltraj_predictor::rebound_correction::validate_all(&kept).expect("valid stages");
            kept
        };
        // By points (the default): halfway between 20 and 24, no durations.
        let reports = learn(StageKey::Points);
        assert_eq!(reports.len(), 2);
        let kept = kept_of(&reports);
        let [a, b] = &kept[..] else {
            panic!("both stages keep a correction: {reports:?}");
        };
        assert_eq!((a.points_from, a.points_below), (None, Some(22)));
        assert_eq!((b.points_from, b.points_below), (Some(22), None));
        assert!(a.observed_below_s.is_none() && b.observed_from_s.is_none());
        // By duration: at the geometric mean of the stages' median durations.
        let reports = learn(StageKey::Duration);
        assert!(reports[0].median_observed_s < reports[1].median_observed_s);
        let kept = kept_of(&reports);
        let [a, b] = &kept[..] else {
            panic!("both stages keep a correction: {reports:?}");
        };
        assert_eq!(a.observed_from_s, None);
        assert_eq!(a.observed_below_s, b.observed_from_s);
        assert_eq!(b.observed_below_s, None);
        assert!(a.points_below.is_none() && b.points_from.is_none());
        let bound = a.observed_below_s.expect("bounded");
        let gm = (reports[0].median_observed_s * reports[1].median_observed_s).sqrt();
        assert!((bound - gm).abs() < 1e-12, "{bound} {gm}");
    }

    /// Simulated shots (topspin of several rates on the last 15) on a level plane at 3 cm: every fold refits the plane there, learns
    /// a map and a correction from its 20 training shots, and predicts its 5 test shots' crossings
    /// closely.
    #[test]
    fn every_fold_is_refitted_on_the_others_and_its_shots_are_scored() {
        let dir = tempfile::tempdir().expect("temp dir");
        crate::crossing::tests::synthetic_dataset_of(dir.path(), 25);
        let opts = ServedCvOptions {
            surface_z: 0.03,
            ..ServedCvOptions::default()
        };
        let report = served_cv(dir.path(), &base(), &opts).expect("cross-validation");
        assert_eq!(report.folds.len(), 5);
        assert_eq!((report.scored, report.missing), (25, 0), "{report:?}");
        for f in &report.folds {
            assert_eq!((f.train_shots, f.test_shots), (20, 5), "{f:?}");
            assert!((f.plane[0] - 0.03).abs() < 0.002, "{f:?}");
            assert!(f.plane[1].abs() < 0.01 && f.plane[2].abs() < 0.01, "{f:?}");
            assert!(f.correction_rows > 0, "{f:?}");
        }
        let median = report.median_m.expect("scored");
        assert!(median < 0.02, "median {median} m");
        // Without the correction the same folds are scored too.
        let plain = served_cv(
            dir.path(),
            &base(),
            &ServedCvOptions {
                correction: false,
                ..opts
            },
        )
        .expect("cross-validation");
        assert_eq!(plain.scored, 25);
        assert!(plain.folds.iter().all(|f| f.correction_rows == 0));
    }

    #[test]
    fn a_model_without_a_bounce_is_refused() {
        let dir = tempfile::tempdir().expect("temp dir");
        let mut m = base();
        m.bounce = None;
        let e = served_cv(dir.path(), &m, &ServedCvOptions::default()).unwrap_err();
        assert!(e.to_string().contains("no [bounce]"), "{e}");
    }
}
