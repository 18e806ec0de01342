//! `balltraj rebound-spread`: learns the stated spread after the bounce of a model without learned
//! correction stages (`[bounce] rebound_fit_scale` and `rebound_velocity_std`) from recordings that
//! bounce, simulated or real: the training flights of the simulated balls.
//!
//! Each recording's first `observe` points (for every count of `observe`, pooled) are streamed
//! through the predictor in process as a session does (the model's method, its `[bounce]`, the
//! server's default step and horizon), with the spread the physics fit alone states after the bounce
//! (factor 1, no residual). Where the served post-bounce samples rise through `crossing_z` is
//! compared with where the recorded ball did (its first rising crossing after its first bounce,
//! `bounce_crossing::recorded_crossing`: the replay protocol's truth). A recording that has bounced
//! within the observed points is left out at that count. The factor on the fit's spread and the
//! rebound velocity's residual spread are then the maximum-likelihood ones on the horizontal
//! crossing errors, scaled together so that 90 % fall inside their stated 90 % ellipse
//! (`rebound_correction::learn_residual_spread_with_noise`, the learner of the correction stages'
//! spread), with the recordings' own noise added to each error's covariance.
//! Training-path code: it allocates. It owns no CLI parsing.
use std::path::{Path, PathBuf};

use balltraj_predictor::Method;
use balltraj_predictor::model::SeedModel;
use serde::Serialize;

use crate::accuracy::percentile;
use crate::bounce_crossing::{bounced_within, recorded_crossing_point};
use crate::bounce_map::served_setup;
use crate::calibrate_auto::{CalibrateError, rewrite_model, rewrite_table_keys};
use crate::crossing::CrossingError;
use crate::rebound_correction::{
    ResidualSpread, ShotRow, fit_spread_bounce, learn_residual_spread_with_noise,
    learn_time_spread, served_row, spread_coverage,
};
use crate::recording::Dataset;

/// What to learn from.
#[derive(Debug, Clone, PartialEq)]
pub struct ReboundSpreadOptions {
    /// Numbers of points each recording is observed with (each count's updates pooled).
    pub observe: Vec<usize>,
    /// Height whose rising crossing after the bounce is scored.
    pub crossing_z: f64,
    /// The method served (its physics fit states the spread).
    pub method: Method,
    /// The recordings' own position noise, metres (per axis).
    pub truth_noise_m: f64,
    /// Prediction grid and horizon (the server's defaults: 5 ms, 2 s).
    pub step: f64,
    pub horizon: f64,
}

impl Default for ReboundSpreadOptions {
    fn default() -> Self {
        Self {
            observe: vec![40, 60, 80, 100],
            crossing_z: 0.25,
            method: Method::Auto,
            truth_noise_m: 0.002,
            step: 0.005,
            horizon: 2.0,
        }
    }
}

/// One count's rows and how the spreads cover them.
#[derive(Debug, Clone, Serialize)]
pub struct ObserveCoverage {
    pub observe: usize,
    /// Recordings scored at this count (crossing predicted, spread stated).
    pub n: usize,
    /// Recordings that had bounced within the observed points (left out).
    pub bounced_before: usize,
    /// Median horizontal crossing error, metres.
    pub median_m: Option<f64>,
    /// Inside the stated 50 % and 90 % ellipses: the fit's spread alone, and the learned one.
    pub fit_only: [f64; 2],
    pub learned: [f64; 2],
}

/// What `learn_rebound_spread` found.
#[derive(Debug, Clone, Serialize)]
pub struct ReboundSpreadReport {
    pub data: PathBuf,
    pub recordings: usize,
    /// Recordings with a true crossing.
    pub with_truth: usize,
    pub crossing_z: f64,
    pub method: String,
    pub truth_noise_m: f64,
    /// The pooled fit (`fit_scale`, `residual_std`: what `--write` stores).
    pub spread: ResidualSpread,
    pub per_observe: Vec<ObserveCoverage>,
}

/// Learns the spread after the bounce of `model` from the recordings of `dataset`.
pub fn learn_rebound_spread(
    dataset: &Dataset,
    model: &SeedModel,
    opts: &ReboundSpreadOptions,
) -> Result<ReboundSpreadReport, CrossingError> {
    if !model.rebound_correction.is_empty() {
        return Err(CrossingError::Data(format!(
            "model {}/{} has learned correction stages ([[rebound_correction]]), which state their own spread (balltraj rebound-correction learns it)",
            model.ball_type, model.version
        )));
    }
    if opts.observe.is_empty() {
        return Err(CrossingError::Data("no --observe count given".into()));
    }
    if !(opts.crossing_z.is_finite() && opts.truth_noise_m.is_finite() && opts.truth_noise_m >= 0.0)
    {
        return Err(CrossingError::Data(format!(
            "--crossing-z {} must be finite and --truth-noise-mm {} finite and >= 0",
            opts.crossing_z,
            opts.truth_noise_m * 1e3
        )));
    }
    let recordings: Vec<_> = dataset.recordings().collect();
    let truths: Vec<_> = recordings
        .iter()
        .map(|r| recorded_crossing_point(r, opts.crossing_z, None))
        .collect();
    let with_truth = truths.iter().filter(|t| t.is_some()).count();
    let mut rows: Vec<(usize, ShotRow)> = Vec::new();
    let mut bounced = vec![0usize; opts.observe.len()];
    for (oi, &observe) in opts.observe.iter().enumerate() {
        let bounce = fit_spread_bounce(model, observe, "learn the spread of")?;
        let (setup, popts) = served_setup(model, bounce, opts.method, opts.step, opts.horizon);
        for (rec, truth) in recordings.iter().zip(&truths) {
            let Some(truth) = truth else {
                continue;
            };
            let n = observe.min(rec.points.len());
            if bounced_within(rec, n) {
                bounced[oi] += 1;
                continue;
            }
            let obs = &rec.points[..n];
            if let Some(row) = served_row(model, &setup, &popts, obs, truth, opts.crossing_z) {
                rows.push((
                    oi,
                    ShotRow {
                        shot_id: rec.name.clone(),
                        ..row
                    },
                ));
            }
        }
    }
    let residual = |r: &ShotRow| {
        let e = r.truth - r.predicted;
        [e.x, e.y]
    };
    let pairs: Vec<(&ShotRow, [f64; 2])> = rows.iter().map(|(_, r)| (r, residual(r))).collect();
    let mut spread =
        learn_residual_spread_with_noise(&pairs, opts.truth_noise_m).ok_or_else(|| {
            CrossingError::Data(format!(
                "{} crossings with a stated spread: at least 10 are needed",
                pairs.iter().filter(|(r, _)| r.stated_fit.is_some()).count()
            ))
        })?;
    // The time's factor, on the same crossings' times (truth minus predicted).
    let plain: Vec<ShotRow> = rows.iter().map(|(_, r)| r.clone()).collect();
    let times: Vec<(usize, f64)> = plain
        .iter()
        .enumerate()
        .map(|(i, r)| (i, r.time_target))
        .collect();
    spread.time = learn_time_spread(
        &plain,
        &times,
        spread.fit_scale,
        spread.residual_std,
        opts.truth_noise_m,
    );
    let noise2 = opts.truth_noise_m * opts.truth_noise_m;
    let cover = |sel: &[&(usize, ShotRow)], fit_scale: f64, std: [f64; 3]| -> [f64; 2] {
        let rows: Vec<(&ShotRow, [f64; 3], [f64; 2])> = sel
            .iter()
            .filter_map(|(_, r)| Some((r, r.stated_fit?, residual(r))))
            .collect();
        spread_coverage(&rows, fit_scale, std, noise2)
    };
    let per_observe = opts
        .observe
        .iter()
        .enumerate()
        .map(|(oi, &observe)| {
            let sel: Vec<&(usize, ShotRow)> = rows
                .iter()
                .filter(|(o, r)| *o == oi && r.stated_fit.is_some())
                .collect();
            let errors: Vec<f64> = sel
                .iter()
                .map(|(_, r)| {
                    let e = residual(r);
                    e[0].hypot(e[1])
                })
                .collect();
            ObserveCoverage {
                observe,
                n: sel.len(),
                bounced_before: bounced[oi],
                median_m: percentile(&errors, 0.5),
                fit_only: cover(&sel, 1.0, [0.0; 3]),
                learned: cover(&sel, spread.fit_scale, spread.residual_std),
            }
        })
        .collect();
    Ok(ReboundSpreadReport {
        data: dataset.dir.clone(),
        recordings: recordings.len(),
        with_truth,
        crossing_z: opts.crossing_z,
        method: opts.method.as_str().to_string(),
        truth_noise_m: opts.truth_noise_m,
        spread,
        per_observe,
    })
}

/// The comment line `rebound-spread --write` puts above the keys it writes.
/// The `[bounce]` key of the carried spread's ellipses at the levels 50 / 75 / 90 / 95 / 99 %.
pub const ELLIPSES_LINE: &str = "rebound_ellipse_mahalanobis2";

const SPREAD_COMMENT: &str =
    "# The stated spread after the bounce (balltraj rebound-spread --write):";

/// `text` (a model.toml) with `rebound_fit_scale` and `rebound_velocity_std` of `spread` at the end
/// of its `[bounce]` table's keys, under a comment naming `command` (an earlier pair and comment of
/// this writer removed). Errors when the file has no `[bounce]` table.
pub fn write_rebound_spread(
    text: &str,
    spread: &ResidualSpread,
    command: &str,
) -> Result<String, CalibrateError> {
    let s = spread.residual_std;
    let ellipses =
        crate::accuracy::ellipse_quantiles(&spread.stored_d2).map_or_else(String::new, |t| {
            format!(
                "{ELLIPSES_LINE} = {}\n",
                crate::calibrate_auto::toml_array(&t)
            )
        });
    let time = spread.time.as_ref().map_or((String::new(), String::new()), |t| {
        (
            format!(
                "#   the stated time's std times rebound_time_spread_scale: {:.0} % / {:.0} % of {} crossing times within the\n#   central 50 % / 90 % ({:.0} % / {:.0} % unscaled);\n",
                100.0 * t.stored[0],
                100.0 * t.stored[1],
                t.n,
                100.0 * t.unscaled[0],
                100.0 * t.unscaled[1]
            ),
            format!("rebound_time_spread_scale = {:.6e}\n", t.scale),
        )
    });
    let block = format!(
        "{SPREAD_COMMENT}\n#   the physics fit's part times rebound_fit_scale plus rebound_velocity_std (side, forward, up; m/s);\n#   {:.0} % / {:.0} % of {} training crossings inside the stated 50 % / 90 % ellipses (fit alone: {:.0} % / {:.0} %);\n{}#   {command}\nrebound_fit_scale = {:.6e}\nrebound_velocity_std = [{:.6e}, {:.6e}, {:.6e}]\n{}{ellipses}",
        100.0 * spread.stored[0],
        100.0 * spread.stored[1],
        spread.n,
        100.0 * spread.fit_only[0],
        100.0 * spread.fit_only[1],
        time.0,
        spread.fit_scale,
        s[0],
        s[1],
        s[2],
        time.1,
    );
    rewrite_table_keys(
        text,
        "bounce",
        &[
            "rebound_fit_scale",
            "rebound_velocity_std",
            "rebound_time_spread_scale",
            ELLIPSES_LINE,
        ],
        SPREAD_COMMENT,
        &block,
        "the spread after the bounce",
        true,
    )
}

/// `v` as [`write_rebound_spread`] writes it (seven significant digits).
fn as_written(v: f64) -> f64 {
    format!("{v:.6e}").parse::<f64>().unwrap_or(v)
}

/// Writes the learned spread into `dir/model.toml` ([`write_rebound_spread`]) and checks that the
/// file loads back into `model` with those two keys.
pub fn write_rebound_spread_model(
    dir: &Path,
    model: &SeedModel,
    spread: &ResidualSpread,
    command: &str,
) -> Result<PathBuf, CalibrateError> {
    let mut expected = model.clone();
    let Some(b) = expected.bounce.as_mut() else {
        return Err(CalibrateError::Input(format!(
            "model {}/{} has no [bounce]",
            model.ball_type, model.version
        )));
    };
    b.rebound_fit_scale = as_written(spread.fit_scale);
    b.rebound_velocity_std = spread.residual_std.map(as_written);
    b.rebound_time_spread_scale = spread.time.as_ref().map_or(1.0, |t| as_written(t.scale));
    b.rebound_ellipse_mahalanobis2 = crate::accuracy::ellipse_quantiles(&spread.stored_d2);
    rewrite_model(dir, &expected, "the model with this spread", |text| {
        write_rebound_spread(text, spread, command)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::{Units, load_dataset};
    use crate::simulate::{SimulateOptions, simulate_dataset};

    fn repo_model(ball: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../models/{ball}/1"))
    }

    fn copy_model(ball: &str, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for f in ["model.toml", "weights.safetensors"] {
            std::fs::copy(repo_model(ball).join(f), to.join(f)).unwrap();
        }
    }

    /// Simulated pickleball bounces (2 mm noise) with the shipped model: every flight that has not
    /// bounced by 60 points is scored, the learned spread puts 90 % of the training crossings
    /// inside its 90 % ellipse, and `--write` puts both keys into `[bounce]` (once, however often
    /// it runs), ahead of the comments that introduce the next table, in a file that loads back.
    #[test]
    fn the_spread_after_the_bounce_is_learned_from_simulated_bounces_and_written_into_bounce() {
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("data");
        let sim = SimulateOptions {
            noise_mm: 2.0,
            ..SimulateOptions::clean("pickleball", 16, 5)
        };
        simulate_dataset(&sim, &data).unwrap();
        let ds = load_dataset(&data, Units::default()).unwrap();
        let dir = tmp.path().join("model");
        copy_model("pickleball", &dir);
        let model = crate::calibrate_auto::load_model(&dir).unwrap();
        let opts = ReboundSpreadOptions {
            observe: vec![60],
            ..ReboundSpreadOptions::default()
        };
        let r = learn_rebound_spread(&ds, &model, &opts).unwrap();
        assert_eq!(r.recordings, 16);
        assert!(r.spread.n >= 12, "{} crossings", r.spread.n);
        assert_eq!(r.per_observe.len(), 1);
        assert_eq!(r.per_observe[0].n, r.spread.n);
        assert!(r.spread.stored[1] >= 0.9, "{:?}", r.spread);
        // The time's factor, learned on the same crossings' times.
        let time = r.spread.time.as_ref().expect("a time spread");
        assert_eq!(time.n, r.spread.n);
        assert!(time.stored[1] >= 0.9 && time.scale > 0.0, "{time:?}");
        assert!(r.spread.fit_scale > 0.0 && r.spread.fit_scale.is_finite());
        assert!(
            r.spread
                .residual_std
                .iter()
                .all(|s| s.is_finite() && *s > 0.0)
        );
        // The model's own keys do not enter the learning: the same with other values.
        let mut other = model.clone();
        other.bounce.as_mut().unwrap().rebound_fit_scale = 7.0;
        other.bounce.as_mut().unwrap().rebound_velocity_std = [1.0; 3];
        other.bounce.as_mut().unwrap().rebound_time_spread_scale = 3.0;
        let again = learn_rebound_spread(&ds, &other, &opts).unwrap();
        assert_eq!(again.spread, r.spread);

        for _ in 0..2 {
            write_rebound_spread_model(&dir, &model, &r.spread, "cmd").unwrap();
        }
        let back = crate::calibrate_auto::load_model(&dir).unwrap();
        let b = back.bounce.unwrap();
        assert!((b.rebound_fit_scale / r.spread.fit_scale - 1.0).abs() < 1e-5);
        for (got, want) in b.rebound_velocity_std.iter().zip(r.spread.residual_std) {
            assert!((got / want - 1.0).abs() < 1e-5, "{got} vs {want}");
        }
        let text = std::fs::read_to_string(dir.join("model.toml")).unwrap();
        assert_eq!(text.matches(SPREAD_COMMENT).count(), 1, "{text}");
        assert_eq!(text.matches("rebound_fit_scale = ").count(), 1);
        assert_eq!(text.matches("rebound_time_spread_scale = ").count(), 1);
        assert!((b.rebound_time_spread_scale / time.scale - 1.0).abs() < 1e-5);
        // The carried flight's ellipses, measured on the same crossings, once.
        assert_eq!(
            text.matches("rebound_ellipse_mahalanobis2 = ").count(),
            1,
            "{text}"
        );
        let table = b.rebound_ellipse_mahalanobis2.expect("a table");
        assert_eq!(
            Some(table),
            crate::accuracy::ellipse_quantiles(&r.spread.stored_d2)
        );
        let key = text.find("rebound_velocity_std = ").unwrap();
        let auto_comment = text.find("# The auto method").unwrap();
        let auto = text.find("\n[auto]").unwrap();
        assert!(key < auto_comment && auto_comment < auto, "{text}");
        // Everything else of the model is as it was.
        let mut expected = model.clone();
        expected.bounce = Some(b);
        assert_eq!(back, expected);
    }

    /// A model whose correction stages state their own spread, and a call without counts, are
    /// refused with what is wrong.
    #[test]
    fn models_with_correction_stages_and_empty_counts_are_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("data");
        simulate_dataset(&SimulateOptions::clean("table_tennis", 2, 1), &data).unwrap();
        let ds = load_dataset(&data, Units::default()).unwrap();
        let tt = crate::calibrate_auto::load_model(&repo_model("table_tennis")).unwrap();
        let e = learn_rebound_spread(&ds, &tt, &ReboundSpreadOptions::default()).unwrap_err();
        assert!(e.to_string().contains("rebound_correction"), "{e}");
        let none = SeedModel {
            rebound_correction: Vec::new(),
            ..tt
        };
        let opts = ReboundSpreadOptions {
            observe: Vec::new(),
            ..ReboundSpreadOptions::default()
        };
        let e = learn_rebound_spread(&ds, &none, &opts).unwrap_err();
        assert!(e.to_string().contains("--observe"), "{e}");
    }
}
