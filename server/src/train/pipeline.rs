//! The training pipeline, pure (no files): flights -> split of whole flights -> pooled calibration of
//! c_y2, c_z3 and drag_k -> per-state features and seed-fit targets (augmented) -> MLP -> `SeedModel`
//! with its validation figures.
//!
//! Targets (issue 5): the nine free constants of seed Eqs. (6), (9), (11) fitted to a flight's whole
//! pre-bounce part, expressed in the predictor's invariant parameterisation at each state
//! (`balltraj_predictor::seed::fit_flight` + `mlp_targets`), are the targets of every state of it.
use balltraj_predictor::model::{
    BallConstants, FEATURES, Normalisation, Provenance, SeedModel, SeedNet, TARGETS, Validation,
};
use balltraj_predictor::seed::frame::{STATE_POINTS, cubic_state};
use balltraj_predictor::seed::{self, MIN_POINTS};
use balltraj_predictor::units::G;
use balltraj_predictor::{Method, Point};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::TrainError;
use super::augment::{AugmentParams, RigidMotion};
use super::eval::{self, MethodAccuracy};
use super::mlp::{self, MlpParams, Samples};

/// One flight to learn from.
#[derive(Debug, Clone, PartialEq)]
pub struct Flight {
    /// `dataset/recording`, for reports.
    pub id: String,
    /// The pre-bounce flight (increasing t, world frame).
    pub points: Vec<Point>,
    /// The whole recording (with its bounce, if any): the ground truth of the accuracy metric.
    pub recording: Vec<Point>,
    pub surface_z: f64,
}

/// Everything a training run needs besides the flights.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainOptions {
    pub ball_type: String,
    pub version: String,
    pub seed: u64,
    /// Fewer usable flights than this is an error (a model from two flights is no model).
    pub min_flights: usize,
    /// Share of whole flights held out for early stopping and the validation figures.
    pub val_fraction: f64,
    pub augment: AugmentParams,
    pub mlp: MlpParams,
    /// Use this c_y2 (1/s) instead of calibrating it.
    pub fixed_c_y2: Option<f64>,
    /// Use this c_z3 (m/s) instead of calibrating it.
    pub fixed_c_z3: Option<f64>,
    /// States whose target lies further than this many robust standard deviations (1.4826 MAD) from
    /// the training median are dropped: their whole-flight fit is ill-conditioned (a nearly straight
    /// axis makes c_x3 run to millions of metres) and one of them would dominate the squared error.
    pub outlier_mads: f64,
    /// Default landing plane of the model; None: the median surface height of the flights.
    pub default_landing_z: Option<f64>,
    pub provenance: Provenance,
}

impl TrainOptions {
    pub fn new(ball_type: &str, version: &str, seed: u64) -> Self {
        Self {
            ball_type: ball_type.to_string(),
            version: version.to_string(),
            seed,
            min_flights: 5,
            val_fraction: 0.2,
            augment: AugmentParams::default(),
            mlp: MlpParams {
                seed,
                ..MlpParams::default()
            },
            fixed_c_y2: None,
            fixed_c_z3: None,
            outlier_mads: 8.0,
            default_landing_z: None,
            provenance: Provenance::default(),
        }
    }
}

/// Stages reported to the progress display.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Progress {
    Calibrated {
        c_y2: f64,
        c_z3: f64,
        drag_k: f64,
    },
    /// `done` of `total` flights turned into samples.
    Samples {
        done: usize,
        total: usize,
    },
    Epoch {
        epoch: usize,
        max: usize,
        train_mse: f64,
        val_mse: f64,
    },
    Evaluating,
}

/// What a training run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainReport {
    pub model: SeedModel,
    pub train_flights: Vec<String>,
    pub val_flights: Vec<String>,
    pub train_samples: usize,
    pub val_samples: usize,
    /// States whose whole-flight fit failed (skipped).
    pub skipped_states: usize,
    /// Training and validation states dropped as target outliers (ill-conditioned fits).
    pub outlier_states: (usize, usize),
    pub best_epoch: usize,
    pub epochs_run: usize,
    /// RMSE of (c_x3, c_y4, c_z4) on validation states, metres.
    pub target_rmse: [f64; TARGETS],
    /// The seed Sec. 5.2 metric on the validation flights, for the MLP model and the control.
    pub val_accuracy: Vec<MethodAccuracy>,
}

/// Search ranges of the pooled calibration: c_y2 (1/s) and c_z3 (m/s), both negative (a decaying
/// lateral velocity, a downward terminal speed). The shuttlecock's are -1.87 and -12.
const C_Y2_RANGE: (f64, f64) = (0.05, 50.0);
const C_Z3_RANGE: (f64, f64) = (0.2, 200.0);
const CALIBRATION_GRID: usize = 28;

/// Minimises `sum_f rss(f, c)` over c = -g for g in a log grid of `range`, then golden-section on
/// the grid bracket. Flights whose fit fails at any grid value are left out (their count is returned).
fn pooled_minimum(
    flights: &[&[Point]],
    range: (f64, f64),
    rss: impl Fn(&[Point], f64) -> Option<f64>,
) -> Result<(f64, usize), TrainError> {
    let grid: Vec<f64> = (0..CALIBRATION_GRID)
        .map(|i| {
            -(range.0.ln()
                + (range.1.ln() - range.0.ln()) * i as f64 / (CALIBRATION_GRID - 1) as f64)
                .exp()
        })
        .collect();
    let mut kept: Vec<&[Point]> = Vec::new();
    let mut sums = vec![0.0; grid.len()];
    for f in flights {
        let row: Option<Vec<f64>> = grid
            .iter()
            .map(|&c| rss(f, c).filter(|v| v.is_finite()))
            .collect();
        if let Some(row) = row {
            kept.push(f);
            sums.iter_mut().zip(&row).for_each(|(s, r)| *s += r);
        }
    }
    if kept.is_empty() {
        return Err(TrainError::Calibration(
            "no flight could be fitted for any candidate constant".into(),
        ));
    }
    let best = sums
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i);
    let lo = grid[best.saturating_sub(1)];
    let hi = grid[(best + 1).min(grid.len() - 1)];
    let total = |c: f64| -> f64 {
        kept.iter()
            .map(|f| rss(f, c).unwrap_or(f64::INFINITY))
            .sum()
    };
    // Golden section between the grid neighbours (the grid values are negative: lo < hi in magnitude).
    let (mut a, mut b) = (hi.max(lo), hi.min(lo));
    let r = 0.5 * (5f64.sqrt() - 1.0);
    let mut x1 = b - r * (b - a);
    let mut x2 = a + r * (b - a);
    let (mut f1, mut f2) = (total(x1), total(x2));
    for _ in 0..40 {
        if f1 < f2 {
            b = x2;
            x2 = x1;
            f2 = f1;
            x1 = b - r * (b - a);
            f1 = total(x1);
        } else {
            a = x1;
            x1 = x2;
            f1 = f2;
            x2 = a + r * (b - a);
            f2 = total(x2);
        }
    }
    let refined = 0.5 * (a + b);
    let c = if total(refined) <= sums[best] {
        refined
    } else {
        grid[best]
    };
    Ok((c, flights.len() - kept.len()))
}

/// Pooled calibration of the per-ball constants over the training flights (seed Secs. 3.3-3.4 average
/// fitted trajectories; we minimise the pooled residual of Eqs. (9) and (11) instead).
pub fn calibrate(
    flights: &[&[Point]],
    fixed_c_y2: Option<f64>,
    fixed_c_z3: Option<f64>,
) -> Result<BallConstants, TrainError> {
    let c_y2 = match fixed_c_y2 {
        Some(c) => c,
        None => pooled_minimum(flights, C_Y2_RANGE, |f, c| seed::flight_rss_y(f, c).ok())?.0,
    };
    let c_z3 = match fixed_c_z3 {
        Some(c) => c,
        None => pooled_minimum(flights, C_Z3_RANGE, |f, c| seed::flight_rss_z(f, c).ok())?.0,
    };
    Ok(BallConstants { c_y2, c_z3 })
}

/// Robust centre and spread (median, 1.4826 MAD) of each target over `s`.
fn robust_stats(s: &Samples) -> Vec<(f64, f64)> {
    (0..s.n_out)
        .map(|k| {
            let mut v: Vec<f64> = (0..s.len()).map(|i| to_rows(s, i).1[k]).collect();
            let med = median(&mut v);
            let mut dev: Vec<f64> = v.iter().map(|x| (x - med).abs()).collect();
            (med, 1.4826 * median(&mut dev))
        })
        .collect()
}

/// `s` without the states whose targets lie beyond `mads` robust deviations of `stats`.
fn drop_outliers(s: &Samples, stats: &[(f64, f64)], mads: f64) -> (Samples, usize) {
    let mut out = Samples::new(s.n_in, s.n_out);
    let mut dropped = 0;
    for i in 0..s.len() {
        let (f, t) = to_rows(s, i);
        let ok = t
            .iter()
            .zip(stats)
            .all(|(v, (m, sd))| (v - m).abs() <= mads * sd.max(1e-9));
        if ok {
            out.push(f, t);
        } else {
            dropped += 1;
        }
    }
    (out, dropped)
}

/// Pooled least-squares drag constant of the physics baseline (a = -g e_z - k |v| v): from the cubic
/// states of full 20-point windows, k = -sum((a + g e_z) . v |v|) / sum(|v|^4). Projecting on v drops
/// any force perpendicular to the velocity (Magnus, lift), which the baseline does not model.
pub fn fit_drag_k(flights: &[&[Point]]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for f in flights {
        let mut i = STATE_POINTS - 1;
        while i < f.len() {
            if let Ok(s) = cubic_state(f, i) {
                let mut a = s.acc;
                a.z += G;
                let v2 = s.vel.norm_squared();
                num += a.dot(&s.vel) * v2.sqrt();
                den += v2 * v2;
            }
            i += 5;
        }
    }
    let k = if den > 0.0 { -num / den } else { 0.0 };
    if k.is_finite() {
        k.clamp(0.0, 1e3)
    } else {
        0.0
    }
}

/// Gaussian noise of standard deviation `sd` (Box-Muller; rand_distr is not a server dependency).
fn gauss(rng: &mut ChaCha8Rng, sd: f64) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    sd * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The states of one (possibly transformed) flight: features and targets at every `stride`-th point
/// from the first one the predictor answers. Returns the number of states whose fit failed.
fn add_states(
    points: &[Point],
    constants: &BallConstants,
    stride: usize,
    out: &mut Samples,
) -> usize {
    let mut failed = 0;
    let mut e = MIN_POINTS - 1;
    while e < points.len() {
        let state = seed::state_features(points, e).and_then(|f| {
            seed::fit_flight(points, e, constants).map(|c| (f, seed::mlp_targets(&c)))
        });
        match state {
            Ok((f, t)) if f.iter().chain(&t).all(|v| v.is_finite()) => out.push(&f, &t),
            _ => failed += 1,
        }
        e += stride.max(1);
    }
    failed
}

/// Augmented copies of a flight (seed Sec. 4.1): a rigid motion (rotation about the vertical,
/// horizontal translation, clock shift), sometimes a late start (tracking picked the ball up late: the
/// copy's flight is what was seen), and optional tracking noise.
fn augmented_copy(points: &[Point], p: &AugmentParams, rng: &mut ChaCha8Rng) -> Vec<Point> {
    let motion = RigidMotion::draw(p, rng);
    let min_len = (2 * STATE_POINTS).min(points.len());
    let latest_start = points.len().saturating_sub(min_len);
    let start = if latest_start > 0 && rng.random_bool(p.late_start_probability.clamp(0.0, 1.0)) {
        rng.random_range(1..=latest_start.min(points.len() / 3).max(1))
    } else {
        0
    };
    let mut out = motion.apply_all(&points[start..]);
    if p.noise_m > 0.0 {
        for q in &mut out {
            q.x += gauss(rng, p.noise_m);
            q.y += gauss(rng, p.noise_m);
            q.z += gauss(rng, p.noise_m);
        }
    }
    out
}

fn to_rows(s: &Samples, i: usize) -> (&[f64], &[f64]) {
    (
        &s.inputs[i * s.n_in..(i + 1) * s.n_in],
        &s.targets[i * s.n_out..(i + 1) * s.n_out],
    )
}

fn normalise(s: &Samples, fnorm: &Normalisation, tnorm: &Normalisation) -> Samples {
    let mut out = Samples::new(s.n_in, s.n_out);
    for i in 0..s.len() {
        let (f, t) = to_rows(s, i);
        let f: Vec<f64> = f
            .iter()
            .zip(&fnorm.mean)
            .zip(&fnorm.std)
            .map(|((v, m), sd)| (v - m) / sd)
            .collect();
        let t: Vec<f64> = t
            .iter()
            .zip(&tnorm.mean)
            .zip(&tnorm.std)
            .map(|((v, m), sd)| (v - m) / sd)
            .collect();
        out.push(&f, &t);
    }
    out
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() { 0.0 } else { v[v.len() / 2] }
}

/// Trains a model on `flights`. Deterministic: same flights (in the same order), same options, same
/// result, bit for bit.
pub fn train(
    flights: &[Flight],
    opts: &TrainOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<TrainReport, TrainError> {
    let needed = opts.min_flights.max(2);
    if flights.len() < needed {
        return Err(TrainError::TooFewFlights {
            usable: flights.len(),
            needed,
            detail: "add recordings, or lower --min-flights".into(),
        });
    }
    // Split whole flights: a flight is never shared between training and validation.
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut order: Vec<usize> = (0..flights.len()).collect();
    order.shuffle(&mut rng);
    let n_val =
        ((flights.len() as f64 * opts.val_fraction).round() as usize).clamp(1, flights.len() - 1);
    let (val_idx, train_idx) = order.split_at(n_val);
    let (mut val_idx, mut train_idx) = (val_idx.to_vec(), train_idx.to_vec());
    val_idx.sort_unstable();
    train_idx.sort_unstable();
    let train_pts: Vec<&[Point]> = train_idx
        .iter()
        .map(|&i| flights[i].points.as_slice())
        .collect();

    let constants = calibrate(&train_pts, opts.fixed_c_y2, opts.fixed_c_z3)?;
    let drag_k = fit_drag_k(&train_pts);
    progress(Progress::Calibrated {
        c_y2: constants.c_y2,
        c_z3: constants.c_z3,
        drag_k,
    });

    let mut train_raw = Samples::new(FEATURES, TARGETS);
    let mut val_raw = Samples::new(FEATURES, TARGETS);
    let mut skipped = 0;
    let total = flights.len();
    for (done, &i) in train_idx.iter().enumerate() {
        let f = &flights[i].points;
        skipped += add_states(f, &constants, opts.augment.stride, &mut train_raw);
        for _ in 0..opts.augment.copies {
            let copy = augmented_copy(f, &opts.augment, &mut rng);
            skipped += add_states(&copy, &constants, opts.augment.stride, &mut train_raw);
        }
        progress(Progress::Samples {
            done: done + 1,
            total,
        });
    }
    for (done, &i) in val_idx.iter().enumerate() {
        // Validation states are the flights as recorded: the figures describe real inputs.
        skipped += add_states(&flights[i].points, &constants, 1, &mut val_raw);
        progress(Progress::Samples {
            done: train_idx.len() + done + 1,
            total,
        });
    }
    if train_raw.is_empty() || val_raw.is_empty() {
        return Err(TrainError::TooFewFlights {
            usable: 0,
            needed,
            detail: format!("no state of the flights could be fitted ({skipped} states failed)"),
        });
    }
    let stats = robust_stats(&train_raw);
    let (train_raw, dropped_train) = drop_outliers(&train_raw, &stats, opts.outlier_mads);
    let (val_raw, dropped_val) = drop_outliers(&val_raw, &stats, opts.outlier_mads);
    if train_raw.is_empty() || val_raw.is_empty() {
        return Err(TrainError::TooFewFlights {
            usable: 0,
            needed,
            detail: "every state's target is an outlier".into(),
        });
    }
    let rows = |s: &Samples, inputs: bool| -> Vec<Vec<f64>> {
        (0..s.len())
            .map(|i| {
                if inputs {
                    to_rows(s, i).0.to_vec()
                } else {
                    to_rows(s, i).1.to_vec()
                }
            })
            .collect()
    };
    // Position features are ~0 by construction (the frame's origin is the latest point): floor the stds
    // so that millimetre smoothing residuals are not blown up to unit scale.
    let mut feature_norm = Normalisation::from_samples(&rows(&train_raw, true), FEATURES, 1e-2);
    for sd in feature_norm.std.iter_mut().take(3) {
        *sd = sd.max(0.05);
    }
    let target_norm = Normalisation::from_samples(&rows(&train_raw, false), TARGETS, 1e-3);
    let train_n = normalise(&train_raw, &feature_norm, &target_norm);
    let val_n = normalise(&val_raw, &feature_norm, &target_norm);
    let max = opts.mlp.max_epochs;
    let trained = mlp::train(
        &train_n,
        &val_n,
        &opts.mlp,
        &mut |epoch, train_mse, val_mse| {
            progress(Progress::Epoch {
                epoch,
                max,
                train_mse,
                val_mse,
            })
        },
    )?;

    // Target RMSE in metres on the validation states.
    let mut sq = [0.0; TARGETS];
    for i in 0..val_n.len() {
        let (f, t) = to_rows(&val_n, i);
        let y = trained.network.forward(f);
        for k in 0..TARGETS {
            let d = (y[k] - t[k]) * target_norm.std[k];
            sq[k] += d * d;
        }
    }
    let target_rmse = sq.map(|s| (s / val_n.len() as f64).sqrt());

    let default_landing_z = opts.default_landing_z.unwrap_or_else(|| {
        let mut z: Vec<f64> = flights.iter().map(|f| f.surface_z).collect();
        median(&mut z)
    });
    let mut model = SeedModel {
        ball_type: opts.ball_type.clone(),
        version: opts.version.clone(),
        constants,
        default_landing_z,
        drag_k,
        physics: Default::default(),
        auto: Default::default(),
        net: Some(SeedNet {
            feature_norm,
            target_norm,
            mlp: trained.network.to_mlp(),
        }),
        provenance: opts.provenance.clone(),
        validation: Validation::default(),
        bounce: None,
        rebound_correction: Vec::new(),
        surfaces: Default::default(),
    };
    model.provenance.flights = u32::try_from(train_idx.len()).unwrap_or(u32::MAX);
    model.provenance.seed = opts.seed;
    model
        .validate()
        .map_err(|e| TrainError::Model(e.to_string()))?;

    progress(Progress::Evaluating);
    let val_recs: Vec<(&[Point], f64)> = val_idx
        .iter()
        .map(|&i| (flights[i].recording.as_slice(), flights[i].surface_z))
        .collect();
    let val_accuracy: Vec<MethodAccuracy> = [Method::SeedMlp, Method::SeedFit]
        .iter()
        .map(|&m| eval::evaluate(&model, &val_recs, m))
        .collect();
    let mlp_rows = &val_accuracy[0];
    model.validation = Validation {
        flights: Some(u32::try_from(val_idx.len()).unwrap_or(u32::MAX)),
        target_rmse: Some(target_rmse),
        median_error_100ms_m: mlp_rows.horizontal(100).map(|r| r.0),
        p90_error_100ms_m: mlp_rows.horizontal(100).map(|r| r.1),
        median_error_200ms_m: mlp_rows.horizontal(200).map(|r| r.0),
        p90_error_200ms_m: mlp_rows.horizontal(200).map(|r| r.1),
        notes: format!(
            "{} whole flights held out of training (early stopping used them), chosen by seed {}; \
             seed Sec. 5.2 metric (horizontal landing error at z = z_l) via balltraj_client::accuracy, \
             in-process. Control (seed-fit, all nine constants fitted, no MLP) on the same flights: \
             median {} / p90 {} m at 100 ms, {} / {} m at 200 ms.",
            val_idx.len(),
            opts.seed,
            fmt_opt(val_accuracy[1].horizontal(100).map(|r| r.0)),
            fmt_opt(val_accuracy[1].horizontal(100).map(|r| r.1)),
            fmt_opt(val_accuracy[1].horizontal(200).map(|r| r.0)),
            fmt_opt(val_accuracy[1].horizontal(200).map(|r| r.1)),
        ),
    };
    Ok(TrainReport {
        model,
        train_flights: train_idx.iter().map(|&i| flights[i].id.clone()).collect(),
        val_flights: val_idx.iter().map(|&i| flights[i].id.clone()).collect(),
        train_samples: train_n.len(),
        val_samples: val_n.len(),
        skipped_states: skipped,
        outlier_states: (dropped_train, dropped_val),
        best_epoch: trained.best_epoch,
        epochs_run: trained.epochs_run,
        target_rmse,
        val_accuracy,
    })
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or_else(|| "n/a".to_string(), |x| format!("{x:.3}"))
}
