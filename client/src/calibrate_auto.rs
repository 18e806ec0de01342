//! `balltraj calibrate-auto`: the `[auto]` priors of a model from its training flights, in process.
//!
//! Every flight is streamed point by point through each of auto's methods (seed, seed_free, physics,
//! parabola) exactly as a server session streams a trajectory: [`InputConditioner`], one
//! [`WarmStart`] per flight, [`balltraj_predictor::predict`] per accepted point (a rejected point keeps
//! the last prediction), landing plane `z = z_l` of the flight's first bounce ([`crate::accuracy`]).
//!
//! * Priors: per method and look-ahead L (50, 100, 200, 300, 400 ms), the median horizontal and the
//!   median vertical distance between the method's predicted position at `t_l` (the last point before
//!   the first bounce) and that point, of the prediction answered to the last point at or before
//!   `t_l - L`, over all flights.
//! * `physics_margin`: leave-one-group-out cross-validation. The flights are split into groups (a folds
//!   file, or a file-name prefix); each group is predicted by auto with the priors of the other groups,
//!   for every candidate margin. Per look-ahead the pooled medians of the accuracy metric (horizontal
//!   landing error and 3D error at `t_l`, [`crate::accuracy::Accuracy`]) are compared with the best
//!   of the four methods on the same flights: the candidate with the fewest medians worse than the best
//!   method wins, then the one with the smallest worst ratio, then the larger margin.
//!
//! Auto's other constants (`ewma_weight`, `transition_s`, `sharpness`) are the model's own.
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use balltraj_predictor::auto::{
    AUTO_METHODS, AutoConstants, LOOKAHEAD_S, LOOKAHEADS, METHODS, MethodErrors,
};
use balltraj_predictor::model::{
    ELLIPSE_LEVELS, MAX_PHYSICS_WINDOW, SeedModel, gaussian_ellipse_mahalanobis2,
};
use balltraj_predictor::robust::{InputConditioner, Verdict};
use balltraj_predictor::{Method, PredictOptions, Prediction, PredictionStatus, WarmStart};

use crate::accuracy::{self, Accuracy, Answer, BounceTruth, REMAINING_MS};
use crate::recording::Recording;

/// The candidate margins tried when none are given.
pub const DEFAULT_MARGINS: [f64; 6] = [0.5, 0.6, 0.7, 0.8, 0.9, 1.0];

/// The rows of the prior tables, as the CLI's `--method` names them.
pub const ROW_NAMES: [&str; METHODS] = ["seed", "seed_free", "physics", "parabola"];

/// Priors are written rounded to this many decimals (10 µm).
pub const DECIMALS: usize = 5;

/// Why a calibration could not run.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("{0}")]
    Input(String),
    #[error("{path}: {reason}")]
    Io { path: String, reason: String },
}

fn io(path: &Path, e: impl std::fmt::Display) -> CalibrateError {
    CalibrateError::Io {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// How flights are grouped for the cross-validation.
#[derive(Debug, Clone, PartialEq)]
pub enum Grouping {
    /// Recording file stem (`shot_0001`) to group, e.g. `cv_fold` of tt-aarinkhadpe's
    /// `shot_index.csv`.
    Table(BTreeMap<String, String>),
    /// The prefix and the digits after it in the file name: `session` groups `session3_b0.csv` as
    /// `session3`.
    Prefix(String),
}

impl Grouping {
    /// Reads a CSV with a header naming the key column (`shot_id`, `recording` or `name`) and
    /// `column` (the group).
    pub fn from_csv(path: &Path, column: &str) -> Result<Self, CalibrateError> {
        let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        let header: Vec<&str> = lines
            .next()
            .ok_or_else(|| io(path, "empty folds file"))?
            .split(',')
            .map(str::trim)
            .collect();
        let key = header
            .iter()
            .position(|h| ["shot_id", "recording", "name"].contains(h))
            .ok_or_else(|| io(path, "no shot_id, recording or name column in the header"))?;
        let group = header
            .iter()
            .position(|h| *h == column)
            .ok_or_else(|| io(path, format!("no `{column}` column in the header")))?;
        let mut table = BTreeMap::new();
        for (n, line) in lines.enumerate() {
            let cells: Vec<&str> = line.split(',').map(str::trim).collect();
            let (Some(k), Some(g)) = (cells.get(key), cells.get(group)) else {
                return Err(io(path, format!("line {}: too few columns", n + 2)));
            };
            let k = k.strip_suffix(".csv").unwrap_or(k);
            table.insert(k.to_string(), g.to_string());
        }
        Ok(Grouping::Table(table))
    }

    /// The group of the recording file `name`.
    pub fn group_of(&self, name: &str) -> Result<String, CalibrateError> {
        let stem = name.strip_suffix(".csv").unwrap_or(name);
        match self {
            Grouping::Table(t) => t.get(stem).cloned().ok_or_else(|| {
                CalibrateError::Input(format!("recording `{name}` is not in the folds file"))
            }),
            Grouping::Prefix(p) => {
                let rest = stem.strip_prefix(p.as_str()).ok_or_else(|| {
                    CalibrateError::Input(format!("recording `{name}` does not start with `{p}`"))
                })?;
                let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
                if digits.is_empty() {
                    return Err(CalibrateError::Input(format!(
                        "recording `{name}`: no digits after the prefix `{p}`"
                    )));
                }
                Ok(format!("{p}{digits}"))
            }
        }
    }
}

/// One flight's errors, in [`REMAINING_MS`] order.
#[derive(Debug, Clone, Default)]
struct FlightScore {
    /// Horizontal and vertical distance of the predicted position at `t_l` (the priors).
    position: [[Option<f64>; 2]; REMAINING_MS.len()],
    /// The accuracy metric's errors: horizontal landing error and 3D error at `t_l`.
    accuracy: [[Option<f64>; 2]; REMAINING_MS.len()],
    /// The predicted position and velocity at `t_l` (what the stacking weights blend).
    predicted: [Option<[[f64; 3]; 2]>; REMAINING_MS.len()],
    /// The landing error with its stated uncertainty.
    coverage: [Option<accuracy::CoverageSample>; REMAINING_MS.len()],
}

struct Flight<'a> {
    rec: &'a Recording,
    truth: BounceTruth,
    group: Option<String>,
}

/// Streams one flight through `method` as a server session does and scores it.
fn score_flight(model: &SeedModel, flight: &Flight, method: Method) -> FlightScore {
    score_flight_with(model, flight, method, 0.0, false)
}

/// Streams `points` through `model` with `opts` as a server session does (an invalid point is
/// answered with an error; a rejected one keeps the last prediction, predicted again only when
/// there is none), as the flight after a bounce when `after_bounce`
/// ([`WarmStart::set_after_bounce`]), and at each point some `wanted[b]` selects calls `at(b, ..)`
/// with that update's prediction, warm start and latest conditioned time (`None`: its update
/// failed).
fn stream_flight(
    model: &SeedModel,
    points: &[balltraj_predictor::Point],
    opts: &PredictOptions,
    after_bounce: bool,
    wanted: &[Option<usize>],
    mut at: impl FnMut(usize, Option<(&Prediction, &WarmStart, f64)>),
) {
    let mut input = InputConditioner::with_capacity(points.len());
    let mut warm = WarmStart::default();
    warm.set_after_bounce(after_bounce);
    let mut pred = Prediction::default();
    let mut predicted = false;
    for (i, p) in points.iter().enumerate() {
        let ok = match input.push(None, *p) {
            Verdict::Invalid(_) => false,
            Verdict::Outlier { .. } if predicted => true,
            Verdict::Accepted { .. } | Verdict::Outlier { .. } => {
                let r =
                    balltraj_predictor::predict(model, input.points(), opts, &mut warm, &mut pred);
                predicted = r.is_ok();
                predicted
            }
        };
        let latest = input.points().last().map_or(p.t, |q| q.t);
        for (b, w) in wanted.iter().enumerate() {
            if *w == Some(i) {
                at(b, ok.then_some((&pred, &warm, latest)));
            }
        }
    }
}

/// [`score_flight`], the recorded truth carrying noise `truth_noise_m` per coordinate (for the
/// coverage of the stated uncertainty, [`accuracy::score_prediction_with`]); `after_bounce`: the
/// flight is one after a bounce on the surface, predicted as a session predicts that
/// ([`WarmStart::set_after_bounce`]).
fn score_flight_with(
    model: &SeedModel,
    flight: &Flight,
    method: Method,
    truth_noise_m: f64,
    after_bounce: bool,
) -> FlightScore {
    let points = &flight.rec.points;
    let truth = &flight.truth;
    let opts = PredictOptions {
        method,
        landing_z: truth.p_l.z,
        gravity: model.frame_gravity(),
        ..PredictOptions::default()
    };
    let wanted: Vec<Option<usize>> = REMAINING_MS
        .iter()
        .map(|&r| accuracy::query_index(points, truth, f64::from(r) * 1e-3))
        .collect();
    let mut answers: Vec<Option<Result<Prediction, ()>>> = vec![None; REMAINING_MS.len()];
    stream_flight(
        model,
        &points[..=truth.last_index],
        &opts,
        after_bounce,
        &wanted,
        |b, answer| answers[b] = Some(answer.map(|(p, _, _)| p.clone()).ok_or(())),
    );
    let mut score = FlightScore::default();
    let mut acc = Accuracy::default().with_truth_noise(truth_noise_m);
    acc.add_flight(points, truth, |i| {
        match wanted
            .iter()
            .position(|w| *w == Some(i))
            .and_then(|b| answers[b].as_ref())
        {
            Some(Ok(p)) => Answer::Prediction(p),
            Some(Err(())) => Answer::Failed,
            None => Answer::Missing,
        }
    });
    for (b, bucket) in acc.buckets.iter().enumerate() {
        score.accuracy[b] = [
            bucket.horizontal.first().copied(),
            bucket.error3d.first().copied(),
        ];
        score.coverage[b] = bucket.coverage.first().copied();
        if let Some(Some(Ok(p))) = answers.get(b)
            && p.status != PredictionStatus::WarmingUp
            && let Some(q) = accuracy::position_at(&p.samples, truth.p_l.t)
        {
            score.position[b] = [
                Some((q.x - truth.p_l.x).hypot(q.y - truth.p_l.y)),
                Some((q.z - truth.p_l.z).abs()),
            ];
            score.predicted[b] = velocity_at(&p.samples, truth.p_l.t).map(|v| [[q.x, q.y, q.z], v]);
        }
    }
    score
}

/// The velocity of [`accuracy::position_at`]'s segment at `t` (the last one extended beyond it).
fn velocity_at(samples: &[balltraj_predictor::Point], t: f64) -> Option<[f64; 3]> {
    if samples.len() < 2 {
        return None;
    }
    let i = samples
        .partition_point(|p| p.t <= t)
        .clamp(1, samples.len() - 1);
    let (a, b) = (samples[i - 1], samples[i]);
    let dt = b.t - a.t;
    (dt > 0.0).then(|| [(b.x - a.x) / dt, (b.y - a.y) / dt, (b.z - a.z) / dt])
}

/// Bucket index (in [`REMAINING_MS`] order) of look-ahead column `k` (in [`LOOKAHEAD_S`] order).
fn bucket_of(k: usize) -> Result<usize, CalibrateError> {
    let ms = (LOOKAHEAD_S[k] * 1e3).round() as u32;
    REMAINING_MS
        .iter()
        .position(|&r| r == ms)
        .ok_or_else(|| CalibrateError::Input(format!("look-ahead {ms} ms is not scored")))
}

/// The prior of a method the model cannot run (seed without the seed network), metres: the largest
/// a model file accepts, so that auto never picks it (it also leaves it out by itself).
const UNAVAILABLE_PRIOR_M: f64 = 1e3;

/// The priors from the flights `which` selects: `[horizontal, vertical]`; the methods `available`
/// leaves out get [`UNAVAILABLE_PRIOR_M`].
fn priors(
    scores: &[[FlightScore; METHODS]],
    available: [bool; METHODS],
    which: impl Fn(usize) -> bool,
) -> Result<[MethodErrors; 2], CalibrateError> {
    let mut out = [[[0.0; LOOKAHEADS]; METHODS]; 2];
    for (axis, table) in out.iter_mut().enumerate() {
        for (m, row) in table.iter_mut().enumerate() {
            if !available[m] {
                *row = [UNAVAILABLE_PRIOR_M; LOOKAHEADS];
                continue;
            }
            for (k, cell) in row.iter_mut().enumerate() {
                let b = bucket_of(k)?;
                let v: Vec<f64> = scores
                    .iter()
                    .enumerate()
                    .filter(|(f, _)| which(*f))
                    .filter_map(|(_, s)| s[m].position[b][axis])
                    .collect();
                *cell = accuracy::percentile(&v, 0.5).ok_or_else(|| {
                    CalibrateError::Input(format!(
                        "no {} predicted position {} ms before the bounce: cannot set its prior",
                        ROW_NAMES[m], REMAINING_MS[b]
                    ))
                })?;
            }
        }
    }
    Ok(out)
}

/// Stacking weights are multiples of `1 / STACK_STEPS`.
pub const STACK_STEPS: usize = 10;

/// Every weight vector over the methods whose entries are multiples of `1 / steps` summing to 1.
fn simplex(steps: usize) -> Vec<[f64; METHODS]> {
    let mut out = Vec::new();
    let mut parts = [0usize; METHODS];
    fn fill(
        i: usize,
        left: usize,
        steps: usize,
        parts: &mut [usize; METHODS],
        out: &mut Vec<[f64; METHODS]>,
    ) {
        if i == METHODS - 1 {
            parts[i] = left;
            out.push(parts.map(|p| p as f64 / steps as f64));
            return;
        }
        for p in 0..=left {
            parts[i] = p;
            fill(i + 1, left - p, steps, parts, out);
        }
    }
    fill(0, steps, steps, &mut parts, &mut out);
    out
}

/// The accuracy metric of a blend, linearised at `t_l`: the horizontal landing error (the blend's
/// horizontal position at `t_l` moved along its horizontal velocity by the time its height takes to
/// reach `z_l` at its vertical speed, at most 0.2 s either way) and the 3D error at `t_l`.
fn blend_errors(h: [f64; 4], v: [f64; 2], o: [f64; 3]) -> (f64, f64) {
    let dz = v[0] - o[2];
    let delay = if v[1] < -1e-3 {
        (-dz / v[1]).clamp(-0.2, 0.2)
    } else {
        0.2
    };
    let land = (h[0] + h[2] * delay - o[0]).hypot(h[1] + h[3] * delay - o[1]);
    let at = (h[0] - o[0]).hypot(h[1] - o[1]).hypot(dz);
    (land, at)
}

/// One flight for the stacking fit: each method's predicted position and velocity at `t_l`, and
/// the observed `p_l`.
type StackRow = ([[[f64; 3]; 2]; METHODS], [f64; 3]);

/// Stacking: per look-ahead, the horizontal and the vertical weights, each on the [`STACK_STEPS`]
/// simplex grid, of the blend of the methods' predictions at `t_l` (over the flights `which` selects
/// that every method predicted) whose medians of the two accuracy errors ([`blend_errors`]) are
/// closest to the best single method's: the pair with the smallest worse of the two ratios (median
/// over the best method's median), then the smallest sum of the two, then the fewest methods.
/// `[axis][method][k]`.
// k indexes the look-ahead of both the scores' buckets and the output's columns.
#[allow(clippy::needless_range_loop)]
fn fit_stack(
    flights: &[Flight],
    scores: &[[FlightScore; METHODS]],
    available: [bool; METHODS],
    which: impl Fn(usize) -> bool,
) -> Result<[MethodErrors; 2], CalibrateError> {
    // A method the model cannot run gets no weight.
    let mut grid = simplex(STACK_STEPS);
    grid.retain(|w| w.iter().zip(available).all(|(&wm, a)| a || wm == 0.0));
    let mut out = [[[0.0; LOOKAHEADS]; METHODS]; 2];
    for k in 0..LOOKAHEADS {
        let b = bucket_of(k)?;
        let rows: Vec<StackRow> = scores
            .iter()
            .enumerate()
            .filter(|(f, _)| which(*f))
            .filter_map(|(f, s)| {
                let mut p = [[[0.0; 3]; 2]; METHODS];
                for (m, pm) in p.iter_mut().enumerate() {
                    if available[m] {
                        *pm = s[m].predicted[b]?;
                    }
                }
                let o = flights[f].truth.p_l;
                Some((p, [o.x, o.y, o.z]))
            })
            .collect();
        if rows.is_empty() {
            return Err(CalibrateError::Input(format!(
                "no flight has every method's predicted position {} ms before the bounce: cannot fit the stacking weights",
                REMAINING_MS[b]
            )));
        }
        let blend = |w: &[f64; METHODS], axes: &[(usize, usize)]| -> Vec<[f64; 4]> {
            rows.iter()
                .map(|(p, _)| {
                    let mut q = [0.0; 4];
                    for (wm, pm) in w.iter().zip(p) {
                        for (j, &(kind, axis)) in axes.iter().enumerate() {
                            q[j] += wm * pm[kind][axis];
                        }
                    }
                    q
                })
                .collect()
        };
        // Per grid point: the blended horizontal position and velocity, the blended height and
        // vertical speed, of every row.
        let hs: Vec<Vec<[f64; 4]>> = grid
            .iter()
            .map(|w| blend(w, &[(0, 0), (0, 1), (1, 0), (1, 1)]))
            .collect();
        let vs: Vec<Vec<[f64; 4]>> = grid.iter().map(|w| blend(w, &[(0, 2), (1, 2)])).collect();
        let mut land = Vec::with_capacity(rows.len());
        let mut at = Vec::with_capacity(rows.len());
        let mut medians = |h: &[[f64; 4]], v: &[[f64; 4]]| {
            land.clear();
            at.clear();
            for ((h, v), (_, o)) in h.iter().zip(v).zip(&rows) {
                let (l, a) = blend_errors(*h, [v[0], v[1]], *o);
                land.push(l);
                at.push(a);
            }
            (
                accuracy::percentile(&land, 0.5).unwrap_or(f64::INFINITY),
                accuracy::percentile(&at, 0.5).unwrap_or(f64::INFINITY),
            )
        };
        // The single methods (grid vertices) set the bar.
        let mut best_single = (f64::INFINITY, f64::INFINITY);
        for (g, w) in grid.iter().enumerate() {
            if w.contains(&1.0) {
                let (l, a) = medians(&hs[g], &vs[g]);
                best_single = (best_single.0.min(l), best_single.1.min(a));
            }
        }
        let mut best: Option<((f64, f64, usize), usize, usize)> = None;
        for gh in 0..grid.len() {
            for gv in 0..grid.len() {
                let (l, a) = medians(&hs[gh], &vs[gv]);
                let (rl, ra) = (l / best_single.0, a / best_single.1);
                let used = (0..METHODS)
                    .filter(|&m| grid[gh][m] > 0.0 || grid[gv][m] > 0.0)
                    .count();
                let key = (rl.max(ra), rl + ra, used);
                let better = match &best {
                    None => true,
                    Some((bk, _, _)) => {
                        key.0 < bk.0 - 1e-12
                            || (key.0 <= bk.0 + 1e-12
                                && (key.1 < bk.1 - 1e-12
                                    || (key.1 <= bk.1 + 1e-12 && key.2 < bk.2)))
                    }
                };
                if better {
                    best = Some((key, gh, gv));
                }
            }
        }
        if let Some((_, gh, gv)) = best {
            for m in 0..METHODS {
                out[0][m][k] = grid[gh][m];
                out[1][m][k] = grid[gv][m];
            }
        }
    }
    Ok(out)
}

/// The pooled medians of the accuracy metric per bucket, `[horizontal, 3d]` (NaN where none).
fn pooled<'a>(scores: impl Iterator<Item = &'a FlightScore>) -> [[f64; 2]; REMAINING_MS.len()] {
    let mut v: [[Vec<f64>; 2]; REMAINING_MS.len()] = Default::default();
    for s in scores {
        for (b, pair) in s.accuracy.iter().enumerate() {
            for (axis, e) in pair.iter().enumerate() {
                v[b][axis].extend(*e);
            }
        }
    }
    v.map(|pair| pair.map(|x| accuracy::percentile(&x, 0.5).unwrap_or(f64::NAN)))
}

/// One candidate's cross-validated result: a physics margin of the prior rule, or (`stacked`) the
/// stacking weights.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MarginResult {
    pub physics_margin: f64,
    /// The stacking candidate (fixed weights fitted on the other groups; `physics_margin` is then
    /// only the fallback's).
    pub stacked: bool,
    /// Auto's pooled medians per remaining time ([`REMAINING_MS`] order), `[horizontal, 3d]`, m.
    pub medians_m: Vec<[f64; 2]>,
    /// Medians (of 10) worse than the best method's.
    pub worse: usize,
    /// The largest ratio of auto's median to the best method's.
    pub worst_ratio: f64,
}

/// The report of a calibration.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Calibration {
    /// Flights with a bounce (scored), and recordings without one (skipped).
    pub flights: usize,
    pub no_bounce: usize,
    /// Rows seed, seed_free, physics, parabola; columns 50..400 ms (the model.toml layout).
    pub prior_horizontal_m: MethodErrors,
    pub prior_vertical_m: MethodErrors,
    /// Groups of the cross-validation and their flight counts (empty without grouping).
    pub groups: Vec<(String, usize)>,
    /// Each method's pooled medians over the held-out groups, [`REMAINING_MS`] order.
    pub method_medians_m: Vec<(String, Vec<[f64; 2]>)>,
    /// The best method's median per remaining time.
    pub best_medians_m: Vec<[f64; 2]>,
    pub margins: Vec<MarginResult>,
    /// The chosen margin (`None` without grouping).
    pub physics_margin: Option<f64>,
    /// The stacking weights fitted on all flights, `[horizontal, vertical]` (see [`fit_stack`]), and
    /// whether the cross-validation chose them over every margin of the prior rule.
    pub stack_weights: Option<[MethodErrors; 2]>,
    pub stack_chosen: bool,
}

fn round(v: f64) -> f64 {
    let s = 10f64.powi(DECIMALS as i32);
    (v * s).round() / s
}

/// `main` with the seed MLP of `other` (its weights, normalisations and the pooled constants c_y2,
/// c_z3 its targets are conditional on): a cross-fitted seed model with every other constant of the
/// model being calibrated.
pub fn with_mlp_of(main: &SeedModel, other: &SeedModel) -> SeedModel {
    let mut m = main.clone();
    m.constants = other.constants;
    m.net = other.net.clone();
    m
}

/// Calibrates `model`'s `[auto]` on `recordings`. With `grouping`, `physics_margin` is chosen among
/// `margins` by cross-validation (at least two groups needed). The priors are rounded to
/// [`DECIMALS`] decimals (the priors the CV uses too, so that its result is that of the written file).
///
/// `seed_models` (cross-fitting, needs `grouping`): per group, a model whose seed MLP was trained
/// without that group's flights. The seed rows are then scored out of sample (each flight with the
/// MLP that did not see it, [`with_mlp_of`]), in the priors and in the cross-validation's auto runs;
/// without it the seed's priors come from the model's own MLP, which has seen its training flights.
pub fn calibrate(
    model: &SeedModel,
    recordings: &[&Recording],
    grouping: Option<&Grouping>,
    margins: &[f64],
    seed_models: Option<&BTreeMap<String, SeedModel>>,
) -> Result<Calibration, CalibrateError> {
    if seed_models.is_some() && grouping.is_none() {
        return Err(CalibrateError::Input(
            "cross-fitted seed models need groups (--folds or --group-by)".to_string(),
        ));
    }
    for &m in margins {
        if !(m.is_finite() && m > 0.0 && m <= 1.0) {
            return Err(CalibrateError::Input(format!(
                "physics margin {m} must be within (0, 1]"
            )));
        }
    }
    let mut flights = Vec::new();
    let mut no_bounce = 0;
    for rec in recordings {
        let Some(truth) = accuracy::first_bounce(&rec.points, rec.surface_z) else {
            no_bounce += 1;
            continue;
        };
        let group = grouping.map(|g| g.group_of(&rec.name)).transpose()?;
        flights.push(Flight { rec, truth, group });
    }
    if flights.is_empty() {
        return Err(CalibrateError::Input(
            "no recording has a first bounce: nothing to calibrate on".to_string(),
        ));
    }
    let mut groups: BTreeMap<String, usize> = BTreeMap::new();
    for f in &flights {
        *groups
            .entry(f.group.clone().unwrap_or_default())
            .or_default() += 1;
    }
    if grouping.is_some() && groups.len() < 2 {
        return Err(CalibrateError::Input(format!(
            "the cross-validation needs at least two groups; the flights are all in `{}`",
            groups.keys().next().cloned().unwrap_or_default()
        )));
    }
    // Each group's cross-fitted model: this model with the MLP that did not see the group.
    let crossed: Option<BTreeMap<String, SeedModel>> = match seed_models {
        None => None,
        Some(sm) => Some(
            groups
                .keys()
                .map(|g| {
                    sm.get(g)
                        .map(|other| (g.clone(), with_mlp_of(model, other)))
                        .ok_or_else(|| {
                            CalibrateError::Input(format!(
                                "no cross-fitted seed model for group `{g}`"
                            ))
                        })
                })
                .collect::<Result<_, _>>()?,
        ),
    };
    let scores: Vec<[FlightScore; METHODS]> = flights
        .iter()
        .map(|f| {
            AUTO_METHODS.map(|m| match (&crossed, m) {
                (Some(c), Method::SeedMlp) => {
                    score_flight(&c[f.group.as_ref().expect("grouped")], f, m)
                }
                _ => score_flight(model, f, m),
            })
        })
        .collect();
    // A model without the seed network has no seed row to calibrate.
    let available = AUTO_METHODS.map(|m| model.serves(m));
    let all = priors(&scores, available, |_| true)?;
    let [prior_h, prior_v] = all.map(|t| t.map(|r| r.map(round)));
    let mut cal = Calibration {
        flights: flights.len(),
        no_bounce,
        prior_horizontal_m: prior_h,
        prior_vertical_m: prior_v,
        groups: Vec::new(),
        method_medians_m: Vec::new(),
        best_medians_m: Vec::new(),
        margins: Vec::new(),
        physics_margin: None,
        stack_weights: None,
        stack_chosen: false,
    };
    let check = AutoConstants {
        prior_horizontal_m: prior_h,
        prior_vertical_m: prior_v,
        ..model.auto
    };
    check.validate().map_err(|(field, why)| {
        CalibrateError::Input(format!("the calibrated {field} is not valid: {why}"))
    })?;
    for (m, name) in ROW_NAMES.iter().enumerate() {
        let med = pooled(scores.iter().map(|s| &s[m]));
        cal.method_medians_m.push((name.to_string(), med.to_vec()));
    }
    if grouping.is_none() {
        return Ok(cal);
    }
    cal.groups = groups.iter().map(|(g, n)| (g.clone(), *n)).collect();
    let best: Vec<[f64; 2]> = (0..REMAINING_MS.len())
        .map(|b| {
            [0, 1].map(|axis| {
                cal.method_medians_m
                    .iter()
                    .map(|(_, m)| m[b][axis])
                    .filter(|v| v.is_finite())
                    .fold(f64::INFINITY, f64::min)
            })
        })
        .collect();
    // Each group's auto model: the priors of the other groups (rounded as written).
    let mut fold_models = BTreeMap::new();
    for g in groups.keys() {
        let [h, v] = priors(&scores, available, |f| flights[f].group.as_ref() != Some(g))?;
        let mut m = crossed
            .as_ref()
            .map_or_else(|| model.clone(), |c| c[g].clone());
        m.auto.prior_horizontal_m = h.map(|r| r.map(round));
        m.auto.prior_vertical_m = v.map(|r| r.map(round));
        fold_models.insert(g.clone(), m);
    }
    // Each group's stacking weights: fitted on the other groups.
    let mut fold_stacks = BTreeMap::new();
    for g in groups.keys() {
        let w = fit_stack(&flights, &scores, available, |f| {
            flights[f].group.as_ref() != Some(g)
        })?;
        fold_stacks.insert(g.clone(), w);
    }
    let candidates = margins
        .iter()
        .map(|&m| (m, false))
        .chain(std::iter::once((model.auto.physics_margin, true)));
    for (margin, stacked) in candidates {
        let auto_scores: Vec<FlightScore> = flights
            .iter()
            .map(|f| {
                let g = f.group.as_ref().expect("grouped");
                let mut m = fold_models[g].clone();
                m.auto.physics_margin = margin;
                m.auto.fixed_weights = stacked.then(|| fold_stacks[g]);
                score_flight(&m, f, Method::Auto)
            })
            .collect();
        let med = pooled(auto_scores.iter());
        let mut worse = 0;
        let mut worst_ratio = 0.0f64;
        for (a, b) in med.iter().zip(&best) {
            for axis in 0..2 {
                if !a[axis].is_finite() {
                    worse += 1;
                    worst_ratio = f64::INFINITY;
                    continue;
                }
                if a[axis] > b[axis] + 1e-12 {
                    worse += 1;
                }
                worst_ratio = worst_ratio.max(a[axis] / b[axis]);
            }
        }
        cal.margins.push(MarginResult {
            physics_margin: margin,
            stacked,
            medians_m: med.to_vec(),
            worse,
            worst_ratio,
        });
    }
    cal.best_medians_m = best;
    let rank = |a: &&MarginResult, b: &&MarginResult| {
        a.worse
            .cmp(&b.worse)
            .then(a.worst_ratio.total_cmp(&b.worst_ratio))
    };
    cal.physics_margin = cal
        .margins
        .iter()
        .filter(|r| !r.stacked)
        .min_by(|a, b| rank(a, b).then(b.physics_margin.total_cmp(&a.physics_margin)))
        .map(|r| r.physics_margin);
    let best_rule = cal
        .margins
        .iter()
        .filter(|r| !r.stacked)
        .min_by(|a, b| rank(a, b));
    let stack = cal.margins.iter().find(|r| r.stacked);
    // The stacking weights win only when strictly better than the best margin (fewer medians worse
    // than the best method, then a smaller worst ratio).
    cal.stack_chosen = match (stack, best_rule) {
        (Some(s), Some(r)) => rank(&s, &r) == std::cmp::Ordering::Less,
        (Some(_), None) => true,
        _ => false,
    };
    let all_stack = fit_stack(&flights, &scores, available, |_| true)?;
    cal.stack_weights = Some(all_stack);
    Ok(cal)
}

/// `--physics-priors`: the physics priors of `[constants]` (`magnus_prior_mean`, `magnus_prior_std`,
/// `drag_k`, `drag_prior_std`) from fits of each training flight's whole pre-bounce part
/// (`physics::fit::calibrate_priors`, the model's spin decay and position noise, its frame's
/// gravity). Report only.
pub fn physics_priors(
    model: &SeedModel,
    recordings: &[&Recording],
) -> Result<balltraj_predictor::physics::fit::CalibratedPriors, CalibrateError> {
    let flights: Vec<&[balltraj_predictor::Point]> = recordings
        .iter()
        .filter_map(|r| {
            accuracy::first_bounce(&r.points, r.surface_z).map(|t| &r.points[..=t.last_index])
        })
        .collect();
    let params = balltraj_predictor::physics::fit::PhysicsParams::from_model(model);
    balltraj_predictor::physics::fit::calibrate_priors(&flights, &params, model.frame_gravity())
        .map_err(|e| CalibrateError::Input(format!("--physics-priors: {e}")))
}

/// The `[constants]` keys `--physics-priors --write` writes.
pub const PRIOR_KEYS: [&str; 4] = [
    "drag_k",
    "magnus_prior_mean",
    "magnus_prior_std",
    "drag_prior_std",
];

/// The first line of the comment `--physics-priors --write` puts above the keys it writes.
const PRIORS_COMMENT: &str = "# Physics priors (calibrate-auto --physics-priors --write):";

/// `text` (a model.toml) with the physics priors `p` in its `[constants]` table: the keys of
/// [`PRIOR_KEYS`] (and an earlier comment of this writer) removed from the table, then written at its
/// end under a comment naming `command`. Other lines and tables are kept as they are. Errors when
/// the file has no `[constants]` table.
pub fn write_physics_priors(
    text: &str,
    p: &balltraj_predictor::physics::fit::CalibratedPriors,
    command: &str,
) -> Result<String, CalibrateError> {
    let m = p.magnus_prior_mean;
    let block = format!(
        "{PRIORS_COMMENT} fits of {} whole pre-bounce flights,\n#   {command}\ndrag_k = {}\nmagnus_prior_mean = [{}, {}, {}]\nmagnus_prior_std = {}\ndrag_prior_std = {}\n",
        p.flights, p.drag_k, m[0], m[1], m[2], p.magnus_prior_std, p.drag_prior_std
    );
    rewrite_constants(
        text,
        &PRIOR_KEYS,
        PRIORS_COMMENT,
        &block,
        "the physics priors",
    )
}

/// `text` (a model.toml) with `block` (comment and key lines, each ending in a newline) at the end
/// of its `[constants]` table, after removing from that table the `keys` and an earlier comment of
/// the same writer (a line starting with `comment` and the `#   ` lines after it). Trailing blank
/// lines stay before the next table; other lines and tables are kept as they are. Errors when the
/// file has no `[constants]` table (`what` names what was to be written).
fn rewrite_constants(
    text: &str,
    keys: &[&str],
    comment: &str,
    block: &str,
    what: &str,
) -> Result<String, CalibrateError> {
    rewrite_table_keys(text, "constants", keys, comment, block, what, false)
}

/// `text` (a model.toml) with the lines of `keys` in table `[table]` replaced by `block`, an
/// earlier comment of the same writer (a line starting with `comment` and its `#   ` lines)
/// removed. The block goes after the table's last line that is not blank, or with
/// `before_trailing_comments`, after its last line that is neither blank nor a comment (comments
/// that introduce the next table stay with it). Other lines are kept as they are. Errors when the
/// file has no such table.
pub(crate) fn rewrite_table_keys(
    text: &str,
    table: &str,
    keys: &[&str],
    comment: &str,
    block: &str,
    what: &str,
    before_trailing_comments: bool,
) -> Result<String, CalibrateError> {
    let lines: Vec<&str> = text.split_inclusive('\n').collect();
    let header = |l: &str| l.trim_start().starts_with('[');
    let table_header = format!("[{table}]");
    let Some(start) = lines.iter().position(|l| l.trim() == table_header) else {
        return Err(CalibrateError::Input(format!(
            "the model file has no {table_header} table to write {what} into"
        )));
    };
    let end = lines[start + 1..]
        .iter()
        .position(|l| header(l))
        .map_or(lines.len(), |i| start + 1 + i);
    let key_of = |l: &str| l.split_once('=').map(|(k, _)| k.trim().to_string());
    let mut kept: Vec<&str> = Vec::new();
    let mut in_comment = false;
    for l in &lines[start + 1..end] {
        if l.starts_with(comment) {
            in_comment = true;
            continue;
        }
        if in_comment && l.starts_with("#   ") {
            continue;
        }
        in_comment = false;
        if key_of(l).is_some_and(|k| keys.contains(&k.as_str())) {
            continue;
        }
        kept.push(l);
    }
    // Trailing blank lines stay after the written keys, before the next table.
    let body_end = kept
        .iter()
        .rposition(|l| {
            let l = l.trim();
            !(l.is_empty() || before_trailing_comments && l.starts_with('#'))
        })
        .map_or(0, |i| i + 1);
    let mut out = lines[..=start].concat();
    out.push_str(&kept[..body_end].concat());
    if !out.ends_with('\n') {
        out.push('\n');
    }
    out.push_str(block);
    out.push_str(&kept[body_end..].concat());
    out.push_str(&lines[end..].concat());
    Ok(out)
}

/// Writes the physics priors `p` into `dir/model.toml` ([`write_physics_priors`]) and checks the
/// result: it loads (with `dir/weights.safetensors`) into a model equal to `model` but for those four
/// constants, whose values are `p`'s.
pub fn write_priors_model(
    dir: &Path,
    model: &SeedModel,
    p: &balltraj_predictor::physics::fit::CalibratedPriors,
    command: &str,
) -> Result<PathBuf, CalibrateError> {
    let mut expected = model.clone();
    expected.drag_k = p.drag_k;
    expected.physics.magnus_prior_mean = p.magnus_prior_mean;
    expected.physics.magnus_prior_std = p.magnus_prior_std;
    expected.physics.drag_prior_std = p.drag_prior_std;
    rewrite_model(dir, &expected, "the model with these priors", |text| {
        write_physics_priors(text, p, command)
    })
}

/// `--uncertainty`: how well the physics method's stated landing uncertainty covers its errors on
/// the training flights, and the `uncertainty_scale` (with `--model-error`, also the
/// `model_error_accel`) that makes it right.
#[derive(Debug, Clone, serde::Serialize)]
pub struct UncertaintyCalibration {
    /// The model's scale the flights were scored with.
    pub current_scale: f64,
    /// The model's `model_error_accel`, m/s^2.
    pub current_model_error_accel: f64,
    /// The coverage calibrated: the fraction of landings inside the stated ellipse of that level.
    pub coverage: f64,
    /// The recorded truth's noise per coordinate the landings were scored with, metres.
    pub truth_noise_m: f64,
    /// The planes scored besides each flight's landing: the downward crossing of the height this
    /// fraction of the way from the landing up to the flight's apex.
    pub plane_fractions: Vec<f64>,
    /// The scale that puts the fraction `coverage` of every scored crossing inside the stated
    /// ellipse of that level, with `model_error_accel`.
    pub scale: f64,
    /// The model error term: the model's own, or with `--model-error` the one of
    /// [`MODEL_ERROR_GRID`] whose coverage (with its scale) is nearest `coverage` at every remaining
    /// time and plane ([`coverage_misfit`]).
    pub model_error_accel: f64,
    /// Without a model error term: the scale, and the misfit of its coverage over the rows; and the
    /// misfit with the chosen settings.
    pub scale_without_model_error: f64,
    pub misfit_without_model_error: f64,
    pub misfit: f64,
    /// Flights with a bounce scored.
    pub flights: usize,
    /// Crossings scored (with a stated uncertainty).
    pub n: usize,
    /// Per plane (the landing first) and remaining time (400 ... 50 ms), with the current constants
    /// and with the new ones.
    pub rows: Vec<CoverageRow>,
    /// Leave-one-group-out: each group's crossings with the constants fitted on the other groups
    /// (empty without groups).
    pub held_out: Vec<GroupCoverage>,
    /// The rising planes scored after each flight's bounce: the upward crossing of the height this
    /// fraction of the way from the bounce up to the flight's highest point after it (empty: no
    /// crossing after the bounce scored). With them, where a recording holds a second bounce, its
    /// landing and `plane_fractions` planes on the way down to it are scored too.
    pub after_bounce_fractions: Vec<f64>,
    /// The model's scale for fits of the flight after a bounce ([`PhysicsConstants::uncertainty_scale_for`]).
    ///
    /// [`PhysicsConstants::uncertainty_scale_for`]: balltraj_predictor::model::PhysicsConstants::uncertainty_scale_for
    pub current_scale_after_bounce: f64,
    /// The `uncertainty_scale_after_bounce` that puts the fraction `coverage` of the crossings after
    /// the bounce inside the stated ellipse of that level, with `model_error_accel`; `None` when
    /// none was asked for or none was scored.
    pub scale_after_bounce: Option<f64>,
    /// Crossings after the bounce scored (with a stated uncertainty).
    pub n_after_bounce: usize,
    /// The ellipses at [`ELLIPSE_LEVELS`] before the bounce: the model's table and the one
    /// measured with the new constants.
    pub ellipses: EllipseCalibration,
    /// The same after the bounce, where its scale was calibrated.
    pub ellipses_after_bounce: Option<EllipseCalibration>,
    /// The time's spread: the model's `time_uncertainty_scale` and `time_model_error`, and the
    /// new ones (fitted with `--time-spread`, else the model's), the misfit of the rows' time
    /// coverage with them, the crossings with a stated time (before the bounce) and the pooled
    /// shares of their times within the central 50 % and 90 % of the stated Gaussian, now and with
    /// the new constants (after the bounce too, with the time scale after it).
    pub current_time_scale: f64,
    pub current_time_model_error: f64,
    pub time_scale: f64,
    pub time_model_error: f64,
    pub time_misfit: f64,
    pub n_time: usize,
    pub time_within_now: [Option<f64>; 2],
    pub time_within: [Option<f64>; 2],
    pub n_time_after_bounce: usize,
    pub time_within_after_bounce_now: [Option<f64>; 2],
    pub time_within_after_bounce: [Option<f64>; 2],
    /// The model's time scale for the fits after a bounce, and with `--time-spread` and crossings
    /// after the bounce the new one (fitted there with `time_model_error`; `None`: not fitted).
    pub current_time_scale_after_bounce: f64,
    pub time_scale_after_bounce: Option<f64>,
    /// The half widths, in stated standard deviations, of the central intervals that held
    /// [`ELLIPSE_LEVELS`] of the crossings' times with the new constants (four significant
    /// figures; a Gaussian's 0.674, 1.150, 1.645, 1.960, 2.576), before the bounce and after it
    /// (empty: none measured).
    pub time_half_widths: Vec<f64>,
    pub time_half_widths_after_bounce: Vec<f64>,
}

/// The squared Mahalanobis distances holding [`ELLIPSE_LEVELS`] of the crossings
/// (`ellipse_mahalanobis2` of model.toml), and how each table holds up.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EllipseCalibration {
    /// The model's own table ([`PhysicsConstants::ellipse_mahalanobis2_for`]) and whether the model
    /// measured it (else the Gaussian's).
    ///
    /// [`PhysicsConstants::ellipse_mahalanobis2_for`]: balltraj_predictor::model::PhysicsConstants::ellipse_mahalanobis2_for
    pub current: Vec<f64>,
    pub current_measured: bool,
    /// Per level, the share of the crossings inside with the model's constants and its table, and
    /// inside the Gaussian's ellipse with them.
    pub within_current: Vec<Option<f64>>,
    pub within_current_gaussian: Vec<Option<f64>>,
    /// The quantiles at the levels of the distances with the new constants (rounded to four
    /// significant figures): the table written.
    pub measured: Vec<f64>,
    /// Per level, the share inside the Gaussian's ellipse with the new constants.
    pub within_gaussian: Vec<Option<f64>>,
    /// Leave-one-group-out: per group, the share of its crossings inside each level's ellipse with
    /// the constants and table of the other groups, and inside the Gaussian's with those constants.
    pub held_out: Vec<GroupEllipses>,
}

/// One group's shares inside each level's ellipse ([`EllipseCalibration::held_out`]).
#[derive(Debug, Clone, serde::Serialize)]
pub struct GroupEllipses {
    pub group: String,
    pub n: usize,
    pub within: Vec<Option<f64>>,
    pub within_gaussian: Vec<Option<f64>>,
}

/// The quantiles at [`ELLIPSE_LEVELS`] of the squared Mahalanobis distances of `samples` with
/// scale `k` and model error `a`, four significant figures, each above the one before (`None`
/// without samples, or where a level's quantile does not rise above the one before).
fn ellipse_table(samples: &[&SplitSample], k: f64, a: f64) -> Option<Vec<f64>> {
    let d: Vec<f64> = samples
        .iter()
        .map(|s| s.mahalanobis2(k, a).unwrap_or(f64::MAX))
        .collect();
    accuracy::ellipse_quantiles(&d).map(|t| t.to_vec())
}

/// The share of `samples` inside each ellipse of `table` (squared Mahalanobis distances, one per
/// level) with scale `k` and model error `a`.
fn shares_inside_table(
    samples: &[&SplitSample],
    k: f64,
    a: f64,
    table: &[f64],
) -> Vec<Option<f64>> {
    table
        .iter()
        .map(|&limit| {
            (!samples.is_empty()).then(|| {
                samples.iter().filter(|s| s.inside(k, a, limit)).count() as f64
                    / samples.len() as f64
            })
        })
        .collect()
}

/// [`EllipseCalibration`] of `samples` (tagged by group) with the new constants `(k, a)`, the
/// model's `(current_k, current_a)` and its table, and per group the other groups' constants from
/// `others(group)`.
#[allow(clippy::too_many_arguments)]
fn calibrate_ellipses(
    samples: &[(Option<String>, SplitSample)],
    groups: &[String],
    k: f64,
    a: f64,
    current_k: f64,
    current_a: f64,
    current: ([f64; ELLIPSE_LEVELS.len()], bool),
    others: &dyn Fn(&str) -> Option<(f64, f64)>,
) -> Option<EllipseCalibration> {
    let all: Vec<&SplitSample> = samples.iter().map(|(_, s)| s).collect();
    let measured = ellipse_table(&all, k, a)?;
    let gaussian = gaussian_ellipse_mahalanobis2();
    let mut held_out = Vec::new();
    for g in groups {
        let (other, own): (Vec<_>, Vec<_>) = samples
            .iter()
            .partition(|(h, _)| h.as_deref() != Some(g.as_str()));
        let other: Vec<&SplitSample> = other.into_iter().map(|(_, s)| s).collect();
        let own: Vec<&SplitSample> = own.into_iter().map(|(_, s)| s).collect();
        let Some((gk, ga)) = others(g) else { continue };
        let Some(table) = ellipse_table(&other, gk, ga) else {
            continue;
        };
        held_out.push(GroupEllipses {
            group: g.clone(),
            n: own.len(),
            within: shares_inside_table(&own, gk, ga, &table),
            within_gaussian: shares_inside_table(&own, gk, ga, &gaussian),
        });
    }
    Some(EllipseCalibration {
        current: current.0.to_vec(),
        current_measured: current.1,
        within_current: shares_inside_table(&all, current_k, current_a, &current.0),
        within_current_gaussian: shares_inside_table(&all, current_k, current_a, &gaussian),
        within_gaussian: shares_inside_table(&all, k, a, &gaussian),
        measured,
        held_out,
    })
}

/// Coverage of the stated uncertainty at one plane and remaining time.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CoverageRow {
    /// `None`: the landing; otherwise the plane's fraction of the way up to the apex.
    pub plane_fraction: Option<f64>,
    /// A crossing of the flight after the bounce (its second landing, a plane on the way down to
    /// it, or with `rising` one on the way up from the bounce), scored with the scale after it.
    pub after_bounce: bool,
    pub rising: bool,
    pub remaining_ms: u32,
    pub n: usize,
    pub within_50: Option<f64>,
    pub within_90: Option<f64>,
    pub within_50_calibrated: Option<f64>,
    pub within_90_calibrated: Option<f64>,
    /// Crossings with a stated time, and the shares of their times within the central 50 % and
    /// 90 % of the stated Gaussian, with the current constants and with the new ones.
    pub n_time: usize,
    pub time_within_50: Option<f64>,
    pub time_within_90: Option<f64>,
    pub time_within_50_calibrated: Option<f64>,
    pub time_within_90_calibrated: Option<f64>,
}

/// One group's coverage with the constants of the other groups.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GroupCoverage {
    pub group: String,
    /// The scale and model error fitted on the other groups.
    pub scale: f64,
    pub model_error_accel: f64,
    pub n: usize,
    pub within_50: Option<f64>,
    pub within_90: Option<f64>,
    /// The worst row (plane and remaining time with at least [`MIN_ROW`] crossings) inside the
    /// stated `coverage` ellipse.
    pub worst_within: Option<f64>,
    /// After the bounce: the scale fitted on the other groups' crossings there (with this
    /// group's `model_error_accel`), this group's crossings and the share inside the `coverage`
    /// ellipse.
    pub scale_after_bounce: Option<f64>,
    pub n_after_bounce: usize,
    pub within_after_bounce: Option<f64>,
    /// The time's scale and model error fitted on the other groups (with their spread's), and
    /// the share of this group's crossing times within the central `coverage` of the stated
    /// Gaussian (before the bounce).
    pub time_scale: Option<f64>,
    pub time_model_error: Option<f64>,
    pub time_within: Option<f64>,
}

/// What `--uncertainty` calibrates.
#[derive(Debug, Clone)]
pub struct UncertaintySettings {
    /// The fraction of crossings to fall inside the stated ellipse of that level (0.9).
    pub coverage: f64,
    /// The recorded points' noise per coordinate, metres.
    pub truth_noise_m: f64,
    /// Planes scored besides the landing ([`UncertaintyCalibration::plane_fractions`]), each in
    /// (0, 1).
    pub plane_fractions: Vec<f64>,
    /// Fit `model_error_accel` too; otherwise the model's is kept.
    pub model_error: bool,
    /// Rising planes after the bounce ([`UncertaintyCalibration::after_bounce_fractions`]), each
    /// in (0, 1); empty: the scale after the bounce is not calibrated.
    pub after_bounce_fractions: Vec<f64>,
    /// Fit the time's spread too (`time_uncertainty_scale`, `time_model_error`) on the crossings
    /// before the bounce; otherwise the model's are kept (and scored).
    pub time_spread: bool,
}

/// The `model_error_accel` values `--model-error` tries, m/s^2: 0 and 36 steps from 0.001 to 3.16
/// (ten a decade).
pub const MODEL_ERROR_GRID: [f64; 37] = zero_and_decades(1e-3);

/// 0, then `first` and ten steps a decade up from it: `first 10^((i - 1) / 10)` at index `i`, by
/// repeated multiplication (no powf in const).
const fn zero_and_decades<const N: usize>(first: f64) -> [f64; N] {
    let mut g = [0.0; N];
    let mut i = 1;
    while i < N {
        let mut v = first;
        let mut j = 1;
        while j < i {
            v *= 1.258_925_411_794_167_2;
            j += 1;
        }
        g[i] = v;
        i += 1;
    }
    g
}

/// Rows with fewer crossings than this do not count in the misfit (their coverage is too noisy).
pub const MIN_ROW: usize = 10;

/// One scored crossing, its stated spread split into the fit's posterior (scale 1) and the model
/// error term at 1 m/s^2, so that any scale `k` and model error `a` can be tried:
/// `k^2 posterior + a^2 model + truth`.
#[derive(Debug, Clone, Copy)]
struct SplitSample {
    row: usize,
    error: [f64; 2],
    posterior: [f64; 3],
    model: [f64; 3],
    truth: [f64; 3],
    time: Option<SplitTime>,
}

/// A crossing's time, its stated variance split as [`SplitSample`]'s spread is (the fit's part
/// at scale 1 and the model error term's at 1 m/s^2), with the time ahead and the speed through
/// the plane for the time's model error: at scale `k`, model error `a`, time scale `s` and time
/// model error `c` the stated variance is `s^2 (k^2 posterior + a^2 model) + (c ahead /
/// normal_speed)^2` ([`balltraj_predictor::model::TimeSpread`]), the truth's own added.
#[derive(Debug, Clone, Copy)]
struct SplitTime {
    error: f64,
    posterior: f64,
    model: f64,
    truth: f64,
    ahead: f64,
    normal_speed: f64,
}

/// The constants a crossing's time is scored with: the spread's scale and model error, and the
/// time's own scale and model error.
#[derive(Debug, Clone, Copy)]
struct TimeConstants {
    k: f64,
    a: f64,
    s: f64,
    c: f64,
}

impl SplitTime {
    /// The error over its standard deviation with constants `t`; `None` when that is not positive.
    fn z(&self, t: TimeConstants) -> Option<f64> {
        let fit = t.k * t.k * self.posterior + t.a * t.a * self.model;
        let stated = balltraj_predictor::model::TimeSpread {
            scale: t.s,
            model_error: t.c,
        }
        .var(fit, self.ahead, self.normal_speed);
        accuracy::TimeSample {
            error: self.error,
            stated_var: 0.0,
            truth_var: self.truth,
            ahead: self.ahead,
            normal_speed: self.normal_speed,
        }
        .z(stated)
    }
}

impl SplitSample {
    fn inside(&self, k: f64, a: f64, limit: f64) -> bool {
        self.mahalanobis2(k, a).is_some_and(|d| d <= limit)
    }

    fn mahalanobis2(&self, k: f64, a: f64) -> Option<f64> {
        let c = |i: usize| k * k * self.posterior[i] + a * a * self.model[i] + self.truth[i];
        balltraj_predictor::LandingUncertainty {
            cov_xy: [c(0), c(1), c(2)],
            time_std: 0.0,
        }
        .mahalanobis2(self.error[0], self.error[1])
    }
}

fn chi2_2(q: f64) -> f64 {
    -2.0 * (1.0 - q).ln()
}

fn share_inside(samples: &[&SplitSample], k: f64, a: f64, q: f64) -> Option<f64> {
    let limit = chi2_2(q);
    (!samples.is_empty()).then(|| {
        samples.iter().filter(|s| s.inside(k, a, limit)).count() as f64 / samples.len() as f64
    })
}

/// The scale `k` that puts the fraction `q` of `samples` inside the stated `q` ellipse with model
/// error `a` ([`accuracy::scale_for_distances`]).
fn scale_for(samples: &[&SplitSample], a: f64, q: f64) -> Option<f64> {
    accuracy::scale_for_distances(samples.len(), q, |i, k| samples[i].mahalanobis2(k, a))
}

/// How far the coverage of the rows (planes and remaining times with at least [`MIN_ROW`]
/// crossings) is from `q` with scale `k` and model error `a`: the root mean square of the
/// differences.
pub fn coverage_misfit_of(shares: &[f64], q: f64) -> f64 {
    if shares.is_empty() {
        return 0.0;
    }
    (shares.iter().map(|c| (c - q).powi(2)).sum::<f64>() / shares.len() as f64).sqrt()
}

fn row_shares(samples: &[&SplitSample], rows: usize, k: f64, a: f64, q: f64) -> Vec<f64> {
    (0..rows)
        .filter_map(|r| {
            let in_row: Vec<&SplitSample> =
                samples.iter().filter(|s| s.row == r).copied().collect();
            (in_row.len() >= MIN_ROW)
                .then(|| share_inside(&in_row, k, a, q))
                .flatten()
        })
        .collect()
}

/// [`coverage_misfit_of`] over the rows of `samples`.
fn coverage_misfit(samples: &[&SplitSample], rows: usize, k: f64, a: f64, q: f64) -> f64 {
    coverage_misfit_of(&row_shares(samples, rows, k, a, q), q)
}

/// The scale and model error for `samples`: with `grid`, the value of it (and its scale) with the
/// smallest misfit; otherwise `fixed_a` and its scale. `None` without samples.
fn fit_spread(
    samples: &[&SplitSample],
    rows: usize,
    q: f64,
    grid: Option<&[f64]>,
    fixed_a: f64,
) -> Option<(f64, f64, f64)> {
    best_on_grid(grid, fixed_a, |a| {
        let k = scale_for(samples, a, q)?;
        Some((k, coverage_misfit(samples, rows, k, a, q)))
    })
}

/// Over the values of `grid` (without one, `fixed` alone), the one whose `fit` (its scale and
/// misfit; `None`: not a candidate) has the smallest misfit: (scale, value, misfit).
fn best_on_grid(
    grid: Option<&[f64]>,
    fixed: f64,
    mut fit: impl FnMut(f64) -> Option<(f64, f64)>,
) -> Option<(f64, f64, f64)> {
    let candidates: Vec<f64> = grid.map_or_else(|| vec![fixed], <[f64]>::to_vec);
    let mut best: Option<(f64, f64, f64)> = None;
    for v in candidates {
        let Some((scale, m)) = fit(v) else {
            continue;
        };
        if best.is_none_or(|(_, _, bm)| m < bm) {
            best = Some((scale, v, m));
        }
    }
    best
}

/// The `time_model_error` values `--time-spread` tries, m/s: 0 and 50 steps from 1e-4 to 7.9
/// (ten a decade).
pub const TIME_MODEL_ERROR_GRID: [f64; 51] = zero_and_decades(1e-4);

/// The quantiles at [`ELLIPSE_LEVELS`] of the crossings' time errors in stated standard
/// deviations with constants `t`, four significant figures (empty without a time).
fn time_half_widths(samples: &[&SplitSample], t: TimeConstants) -> Vec<f64> {
    let z: Vec<f64> = times(samples)
        .iter()
        .map(|x| x.z(t).unwrap_or(f64::MAX))
        .collect();
    if z.is_empty() {
        return Vec::new();
    }
    ELLIPSE_LEVELS
        .iter()
        .filter_map(|&q| accuracy::percentile(&z, q).map(|v| round_significant(v, 4)))
        .collect()
}

/// The smallest scale [`accuracy::scale_for_limit`] returns.
const TIME_SCALE_MIN: f64 = 1e-3;

/// The times of `samples` that have one.
fn times<'a>(samples: &[&'a SplitSample]) -> Vec<&'a SplitTime> {
    samples.iter().filter_map(|s| s.time.as_ref()).collect()
}

/// The share of the crossings' times (of `samples` with one) within the central `q` of their
/// stated Gaussian with constants `t`; `None` without one.
fn time_share_within(samples: &[&SplitSample], t: TimeConstants, q: f64) -> Option<f64> {
    let half = accuracy::gaussian_half_width(q)?;
    let ts = times(samples);
    (!ts.is_empty()).then(|| {
        ts.iter()
            .filter(|x| x.z(t).is_some_and(|z| z <= half))
            .count() as f64
            / ts.len() as f64
    })
}

/// The time scale `s` that puts the fraction `q` of the crossings' times within the central `q`
/// of their stated Gaussian, with the spread's `k`, `a` and time model error `c`.
fn time_scale_for(samples: &[&SplitSample], k: f64, a: f64, c: f64, q: f64) -> Option<f64> {
    let half = accuracy::gaussian_half_width(q)?;
    let ts = times(samples);
    accuracy::scale_for_limit(ts.len(), q, half * half, |i, s| {
        ts[i].z(TimeConstants { k, a, s, c }).map(|z| z * z)
    })
}

/// [`coverage_misfit_of`] of the times over the rows of `samples` with at least [`MIN_ROW`]
/// times.
fn time_misfit(samples: &[&SplitSample], rows: usize, t: TimeConstants, q: f64) -> f64 {
    let shares: Vec<f64> = (0..rows)
        .filter_map(|r| {
            let in_row: Vec<&SplitSample> = samples
                .iter()
                .filter(|s| s.row == r && s.time.is_some())
                .copied()
                .collect();
            (in_row.len() >= MIN_ROW)
                .then(|| time_share_within(&in_row, t, q))
                .flatten()
        })
        .collect();
    coverage_misfit_of(&shares, q)
}

/// The time's scale and model error for `samples` with the spread's `k` and `a`: with `grid`,
/// the value of it (and its scale) with the smallest misfit over the rows; otherwise `fixed_c`
/// and its scale. `None` without a crossing's time.
fn fit_time_spread(
    samples: &[&SplitSample],
    rows: usize,
    (k, a): (f64, f64),
    q: f64,
    grid: Option<&[f64]>,
    fixed_c: f64,
) -> Option<(f64, f64, f64)> {
    best_on_grid(grid, fixed_c, |c| {
        let s = time_scale_for(samples, k, a, c, q)?;
        // A model error so large that the pooled times are covered at the smallest scale does not
        // hold the asked coverage; it is not taken.
        if grid.is_some() && s <= TIME_SCALE_MIN * 1.001 {
            return None;
        }
        Some((
            s,
            time_misfit(samples, rows, TimeConstants { k, a, s, c }, q),
        ))
    })
}

/// The downward crossing of the height `fraction` of the way from the flight's landing truth up to
/// its apex (the highest point before the bounce), as a truth to score a "landing" on that height's
/// plane: the crossing linear between the two frames around it, its last index the frame above it.
/// `None` when the fraction is not in (0, 1) or the apex is not above the landing. (A query is
/// scored on it only from a point above the plane: from there the ball's next crossing of it is that
/// one, downward.)
pub fn plane_truth(
    points: &[balltraj_predictor::Point],
    landing: &BounceTruth,
    fraction: f64,
) -> Option<BounceTruth> {
    if !(fraction > 0.0 && fraction < 1.0) {
        return None;
    }
    let pre = points.get(..=landing.last_index)?;
    let (apex, top) = pre
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.z.total_cmp(&b.1.z))?;
    if top.z.partial_cmp(&landing.p_l.z) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    let h = landing.p_l.z + fraction * (top.z - landing.p_l.z);
    let below = apex + pre[apex..].iter().position(|p| p.z < h)?;
    let (a, b) = (pre[below - 1], pre[below]);
    let w = (a.z - h) / (a.z - b.z);
    Some(BounceTruth {
        bounce_index: below,
        last_index: below - 1,
        p_l: balltraj_predictor::Point::new(
            a.t + w * (b.t - a.t),
            a.x + w * (b.x - a.x),
            a.y + w * (b.y - a.y),
            h,
        ),
    })
}

/// The rising crossing of the height `fraction` of the way from `base_z` (the bounce's) up to the
/// highest point of `post` (the flight after the bounce, before any next one), linear between the
/// two frames around it, as a truth whose last index is the frame below it. `None` when the
/// fraction is not in (0, 1) or the flight does not rise above `base_z`.
pub fn rising_truth(
    post: &[balltraj_predictor::Point],
    base_z: f64,
    fraction: f64,
) -> Option<BounceTruth> {
    if !(fraction > 0.0 && fraction < 1.0) {
        return None;
    }
    let (apex, top) = post
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.z.total_cmp(&b.1.z))?;
    if top.z.partial_cmp(&base_z) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    let h = base_z + fraction * (top.z - base_z);
    // The last frame below the height before the top, and the one after it (at or above it).
    let below = post[..apex].iter().rposition(|p| p.z < h)?;
    let (a, b) = (post[below], post[below + 1]);
    let w = (h - a.z) / (b.z - a.z);
    Some(BounceTruth {
        bounce_index: below + 1,
        last_index: below,
        p_l: balltraj_predictor::Point::new(
            a.t + w * (b.t - a.t),
            a.x + w * (b.x - a.x),
            a.y + w * (b.y - a.y),
            h,
        ),
    })
}

/// The remaining times before a rising crossing after the bounce that `--after-bounce-fractions`
/// scores, ms: the flight up from a bounce is short (a table-tennis ball's about 0.15 s), and a
/// striker's last predictions before its strike are the ones that count.
pub const RISING_REMAINING_MS: [u32; REMAINING_MS.len()] = [200, 100, 50, 30, 20];

/// Streams the flight after a bounce, `post`, through physics as a session predicts that flight
/// ([`WarmStart::set_after_bounce`]) and, at each of [`RISING_REMAINING_MS`] before the rising crossing
/// `truth`, scores the predicted rising crossing of its height with the spread stated there (the
/// truth's noise `truth_noise_m` per coordinate carried along the flight onto the plane, as for
/// a landing).
fn score_rising(
    model: &SeedModel,
    post: &[balltraj_predictor::Point],
    truth: &BounceTruth,
    base_z: f64,
    truth_noise_m: f64,
) -> [Option<accuracy::CoverageSample>; REMAINING_MS.len()] {
    let opts = PredictOptions {
        method: Method::Physics,
        landing_z: base_z,
        gravity: model.frame_gravity(),
        ..PredictOptions::default()
    };
    let wanted: Vec<Option<usize>> = RISING_REMAINING_MS
        .iter()
        .map(|&r| accuracy::query_index(post, truth, f64::from(r) * 1e-3))
        .collect();
    let mut out = [None; REMAINING_MS.len()];
    let h = truth.p_l.z;
    let s2 = truth_noise_m * truth_noise_m;
    // The plane's normal against the rising flight (the spread is projected along the flight).
    let against = nalgebra::Vector3::new(0.0, 0.0, -1.0);
    stream_flight(
        model,
        &post[..=truth.last_index],
        &opts,
        true,
        &wanted,
        |b, answer| {
            let Some((pred, warm, latest)) = answer else {
                return;
            };
            if pred.status == PredictionStatus::WarmingUp {
                return;
            }
            let Some(c) =
                balltraj_predictor::bounce_predict::rising_crossing(&pred.samples, h, latest)
            else {
                return;
            };
            let Some(u) = warm.landing_uncertainty(model, Method::Physics, c.t, &against) else {
                return;
            };
            let v = velocity_at(&pred.samples, c.t).filter(|v| v[2] > 0.0);
            let g = v.map_or([0.0, 0.0], |v| [v[0] / v[2], v[1] / v[2]]);
            out[b] = Some(accuracy::CoverageSample {
                error: [truth.p_l.x - c.x, truth.p_l.y - c.y],
                stated: u.cov_xy,
                truth: [
                    s2 * (1.0 + g[0] * g[0]),
                    s2 * g[0] * g[1],
                    s2 * (1.0 + g[1] * g[1]),
                ],
                time: v.map(|v| accuracy::TimeSample {
                    error: truth.p_l.t - c.t,
                    stated_var: u.time_std * u.time_std,
                    truth_var: s2 / (v[2] * v[2]),
                    ahead: c.t - latest,
                    normal_speed: v[2],
                }),
            });
        },
    );
    out
}

/// The split samples of one flight's crossings `truths` (each a landing-like truth on a plane,
/// the landing first), streamed through `bare` and `with_term` ([`uncertainty_calibration`]);
/// rows from `first_row` on, plane by plane. A plane is asked of from above it only.
#[allow(clippy::too_many_arguments)]
fn plane_samples(
    bare: &SeedModel,
    with_term: &SeedModel,
    rec: &Recording,
    truths: &[Option<BounceTruth>],
    group: &Option<String>,
    truth_noise_m: f64,
    after_bounce: bool,
    first_row: usize,
) -> Vec<SplitSample> {
    let mut out = Vec::new();
    for (plane, truth) in truths.iter().enumerate() {
        let Some(truth) = truth else { continue };
        let flight = Flight {
            rec,
            truth: *truth,
            group: group.clone(),
        };
        let s0 = score_flight_with(bare, &flight, Method::Physics, truth_noise_m, after_bounce);
        let s1 = score_flight_with(
            with_term,
            &flight,
            Method::Physics,
            truth_noise_m,
            after_bounce,
        );
        for (b, &r) in REMAINING_MS.iter().enumerate() {
            // Below a plane, on the way up, the ball's next crossing of it is upward.
            let above = plane == 0
                || accuracy::query_index(&rec.points, truth, f64::from(r) * 1e-3)
                    .is_some_and(|i| rec.points[i].z >= truth.p_l.z);
            if !above {
                continue;
            }
            if let (Some(c0), Some(c1)) = (s0.coverage[b], s1.coverage[b]) {
                out.push(split(first_row + plane * REMAINING_MS.len() + b, c0, c1));
            }
        }
    }
    out
}

/// One crossing's [`SplitSample`] from its scores at scale 1 without (`c0`) and with (`c1`) the
/// model error term at 1 m/s^2.
fn split(row: usize, c0: accuracy::CoverageSample, c1: accuracy::CoverageSample) -> SplitSample {
    SplitSample {
        row,
        error: c0.error,
        posterior: c0.stated,
        model: [0, 1, 2].map(|i| (c1.stated[i] - c0.stated[i]).max(0.0)),
        truth: c0.truth,
        time: c0.time.zip(c1.time).map(|(t0, t1)| SplitTime {
            error: t0.error,
            posterior: t0.stated_var,
            model: (t1.stated_var - t0.stated_var).max(0.0),
            truth: t0.truth_var,
            ahead: t0.ahead,
            normal_speed: t0.normal_speed,
        }),
    }
}

/// `--uncertainty`: streams physics through every flight with a bounce (as `score_flight` does for
/// the priors), scores its landings and, for each of `settings.plane_fractions`, its crossings of
/// that plane on the way down, and calibrates the model's `uncertainty_scale` (with
/// `settings.model_error`, also `model_error_accel`) on them; with `grouping`, also checks each
/// group with the constants of the others. Report only; [`write_uncertainty_model`] writes it.
pub fn uncertainty_calibration(
    model: &SeedModel,
    recordings: &[&Recording],
    grouping: Option<&Grouping>,
    settings: &UncertaintySettings,
) -> Result<UncertaintyCalibration, CalibrateError> {
    let coverage = settings.coverage;
    let truth_noise_m = settings.truth_noise_m;
    if !(coverage > 0.0 && coverage < 1.0) {
        return Err(CalibrateError::Input(format!(
            "--coverage {coverage} must lie strictly between 0 and 1"
        )));
    }
    if !(truth_noise_m.is_finite() && (0.0..=1.0).contains(&truth_noise_m)) {
        return Err(CalibrateError::Input(format!(
            "--truth-noise-mm {} must be finite, from 0 to 1000 mm",
            truth_noise_m * 1e3
        )));
    }
    if let Some(f) = settings
        .plane_fractions
        .iter()
        .find(|f| !(**f > 0.0 && **f < 1.0))
    {
        return Err(CalibrateError::Input(format!(
            "--plane-fractions: {f} must lie strictly between 0 and 1"
        )));
    }
    if let Some(f) = settings
        .after_bounce_fractions
        .iter()
        .find(|f| !(**f > 0.0 && **f < 1.0))
    {
        return Err(CalibrateError::Input(format!(
            "--after-bounce-fractions: {f} must lie strictly between 0 and 1"
        )));
    }
    let planes = 1 + settings.plane_fractions.len();
    let rows_n = planes * REMAINING_MS.len();
    let mut flights = Vec::new();
    for rec in recordings {
        if let Some(truth) = accuracy::first_bounce(&rec.points, rec.surface_z) {
            let group = grouping.map(|g| g.group_of(&rec.name)).transpose()?;
            let mut truths = vec![Some(truth)];
            for &f in &settings.plane_fractions {
                truths.push(plane_truth(&rec.points, &truth, f));
            }
            flights.push((rec, truths, group));
        }
    }
    // The spread's two parts: the posterior at scale 1 without the model error term, and the
    // term alone at 1 m/s^2 (the stated covariance is linear in both).
    let mut bare = model.clone();
    bare.physics.uncertainty_scale = 1.0;
    bare.physics.model_error_accel = 0.0;
    // The fits after a bounce at scale 1 too (else their scale would be fitted relative to the
    // model's own).
    bare.physics.uncertainty_scale_after_bounce = None;
    // The time's spread as the fit's alone (its own constants are fitted on it below).
    bare.physics.time_uncertainty_scale = 1.0;
    bare.physics.time_model_error = 0.0;
    bare.physics.time_uncertainty_scale_after_bounce = None;
    let mut with_term = bare.clone();
    with_term.physics.model_error_accel = 1.0;
    let mut samples: Vec<(Option<String>, SplitSample)> = Vec::new();
    // After the bounce: the rising planes' rows, then the second landing's and its planes'.
    let rising_rows = settings.after_bounce_fractions.len() * REMAINING_MS.len();
    let after_rows_n = rising_rows + rows_n;
    let mut after: Vec<(Option<String>, SplitSample)> = Vec::new();
    for (rec, truths, group) in &flights {
        for s in plane_samples(
            &bare,
            &with_term,
            rec,
            truths,
            group,
            truth_noise_m,
            false,
            0,
        ) {
            samples.push((group.clone(), s));
        }
        if settings.after_bounce_fractions.is_empty() {
            continue;
        }
        let Some(first) = truths[0] else { continue };
        let Some(post) = rec.points.get(first.bounce_index + 1..) else {
            continue;
        };
        let base_z = rec.points[first.bounce_index].z;
        let second = accuracy::first_bounce(post, rec.surface_z);
        let rise = &post[..second.map_or(post.len(), |b| b.bounce_index)];
        for (k, &f) in settings.after_bounce_fractions.iter().enumerate() {
            let Some(t) = rising_truth(rise, base_z, f) else {
                continue;
            };
            let c0 = score_rising(&bare, rise, &t, base_z, truth_noise_m);
            let c1 = score_rising(&with_term, rise, &t, base_z, truth_noise_m);
            for b in 0..REMAINING_MS.len() {
                if let (Some(c0), Some(c1)) = (c0[b], c1[b]) {
                    after.push((group.clone(), split(k * REMAINING_MS.len() + b, c0, c1)));
                }
            }
        }
        if let Some(second) = second {
            let post_rec = Recording {
                name: rec.name.clone(),
                path: rec.path.clone(),
                points: post.to_vec(),
                surface_z: rec.surface_z,
            };
            let mut truths2 = vec![Some(second)];
            for &f in &settings.plane_fractions {
                truths2.push(plane_truth(post, &second, f));
            }
            for s in plane_samples(
                &bare,
                &with_term,
                &post_rec,
                &truths2,
                group,
                truth_noise_m,
                true,
                rising_rows,
            ) {
                after.push((group.clone(), s));
            }
        }
    }
    let pick = |keep: &dyn Fn(Option<&str>) -> bool| -> Vec<&SplitSample> {
        samples
            .iter()
            .filter(|(g, _)| keep(g.as_deref()))
            .map(|(_, s)| s)
            .collect()
    };
    let all = pick(&|_| true);
    let current_scale = model.physics.uncertainty_scale;
    let current_a = model.physics.model_error_accel;
    let grid = settings.model_error.then_some(&MODEL_ERROR_GRID[..]);
    let Some((scale, model_error_accel, misfit)) =
        fit_spread(&all, rows_n, coverage, grid, current_a)
    else {
        return Err(CalibrateError::Input(
            "no physics landing with a stated uncertainty to calibrate on".into(),
        ));
    };
    // Four significant figures: the quantile of a few hundred distances knows no more.
    let scale = round_significant(scale, 4);
    let model_error_accel = round_significant(model_error_accel, 3);
    let (scale_without, _, misfit_without) =
        fit_spread(&all, rows_n, coverage, None, 0.0).unwrap_or((f64::NAN, 0.0, f64::NAN));
    let after_all: Vec<&SplitSample> = after.iter().map(|(_, s)| s).collect();
    let current_after = model.physics.uncertainty_scale_for(true);
    let scale_after_bounce = (!settings.after_bounce_fractions.is_empty())
        .then(|| scale_for(&after_all, model_error_accel, coverage))
        .flatten()
        .map(|k| round_significant(k, 4));
    // The time's spread, on the crossings before the bounce with the new spread's constants.
    let current_time = (
        model.physics.time_uncertainty_scale,
        model.physics.time_model_error,
    );
    let current_time_after = model.physics.time_spread_for(true).scale;
    let (time_scale, time_model_error, time_misfit) = if settings.time_spread {
        let Some((ts, tc, m)) = fit_time_spread(
            &all,
            rows_n,
            (scale, model_error_accel),
            coverage,
            Some(&TIME_MODEL_ERROR_GRID[..]),
            0.0,
        ) else {
            return Err(CalibrateError::Input(
                "no physics crossing with a stated time to calibrate its spread on".into(),
            ));
        };
        (round_significant(ts, 4), round_significant(tc, 3), m)
    } else {
        let t = TimeConstants {
            k: scale,
            a: model_error_accel,
            s: current_time.0,
            c: current_time.1,
        };
        (
            current_time.0,
            current_time.1,
            time_misfit(&all, rows_n, t, coverage),
        )
    };
    let k_after_new = scale_after_bounce.unwrap_or(current_after);
    let time_scale_after_bounce = (settings.time_spread && scale_after_bounce.is_some())
        .then(|| {
            time_scale_for(
                &after_all,
                k_after_new,
                model_error_accel,
                time_model_error,
                coverage,
            )
        })
        .flatten()
        .map(|s| round_significant(s, 4));
    let time_now = |k: f64, after: bool| TimeConstants {
        k,
        a: current_a,
        s: if after {
            current_time_after
        } else {
            current_time.0
        },
        c: current_time.1,
    };
    let time_new = |k: f64, after: bool| TimeConstants {
        k,
        a: model_error_accel,
        s: match time_scale_after_bounce {
            Some(s) if after => s,
            // Not fitted: the model's own after the bounce (kept by the writer), else the scale
            // before it.
            None if after => model
                .physics
                .time_uncertainty_scale_after_bounce
                .unwrap_or(time_scale),
            _ => time_scale,
        },
        c: time_model_error,
    };
    let both = |c: &[&SplitSample], t: TimeConstants| {
        [time_share_within(c, t, 0.5), time_share_within(c, t, 0.9)]
    };
    let time_within_now = both(&all, time_now(current_scale, false));
    let time_within = both(&all, time_new(scale, false));
    let time_within_after_bounce_now = both(&after_all, time_now(current_after, true));
    let time_within_after_bounce = both(&after_all, time_new(k_after_new, true));
    let mut rows = Vec::new();
    for plane in 0..planes {
        for (b, &remaining_ms) in REMAINING_MS.iter().enumerate() {
            let row = plane * REMAINING_MS.len() + b;
            let c: Vec<&SplitSample> = all.iter().filter(|s| s.row == row).copied().collect();
            rows.push(CoverageRow {
                plane_fraction: plane.checked_sub(1).map(|i| settings.plane_fractions[i]),
                after_bounce: false,
                rising: false,
                remaining_ms,
                n: c.len(),
                within_50: share_inside(&c, current_scale, current_a, 0.5),
                within_90: share_inside(&c, current_scale, current_a, 0.9),
                within_50_calibrated: share_inside(&c, scale, model_error_accel, 0.5),
                within_90_calibrated: share_inside(&c, scale, model_error_accel, 0.9),
                n_time: times(&c).len(),
                time_within_50: time_share_within(&c, time_now(current_scale, false), 0.5),
                time_within_90: time_share_within(&c, time_now(current_scale, false), 0.9),
                time_within_50_calibrated: time_share_within(&c, time_new(scale, false), 0.5),
                time_within_90_calibrated: time_share_within(&c, time_new(scale, false), 0.9),
            });
        }
    }
    if let Some(k_after) = scale_after_bounce {
        let rising = settings.after_bounce_fractions.len();
        for row in 0..after_rows_n {
            let (plane, b) = (row / REMAINING_MS.len(), row % REMAINING_MS.len());
            let c: Vec<&SplitSample> = after_all.iter().filter(|s| s.row == row).copied().collect();
            let plane_fraction = if plane < rising {
                Some(settings.after_bounce_fractions[plane])
            } else {
                (plane - rising)
                    .checked_sub(1)
                    .map(|i| settings.plane_fractions[i])
            };
            rows.push(CoverageRow {
                plane_fraction,
                after_bounce: true,
                rising: plane < rising,
                remaining_ms: if plane < rising {
                    RISING_REMAINING_MS[b]
                } else {
                    REMAINING_MS[b]
                },
                n: c.len(),
                within_50: share_inside(&c, current_after, current_a, 0.5),
                within_90: share_inside(&c, current_after, current_a, 0.9),
                within_50_calibrated: share_inside(&c, k_after, model_error_accel, 0.5),
                within_90_calibrated: share_inside(&c, k_after, model_error_accel, 0.9),
                n_time: times(&c).len(),
                time_within_50: time_share_within(&c, time_now(current_after, true), 0.5),
                time_within_90: time_share_within(&c, time_now(current_after, true), 0.9),
                time_within_50_calibrated: time_share_within(&c, time_new(k_after, true), 0.5),
                time_within_90_calibrated: time_share_within(&c, time_new(k_after, true), 0.9),
            });
        }
    }
    let mut groups: Vec<String> = samples.iter().filter_map(|(g, _)| g.clone()).collect();
    groups.sort();
    groups.dedup();
    let groups_for_levels: &[String] = if groups.len() >= 2 { &groups } else { &[] };
    let others_fit = |g: &str| -> Option<(f64, f64)> {
        let other = pick(&|h| h != Some(g));
        fit_spread(&other, rows_n, coverage, grid, current_a).map(|(k, a, _)| (k, a))
    };
    let Some(ellipses) = calibrate_ellipses(
        &samples,
        groups_for_levels,
        scale,
        model_error_accel,
        current_scale,
        current_a,
        model.physics.ellipse_mahalanobis2_for(false),
        &others_fit,
    ) else {
        return Err(CalibrateError::Input(
            "the crossings' distances give no rising table of ellipses".into(),
        ));
    };
    let ellipses_after_bounce = scale_after_bounce.and_then(|k_after| {
        let others_after = |g: &str| -> Option<(f64, f64)> {
            let (_, a) = others_fit(g)?;
            let other: Vec<&SplitSample> = after
                .iter()
                .filter(|(h, _)| h.as_deref() != Some(g))
                .map(|(_, s)| s)
                .collect();
            scale_for(&other, a, coverage).map(|k| (k, a))
        };
        calibrate_ellipses(
            &after,
            groups_for_levels,
            k_after,
            model_error_accel,
            current_after,
            current_a,
            model.physics.ellipse_mahalanobis2_for(true),
            &others_after,
        )
    });
    let mut held_out = Vec::new();
    if groups.len() >= 2 {
        for g in &groups {
            let other = pick(&|h| h != Some(g.as_str()));
            let own = pick(&|h| h == Some(g.as_str()));
            if let Some((k, a, _)) = fit_spread(&other, rows_n, coverage, grid, current_a) {
                let shares = row_shares(&own, rows_n, k, a, coverage);
                let pick_after = |keep: &dyn Fn(Option<&str>) -> bool| -> Vec<&SplitSample> {
                    after
                        .iter()
                        .filter(|(g, _)| keep(g.as_deref()))
                        .map(|(_, s)| s)
                        .collect()
                };
                let own_after = pick_after(&|h| h == Some(g.as_str()));
                let k_after = scale_after_bounce
                    .and_then(|_| scale_for(&pick_after(&|h| h != Some(g.as_str())), a, coverage));
                let time = if settings.time_spread {
                    fit_time_spread(
                        &other,
                        rows_n,
                        (k, a),
                        coverage,
                        Some(&TIME_MODEL_ERROR_GRID[..]),
                        0.0,
                    )
                    .map(|(s, c, _)| (s, c))
                } else {
                    Some(current_time)
                };
                held_out.push(GroupCoverage {
                    group: g.clone(),
                    scale: k,
                    model_error_accel: a,
                    n: own.len(),
                    within_50: share_inside(&own, k, a, 0.5),
                    within_90: share_inside(&own, k, a, 0.9),
                    worst_within: shares.iter().copied().reduce(f64::min),
                    scale_after_bounce: k_after,
                    n_after_bounce: own_after.len(),
                    within_after_bounce: k_after
                        .and_then(|k| share_inside(&own_after, k, a, coverage)),
                    time_scale: time.map(|t| t.0),
                    time_model_error: time.map(|t| t.1),
                    time_within: time.and_then(|(s, c)| {
                        time_share_within(&own, TimeConstants { k, a, s, c }, coverage)
                    }),
                });
            }
        }
    }
    Ok(UncertaintyCalibration {
        coverage,
        truth_noise_m,
        plane_fractions: settings.plane_fractions.clone(),
        current_scale,
        current_model_error_accel: current_a,
        scale,
        model_error_accel,
        scale_without_model_error: round_significant(scale_without, 4),
        misfit_without_model_error: misfit_without,
        misfit,
        flights: flights.len(),
        n: all.len(),
        rows,
        held_out,
        after_bounce_fractions: settings.after_bounce_fractions.clone(),
        current_scale_after_bounce: current_after,
        scale_after_bounce,
        n_after_bounce: after_all.len(),
        ellipses,
        ellipses_after_bounce,
        current_time_scale: current_time.0,
        current_time_model_error: current_time.1,
        time_scale,
        time_model_error,
        time_misfit,
        n_time: times(&all).len(),
        time_within_now,
        time_within,
        n_time_after_bounce: times(&after_all).len(),
        time_within_after_bounce_now,
        time_within_after_bounce,
        current_time_scale_after_bounce: current_time_after,
        time_scale_after_bounce,
        time_half_widths: time_half_widths(&all, time_new(scale, false)),
        time_half_widths_after_bounce: time_half_widths(&after_all, time_new(k_after_new, true)),
    })
}

/// `v` rounded to `digits` significant figures.
fn round_significant(v: f64, digits: i32) -> f64 {
    if v == 0.0 || !v.is_finite() {
        return v;
    }
    let f = 10f64.powi(digits - 1 - v.abs().log10().floor() as i32);
    (v * f).round() / f
}

/// The text report of `--uncertainty`.
pub fn uncertainty_text(u: &UncertaintyCalibration) -> String {
    let pct = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.0} %", 100.0 * v));
    let mut s = String::new();
    let _ = writeln!(
        s,
        "physics uncertainty on {} scored crossings of {} flights (truth noise {} mm): uncertainty_scale {:.4} -> {:.4}, model_error_accel {} -> {} m/s^2 ({:.0} % inside the stated {:.0} % ellipse; rms of the rows' coverage off it {:.3}, without a model error term {:.3} at scale {:.4})",
        u.n,
        u.flights,
        u.truth_noise_m * 1e3,
        u.current_scale,
        u.scale,
        u.current_model_error_accel,
        u.model_error_accel,
        100.0 * u.coverage,
        100.0 * u.coverage,
        u.misfit,
        u.misfit_without_model_error,
        u.scale_without_model_error,
    );
    let _ = writeln!(
        s,
        "time of the {} crossings with a stated time: time_uncertainty_scale {} -> {}, time_model_error {} -> {} (within the central 50 % / 90 % of the stated Gaussian: {} / {} now, {} / {} with the new constants; rms of the rows' time coverage off {:.0} %: {:.3}); after the bounce, {} crossings, time_uncertainty_scale_after_bounce {} -> {}: {} / {} now, {} / {} with the new constants",
        u.n_time,
        u.current_time_scale,
        u.time_scale,
        u.current_time_model_error,
        u.time_model_error,
        pct(u.time_within_now[0]),
        pct(u.time_within_now[1]),
        pct(u.time_within[0]),
        pct(u.time_within[1]),
        100.0 * u.coverage,
        u.time_misfit,
        u.n_time_after_bounce,
        u.current_time_scale_after_bounce,
        u.time_scale_after_bounce
            .map_or_else(|| "(not fitted)".to_string(), |s| s.to_string()),
        pct(u.time_within_after_bounce_now[0]),
        pct(u.time_within_after_bounce_now[1]),
        pct(u.time_within_after_bounce[0]),
        pct(u.time_within_after_bounce[1]),
    );
    let _ = writeln!(
        s,
        "  plane | remaining | n | inside 50 % / 90 % ellipses now | with the new constants | n with a time | time within 50 % / 90 % now | with the new constants"
    );
    if let Some(k) = u.scale_after_bounce {
        let _ = writeln!(
            s,
            "after the bounce, {} scored crossings: uncertainty_scale_after_bounce {:.4} -> {k:.4} (with model_error_accel {})",
            u.n_after_bounce, u.current_scale_after_bounce, u.model_error_accel
        );
    }
    for r in &u.rows {
        let plane = r
            .plane_fraction
            .map_or("landing".to_string(), |f| format!("{f} up"));
        let plane = match (r.after_bounce, r.rising) {
            (false, _) => plane,
            (true, true) => format!("after the bounce, rising through {plane}"),
            (true, false) => format!("after the bounce, {plane}"),
        };
        let _ = writeln!(
            s,
            "  {plane} | {} ms | {} | {} / {} | {} / {} | {} | {} / {} | {} / {}",
            r.remaining_ms,
            r.n,
            pct(r.within_50),
            pct(r.within_90),
            pct(r.within_50_calibrated),
            pct(r.within_90_calibrated),
            r.n_time,
            pct(r.time_within_50),
            pct(r.time_within_90),
            pct(r.time_within_50_calibrated),
            pct(r.time_within_90_calibrated),
        );
    }
    for g in &u.held_out {
        let _ = writeln!(
            s,
            "  held out {}: scale {:.4}, model_error_accel {:.3} from the other groups -> {} inside 50 %, {} inside 90 % ({} crossings; worst row {})",
            g.group,
            g.scale,
            g.model_error_accel,
            pct(g.within_50),
            pct(g.within_90),
            g.n,
            pct(g.worst_within),
        );
        if let (Some(ts), Some(tc)) = (g.time_scale, g.time_model_error) {
            let _ = writeln!(
                s,
                "    time: time_uncertainty_scale {ts}, time_model_error {tc} from the other groups -> {} within the central {:.0} %",
                pct(g.time_within),
                100.0 * u.coverage,
            );
        }
        if let Some(k) = g.scale_after_bounce {
            let _ = writeln!(
                s,
                "    after the bounce: scale {k:.4} from the other groups -> {} inside 90 % ({} crossings)",
                pct(g.within_after_bounce),
                g.n_after_bounce
            );
        }
    }
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x}"))
            .collect::<Vec<_>>()
            .join(" / ")
    };
    if !u.time_half_widths.is_empty() {
        let _ = writeln!(
            s,
            "time: the central intervals holding 50 / 75 / 90 / 95 / 99 % of the crossings' times, in stated std with the new constants: {} (a Gaussian's 0.674 / 1.15 / 1.645 / 1.96 / 2.576); after the bounce: {}",
            list(&u.time_half_widths),
            if u.time_half_widths_after_bounce.is_empty() {
                "-".to_string()
            } else {
                list(&u.time_half_widths_after_bounce)
            }
        );
    }
    ellipses_text(&mut s, "before the bounce", &u.ellipses);
    if let Some(e) = &u.ellipses_after_bounce {
        ellipses_text(&mut s, "after the bounce", e);
    }
    s
}

/// The lines of one [`EllipseCalibration`]: the levels, each table, and the shares inside.
fn ellipses_text(s: &mut String, what: &str, e: &EllipseCalibration) {
    let list = |v: &[f64]| {
        v.iter()
            .map(|d| format!("{d:.4}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let shares = |v: &[Option<f64>]| {
        v.iter()
            .map(|x| x.map_or("-".to_string(), |x| format!("{:.1}", 100.0 * x)))
            .collect::<Vec<_>>()
            .join(" / ")
    };
    let levels: Vec<String> = ELLIPSE_LEVELS
        .iter()
        .map(|q| format!("{:.0}", 100.0 * q))
        .collect();
    let _ = writeln!(
        s,
        "ellipses {what}, levels {} %: squared Mahalanobis distances {} ({}) -> {}",
        levels.join(" / "),
        list(&e.current),
        if e.current_measured {
            "the model's"
        } else {
            "the Gaussian's"
        },
        list(&e.measured)
    );
    let _ = writeln!(
        s,
        "  inside, % per level: now {} (in the Gaussian's: {}); with the new constants, in the Gaussian's: {}",
        shares(&e.within_current),
        shares(&e.within_current_gaussian),
        shares(&e.within_gaussian)
    );
    for g in &e.held_out {
        let _ = writeln!(
            s,
            "  held out {} ({} crossings), the other groups' constants and table: {} (in the Gaussian's: {})",
            g.group,
            g.n,
            shares(&g.within),
            shares(&g.within_gaussian)
        );
    }
}

/// The comment line `--uncertainty --write` puts above the key it writes.
const UNCERTAINTY_COMMENT: &str =
    "# Landing uncertainty scale (calibrate-auto --uncertainty --write):";

/// What `--uncertainty --write` writes into `[constants]`.
#[derive(Debug, Clone, Copy)]
pub struct UncertaintyKeys<'a> {
    pub scale: f64,
    /// `model_error_accel`; `None`: none (an earlier one is taken out).
    pub model_error_accel: Option<f64>,
    /// `uncertainty_scale_after_bounce`; `None`: an earlier one is kept.
    pub scale_after_bounce: Option<f64>,
    /// `ellipse_mahalanobis2`; `None`: none (an earlier one is taken out).
    pub ellipses: Option<&'a [f64]>,
    /// `ellipse_mahalanobis2_after_bounce`; `None`: an earlier one is kept with the scale after
    /// the bounce it was measured with, unless a new scale after the bounce is written.
    pub ellipses_after_bounce: Option<&'a [f64]>,
    /// `time_uncertainty_scale` and `time_model_error`, each written where it is not its
    /// default (1, 0); an earlier one is taken out.
    pub time: (f64, f64),
    /// `time_uncertainty_scale_after_bounce`; `None`: an earlier one is kept.
    pub time_scale_after_bounce: Option<f64>,
    /// `time_half_widths`; `None`: none (an earlier one is taken out).
    pub time_half_widths: Option<&'a [f64]>,
    /// `time_half_widths_after_bounce`; `None`: an earlier one is kept with the time scale after
    /// the bounce, unless a new one is written.
    pub time_half_widths_after_bounce: Option<&'a [f64]>,
}

impl UncertaintyKeys<'_> {
    /// The scale alone.
    pub fn scale(scale: f64) -> Self {
        Self {
            scale,
            model_error_accel: None,
            scale_after_bounce: None,
            ellipses: None,
            ellipses_after_bounce: None,
            time: (1.0, 0.0),
            time_scale_after_bounce: None,
            time_half_widths: None,
            time_half_widths_after_bounce: None,
        }
    }
}

/// A TOML array of `values`.
pub(crate) fn toml_array(values: &[f64]) -> String {
    // `{:?}` keeps a whole number a float (`2.0`, not `2`).
    let v: Vec<String> = values.iter().map(|v| format!("{v:?}")).collect();
    format!("[{}]", v.join(", "))
}

/// `text` (a model.toml) with `uncertainty_scale` (and `model_error_accel`, the scale after the
/// bounce and the ellipses' tables, when given) at the end of its `[constants]` table under a
/// comment naming `command` (an earlier key and comment of this writer removed, and an earlier
/// `model_error_accel` and `ellipse_mahalanobis2`). Other lines are kept as they are. Errors when
/// the file has no `[constants]` table.
pub fn write_uncertainty_scale(
    text: &str,
    keys: &UncertaintyKeys<'_>,
    coverage: f64,
    flights: usize,
    command: &str,
) -> Result<String, CalibrateError> {
    let line =
        |key: &str, v: Option<String>| v.map_or_else(String::new, |v| format!("{key} = {v}\n"));
    let block = format!(
        "{UNCERTAINTY_COMMENT}\n#   {:.0} % of the physics crossings of {flights} training flights inside the stated {:.0} % ellipse:\n#   {command}\nuncertainty_scale = {}\n{}{}{}{}{}{}{}{}{}",
        100.0 * coverage,
        100.0 * coverage,
        keys.scale,
        line(
            "model_error_accel",
            keys.model_error_accel.map(|a| a.to_string())
        ),
        line(
            "uncertainty_scale_after_bounce",
            keys.scale_after_bounce.map(|k| k.to_string())
        ),
        line("ellipse_mahalanobis2", keys.ellipses.map(toml_array)),
        line(
            "ellipse_mahalanobis2_after_bounce",
            keys.ellipses_after_bounce.map(toml_array)
        ),
        line(
            "time_uncertainty_scale",
            (keys.time.0 != 1.0).then(|| format!("{:?}", keys.time.0))
        ),
        line(
            "time_model_error",
            (keys.time.1 != 0.0).then(|| format!("{:?}", keys.time.1))
        ),
        line(
            "time_uncertainty_scale_after_bounce",
            keys.time_scale_after_bounce.map(|s| format!("{s:?}"))
        ),
        line("time_half_widths", keys.time_half_widths.map(toml_array)),
        line(
            "time_half_widths_after_bounce",
            keys.time_half_widths_after_bounce.map(toml_array)
        ),
    );
    let mut replaced = vec![
        "uncertainty_scale",
        "model_error_accel",
        "ellipse_mahalanobis2",
        "time_uncertainty_scale",
        "time_model_error",
        "time_half_widths",
    ];
    // An earlier scale after the bounce (and its table) is replaced only by a new one.
    if keys.scale_after_bounce.is_some() || keys.ellipses_after_bounce.is_some() {
        replaced.push("uncertainty_scale_after_bounce");
        replaced.push("ellipse_mahalanobis2_after_bounce");
    }
    if keys.time_scale_after_bounce.is_some() || keys.time_half_widths_after_bounce.is_some() {
        replaced.push("time_uncertainty_scale_after_bounce");
        replaced.push("time_half_widths_after_bounce");
    }
    rewrite_constants(
        text,
        &replaced,
        UNCERTAINTY_COMMENT,
        &block,
        "uncertainty_scale",
    )
}

/// Writes `uncertainty_scale` (and `model_error_accel` where it is not 0, the scale after the
/// bounce and the ellipses' tables) into `dir/model.toml` ([`write_uncertainty_scale`]) and checks
/// that the file loads back into `model` with them.
pub fn write_uncertainty_model(
    dir: &Path,
    model: &SeedModel,
    u: &UncertaintyCalibration,
    command: &str,
) -> Result<PathBuf, CalibrateError> {
    let as_table = |v: &[f64]| -> Result<[f64; ELLIPSE_LEVELS.len()], CalibrateError> {
        v.try_into().map_err(|_| {
            CalibrateError::Input(format!(
                "an ellipse table of {} values, not {}",
                v.len(),
                ELLIPSE_LEVELS.len()
            ))
        })
    };
    let mut expected = model.clone();
    expected.physics.uncertainty_scale = u.scale;
    expected.physics.model_error_accel = u.model_error_accel;
    expected.physics.time_uncertainty_scale = u.time_scale;
    expected.physics.time_model_error = u.time_model_error;
    let time_table =
        (u.time_half_widths.len() == ELLIPSE_LEVELS.len()).then_some(u.time_half_widths.as_slice());
    expected.physics.time_half_widths = time_table.map(as_table).transpose()?;
    let time_after_table = u
        .time_scale_after_bounce
        .and((u.time_half_widths_after_bounce.len() == ELLIPSE_LEVELS.len()).then_some(()))
        .map(|()| u.time_half_widths_after_bounce.as_slice());
    if let Some(s) = u.time_scale_after_bounce {
        expected.physics.time_uncertainty_scale_after_bounce = Some(s);
        expected.physics.time_half_widths_after_bounce =
            time_after_table.map(as_table).transpose()?;
    }
    expected.physics.ellipse_mahalanobis2 = Some(as_table(&u.ellipses.measured)?);
    let after_table = u
        .scale_after_bounce
        .and(u.ellipses_after_bounce.as_ref())
        .map(|e| e.measured.as_slice());
    if let Some(k) = u.scale_after_bounce {
        expected.physics.uncertainty_scale_after_bounce = Some(k);
        expected.physics.ellipse_mahalanobis2_after_bounce =
            after_table.map(as_table).transpose()?;
    }
    let keys = UncertaintyKeys {
        scale: u.scale,
        model_error_accel: (u.model_error_accel != 0.0).then_some(u.model_error_accel),
        scale_after_bounce: u.scale_after_bounce,
        ellipses: Some(&u.ellipses.measured),
        ellipses_after_bounce: after_table,
        time: (u.time_scale, u.time_model_error),
        time_scale_after_bounce: u.time_scale_after_bounce,
        time_half_widths: time_table,
        time_half_widths_after_bounce: time_after_table,
    };
    rewrite_model(dir, &expected, "the model with this scale", |text| {
        write_uncertainty_scale(text, &keys, u.coverage, u.flights, command)
    })
}

/// The physics constants `--physics-grid` may vary (model.toml `[constants]` keys).
pub const PHYSICS_KEYS: [&str; 7] = [
    "drag_k",
    "drag_prior_std",
    "magnus_prior_std",
    "position_std",
    "physics_window",
    "launch_frames",
    "launch_frame_weight",
];

fn set_physics(model: &mut SeedModel, key: &str, v: f64) -> Result<(), CalibrateError> {
    match key {
        "drag_k" => model.drag_k = v,
        "drag_prior_std" => model.physics.drag_prior_std = v,
        "magnus_prior_std" => model.physics.magnus_prior_std = v,
        "position_std" => model.physics.position_std = v,
        "physics_window" => {
            if !(v.fract() == 0.0 && v >= 3.0 && v <= MAX_PHYSICS_WINDOW as f64) {
                return Err(CalibrateError::Input(format!(
                    "--physics-grid: physics_window {v} must be a whole number of points from 3 to {MAX_PHYSICS_WINDOW}"
                )));
            }
            model.physics.window = v as usize;
        }
        "launch_frames" => {
            if !(v.fract() == 0.0 && v >= 0.0 && v <= MAX_PHYSICS_WINDOW as f64) {
                return Err(CalibrateError::Input(format!(
                    "--physics-grid: launch_frames {v} must be a whole number of points from 0 to {MAX_PHYSICS_WINDOW}"
                )));
            }
            model.physics.launch_frames = v as usize;
        }
        "launch_frame_weight" => model.physics.launch_frame_weight = v,
        _ => {
            return Err(CalibrateError::Input(format!(
                "--physics-grid: `{key}` is not one of {}",
                PHYSICS_KEYS.join(", ")
            )));
        }
    }
    Ok(())
}

/// One setting of the physics grid.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PhysicsSetting {
    /// `(key, value)` for every key of the grid.
    pub values: Vec<(String, f64)>,
    /// The physics method's medians of the accuracy metric over all flights, [`REMAINING_MS`] order,
    /// `[horizontal, 3d]`, m.
    pub medians_m: Vec<[f64; 2]>,
    /// [`physics_objective`] over all flights, and over each group's flights (`groups` order).
    pub objective: f64,
    pub group_objectives: Vec<f64>,
}

/// The physics grid's result: every setting, the leave-one-group-out check and the choice.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PhysicsGrid {
    pub flights: usize,
    pub groups: Vec<(String, usize)>,
    pub settings: Vec<PhysicsSetting>,
    /// Per group: the setting chosen on the other groups' flights and its objective on this group's.
    pub held_out: Vec<(String, usize, f64)>,
    /// The setting with the lowest objective over all flights.
    pub chosen: usize,
}

/// The mean over the 10 medians (horizontal landing and 3D error at 400 ... 50 ms) of
/// `ln(median / base median)`: below 0 the setting is better than the model's own constants on
/// those flights (a geometric mean ratio of `exp(objective)`).
fn physics_objective(medians: &[[f64; 2]], base: &[[f64; 2]]) -> f64 {
    let mut sum = 0.0;
    let mut n = 0;
    for (a, b) in medians.iter().zip(base) {
        for axis in 0..2 {
            if a[axis].is_finite() && b[axis].is_finite() && a[axis] > 0.0 && b[axis] > 0.0 {
                sum += (a[axis] / b[axis]).ln();
                n += 1;
            } else if !a[axis].is_finite() {
                return f64::INFINITY;
            }
        }
    }
    if n == 0 {
        f64::INFINITY
    } else {
        sum / n as f64
    }
}

/// `--physics-grid`: the physics method streamed (as [`calibrate`] streams it) on the training
/// flights for every combination of the `grid` values of physics constants, scored by
/// [`physics_objective`] against the model's own constants; the setting with the lowest objective
/// over all flights is chosen, and each group is scored with the setting chosen on the others
/// (leave-one-group-out: does the choice carry over to flights it did not see?). Report only: the
/// chosen values are written into `[constants]` by hand (then `[auto]` is recalibrated).
pub fn physics_grid(
    model: &SeedModel,
    recordings: &[&Recording],
    grouping: &Grouping,
    grid: &[(String, Vec<f64>)],
) -> Result<PhysicsGrid, CalibrateError> {
    if grid.is_empty() || grid.iter().any(|(_, v)| v.is_empty()) {
        return Err(CalibrateError::Input(
            "--physics-grid needs KEY=V1,V2,... with at least one value".to_string(),
        ));
    }
    let mut flights = Vec::new();
    for rec in recordings {
        if let Some(truth) = accuracy::first_bounce(&rec.points, rec.surface_z) {
            let group = Some(grouping.group_of(&rec.name)?);
            flights.push(Flight { rec, truth, group });
        }
    }
    let mut groups: BTreeMap<String, usize> = BTreeMap::new();
    for f in &flights {
        *groups
            .entry(f.group.clone().unwrap_or_default())
            .or_default() += 1;
    }
    if groups.len() < 2 {
        return Err(CalibrateError::Input(
            "the physics grid's check needs at least two groups of flights with a bounce".into(),
        ));
    }
    let names: Vec<&String> = groups.keys().collect();
    let in_group = |f: &Flight, g: &str| f.group.as_deref() == Some(g);
    let medians = |scores: &[FlightScore], keep: &dyn Fn(usize) -> bool| {
        pooled(
            scores
                .iter()
                .enumerate()
                .filter(|(i, _)| keep(*i))
                .map(|(_, s)| s),
        )
        .to_vec()
    };
    let base: Vec<FlightScore> = flights
        .iter()
        .map(|f| score_flight(model, f, Method::Physics))
        .collect();
    // Every combination of the grid's values (the first key varies slowest).
    let mut combos: Vec<Vec<(String, f64)>> = vec![Vec::new()];
    for (key, values) in grid {
        let mut next = Vec::new();
        for c in &combos {
            for &v in values {
                let mut c = c.clone();
                c.push((key.clone(), v));
                next.push(c);
            }
        }
        combos = next;
    }
    let mut settings = Vec::new();
    let mut all_scores = Vec::new();
    for values in combos {
        let mut m = model.clone();
        for (k, v) in &values {
            set_physics(&mut m, k, *v)?;
        }
        m.validate().map_err(|e| {
            CalibrateError::Input(format!("--physics-grid setting {values:?}: {e}"))
        })?;
        let scores: Vec<FlightScore> = flights
            .iter()
            .map(|f| score_flight(&m, f, Method::Physics))
            .collect();
        let all = medians(&scores, &|_| true);
        let objective = physics_objective(&all, &medians(&base, &|_| true));
        let group_objectives = names
            .iter()
            .map(|g| {
                let keep = |i: usize| in_group(&flights[i], g);
                physics_objective(&medians(&scores, &keep), &medians(&base, &keep))
            })
            .collect();
        settings.push(PhysicsSetting {
            values,
            medians_m: all,
            objective,
            group_objectives,
        });
        all_scores.push(scores);
    }
    let argmin = |objective: &dyn Fn(usize) -> f64| {
        (0..settings.len())
            .min_by(|&a, &b| objective(a).total_cmp(&objective(b)))
            .unwrap_or(0)
    };
    let held_out = names
        .iter()
        .enumerate()
        .map(|(gi, g)| {
            let others = |i: usize| !in_group(&flights[i], g);
            let base_others = medians(&base, &others);
            let chosen =
                argmin(&|s| physics_objective(&medians(&all_scores[s], &others), &base_others));
            ((*g).clone(), chosen, settings[chosen].group_objectives[gi])
        })
        .collect();
    let chosen = argmin(&|s| settings[s].objective);
    Ok(PhysicsGrid {
        flights: flights.len(),
        groups: groups.into_iter().collect(),
        settings,
        held_out,
        chosen,
    })
}

/// The text report of [`physics_grid`].
pub fn physics_grid_text(g: &PhysicsGrid) -> String {
    let mut s = String::new();
    let label = |i: usize| {
        g.settings[i]
            .values
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let groups: Vec<String> = g.groups.iter().map(|(n, c)| format!("{n} ({c})")).collect();
    let _ = writeln!(
        s,
        "physics grid on {} flights, groups {}; objective: mean ln(median / the model's own) over the 10 medians (horizontal and 3D, 400 ... 50 ms), < 0 is better",
        g.flights,
        groups.join(", ")
    );
    let _ = writeln!(
        s,
        "  setting | all flights | per group | medians horizontal(3d) mm, 400 ... 50 ms"
    );
    for (i, st) in g.settings.iter().enumerate() {
        let per: Vec<String> = st
            .group_objectives
            .iter()
            .map(|o| format!("{o:+.3}"))
            .collect();
        let med: Vec<String> = st
            .medians_m
            .iter()
            .map(|p| format!("{:.2}({:.2})", p[0] * 1e3, p[1] * 1e3))
            .collect();
        let _ = writeln!(
            s,
            "  {} | {:+.3} | {} | {}",
            label(i),
            st.objective,
            per.join(" "),
            med.join(" ")
        );
    }
    for (group, chosen, objective) in &g.held_out {
        let _ = writeln!(
            s,
            "held out {group}: chosen on the other groups {} -> {objective:+.3} on {group}",
            label(*chosen)
        );
    }
    let _ = writeln!(
        s,
        "chosen on all flights: {} ({:+.3})",
        label(g.chosen),
        g.settings[g.chosen].objective
    );
    s
}

/// A method x look-ahead table as a TOML array of arrays, `decimals` after the point.
fn table(t: &MethodErrors, decimals: usize) -> String {
    let rows: Vec<String> = t
        .iter()
        .map(|r| {
            let cells: Vec<String> = r.iter().map(|v| format!("{v:.decimals$}")).collect();
            format!("[{}]", cells.join(", "))
        })
        .collect();
    format!("[{}]", rows.join(", "))
}

/// The `[auto]` table for `cal` (the model's `ewma_weight`, `transition_s`, `sharpness`, and its
/// `physics_margin` where the calibration chose none), headed by a comment naming `command`.
pub fn auto_table(cal: &Calibration, current: &AutoConstants, command: &str) -> String {
    let mut s = String::from("[auto]\n");
    let _ = writeln!(
        s,
        "# Written by `{command}` ({} training flights; rows seed, seed_free, physics, parabola; columns 50, 100, 200, 300, 400 ms).",
        cal.flights
    );
    let _ = writeln!(
        s,
        "prior_horizontal_m = {}",
        table(&cal.prior_horizontal_m, DECIMALS)
    );
    let _ = writeln!(
        s,
        "prior_vertical_m = {}",
        table(&cal.prior_vertical_m, DECIMALS)
    );
    let _ = writeln!(s, "ewma_weight = {:?}", current.ewma_weight);
    match cal.physics_margin {
        Some(m) => {
            let chosen = cal
                .margins
                .iter()
                .find(|r| !r.stacked && r.physics_margin == m);
            let others: Vec<String> = cal
                .margins
                .iter()
                .filter(|r| r.stacked || r.physics_margin != m)
                .map(|r| {
                    if r.stacked {
                        format!("stacking weights {}", r.worse)
                    } else {
                        format!("{} {}", r.physics_margin, r.worse)
                    }
                })
                .collect();
            let groups: Vec<&str> = cal.groups.iter().map(|(g, _)| g.as_str()).collect();
            let _ = writeln!(
                s,
                "# Chosen by leave-one-group-out cross-validation (groups {}, each predicted with the others' priors): {} of 10 medians worse than the best method, worst ratio {:.3}; other margins (medians worse): {}.",
                groups.join(", "),
                chosen.map_or(0, |r| r.worse),
                chosen.map_or(f64::NAN, |r| r.worst_ratio),
                others.join(", ")
            );
            let _ = writeln!(s, "physics_margin = {m:?}");
        }
        None => {
            let _ = writeln!(s, "physics_margin = {:?}", current.physics_margin);
        }
    }
    let _ = writeln!(s, "transition_s = {:?}", current.transition_s);
    let _ = writeln!(s, "sharpness = {:?}", current.sharpness);
    if let Some(w) = chosen_stack(cal) {
        let stack = cal.margins.iter().find(|r| r.stacked);
        let _ = writeln!(
            s,
            "# Stacking weights (rows seed, seed_free, physics, parabola; columns 50..400 ms), fitted on all {} flights; chosen by the same cross-validation (each group with weights fitted on the others): {} of 10 medians worse than the best method, worst ratio {:.3}.",
            cal.flights,
            stack.map_or(0, |r| r.worse),
            stack.map_or(f64::NAN, |r| r.worst_ratio),
        );
        let _ = writeln!(s, "weights_horizontal = {}", table(&w[0], 1));
        let _ = writeln!(s, "weights_vertical = {}", table(&w[1], 1));
    }
    s
}

/// The stacking weights the calibration writes: fitted and chosen by its cross-validation.
pub fn chosen_stack(cal: &Calibration) -> Option<[MethodErrors; 2]> {
    cal.stack_weights.filter(|_| cal.stack_chosen)
}

/// `model_toml` with its `[auto]` table (and the comment lines directly above the next table left
/// alone) replaced by `table`, or `table` appended when there is none. Everything else is kept as is.
pub fn replace_auto_table(model_toml: &str, table: &str) -> String {
    let lines: Vec<&str> = model_toml.split_inclusive('\n').collect();
    let is_header = crate::recording::is_toml_table_header;
    let Some(start) = lines.iter().position(|l| l.trim() == "[auto]") else {
        let mut out = model_toml.to_string();
        if !out.is_empty() && !out.ends_with('\n') {
            out.push('\n');
        }
        if !out.is_empty() {
            out.push('\n');
        }
        out.push_str(table);
        return out;
    };
    let mut end = lines[start + 1..]
        .iter()
        .position(|l| is_header(l))
        .map_or(lines.len(), |p| start + 1 + p);
    if end < lines.len() {
        // Comments and blank lines right above the next table belong to it.
        while end > start + 1 {
            let t = lines[end - 1].trim();
            if t.is_empty() || t.starts_with('#') {
                end -= 1;
            } else {
                break;
            }
        }
    }
    let mut out: String = lines[..start].concat();
    out.push_str(table);
    if end < lines.len() && !lines[end].trim().is_empty() {
        out.push('\n');
    }
    out.push_str(&lines[end..].concat());
    out
}

/// Writes `cal` into `dir/model.toml` and checks the result: it loads (with `dir/weights.safetensors`)
/// into a model equal to `model` but for `[auto]`, whose values are the calibration's.
pub fn write_model(
    dir: &Path,
    model: &SeedModel,
    cal: &Calibration,
    command: &str,
) -> Result<PathBuf, CalibrateError> {
    let mut expected = model.clone();
    expected.auto.prior_horizontal_m = cal.prior_horizontal_m;
    expected.auto.prior_vertical_m = cal.prior_vertical_m;
    if let Some(m) = cal.physics_margin {
        expected.auto.physics_margin = m;
    }
    expected.auto.fixed_weights = chosen_stack(cal);
    rewrite_model(dir, &expected, "the calibrated model", |text| {
        Ok(replace_auto_table(
            text,
            &auto_table(cal, &model.auto, command),
        ))
    })
}

/// Rewrites `dir/model.toml` by `edit`, only if the result loads (with `dir/weights.safetensors`)
/// into `expected` (`what` names it in the error). Returns the file's path.
pub(crate) fn rewrite_model(
    dir: &Path,
    expected: &SeedModel,
    what: &str,
    edit: impl FnOnce(&str) -> Result<String, CalibrateError>,
) -> Result<PathBuf, CalibrateError> {
    let path = dir.join("model.toml");
    let text = std::fs::read_to_string(&path).map_err(|e| io(&path, e))?;
    let weights_path = dir.join("weights.safetensors");
    let weights = read_weights(dir).map_err(|e| io(&weights_path, e))?;
    let new = edit(&text)?;
    let loaded = SeedModel::from_parts(&new, &weights).map_err(|e| io(&path, e))?;
    if &loaded != expected {
        return Err(io(
            &path,
            format!("the rewritten file does not load back into {what} (not written)"),
        ));
    }
    std::fs::write(&path, new).map_err(|e| io(&path, e))?;
    Ok(path)
}

/// The bytes of `dir/weights.safetensors`; none (empty) when the file does not exist, as for a
/// model of the ball's physics alone (the parser then refuses a model.toml that needs weights,
/// naming the file).
pub fn read_weights(dir: &Path) -> std::io::Result<Vec<u8>> {
    match std::fs::read(dir.join("weights.safetensors")) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        other => other,
    }
}

/// Loads `dir/model.toml` and `dir/weights.safetensors` (if it has one).
pub fn load_model(dir: &Path) -> Result<SeedModel, CalibrateError> {
    let path = dir.join("model.toml");
    let text = std::fs::read_to_string(&path).map_err(|e| io(&path, e))?;
    let weights_path = dir.join("weights.safetensors");
    let weights = read_weights(dir).map_err(|e| io(&weights_path, e))?;
    SeedModel::from_parts(&text, &weights).map_err(|e| io(&path, e))
}

/// The text report.
pub fn report_text(cal: &Calibration) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{} flights scored, {} recordings without a bounce skipped",
        cal.flights, cal.no_bounce
    );
    let mm = |v: f64| format!("{:.2}", v * 1e3);
    for (name, t) in [
        ("prior_horizontal_m", &cal.prior_horizontal_m),
        ("prior_vertical_m", &cal.prior_vertical_m),
    ] {
        let _ = writeln!(s, "{name} (mm; 50 100 200 300 400 ms):");
        for (name, row) in ROW_NAMES.iter().zip(t) {
            if row.iter().all(|&v| v == UNAVAILABLE_PRIOR_M) {
                let _ = writeln!(s, "  {name:10} - (the model cannot run it: never chosen)");
                continue;
            }
            let cells: Vec<String> = row.iter().map(|v| mm(*v)).collect();
            let _ = writeln!(s, "  {name:10} {}", cells.join(" "));
        }
    }
    let row = |v: &[[f64; 2]]| {
        v.iter()
            .map(|p| format!("{}({})", mm(p[0]), mm(p[1])))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let _ = writeln!(
        s,
        "each method on all the flights: medians of the accuracy metric, horizontal(3d), mm; remaining 400 300 200 100 50 ms:"
    );
    for (name, v) in &cal.method_medians_m {
        if v.iter().flatten().all(|x| x.is_nan()) {
            let _ = writeln!(s, "  {name:14} - (no answers)");
            continue;
        }
        let _ = writeln!(s, "  {name:14} {}", row(v));
    }
    if cal.groups.is_empty() {
        return s;
    }
    let groups: Vec<String> = cal
        .groups
        .iter()
        .map(|(g, n)| format!("{g} ({n})"))
        .collect();
    let _ = writeln!(
        s,
        "cross-validation over groups {}; pooled medians horizontal(3d), mm; remaining 400 300 200 100 50 ms (the methods' rows above are the same flights):",
        groups.join(", ")
    );
    let _ = writeln!(s, "  {:14} {}", "best", row(&cal.best_medians_m));
    for r in &cal.margins {
        let label = if r.stacked {
            "auto stacked".to_string()
        } else {
            format!("auto pm={:<5}", r.physics_margin)
        };
        let _ = writeln!(
            s,
            "  {label:14} {} | worse {} worst ratio {:.3}",
            row(&r.medians_m),
            r.worse,
            r.worst_ratio
        );
    }
    if let Some(m) = cal.physics_margin {
        let _ = writeln!(s, "physics_margin = {m}");
    }
    if let Some(w) = &cal.stack_weights {
        let _ = writeln!(
            s,
            "stacking weights (all flights; rows seed, seed_free, physics, parabola; columns 50..400 ms){}:",
            if cal.stack_chosen {
                ", chosen"
            } else {
                ", not chosen"
            }
        );
        let _ = writeln!(s, "  horizontal {}", table(&w[0], 1));
        let _ = writeln!(s, "  vertical   {}", table(&w[1], 1));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_auto_table_ends_at_an_array_of_tables_header() {
        let toml = "[bounce]\nx = 1\n\n[auto]\nsharpness = 1\nrows = [\n[1.0, 2.0]\n]\n\n# staged\n[[rebound_correction]]\nlength = 3\n";
        let out = replace_auto_table(toml, "[auto]\nsharpness = 2\n");
        assert_eq!(
            out,
            "[bounce]\nx = 1\n\n[auto]\nsharpness = 2\n\n# staged\n[[rebound_correction]]\nlength = 3\n"
        );
    }
    use crate::recording::{self, Units};
    use crate::simulate::{self, SimulateOptions};

    fn priors(drag_k: f64) -> balltraj_predictor::physics::fit::CalibratedPriors {
        balltraj_predictor::physics::fit::CalibratedPriors {
            magnus_prior_mean: [0.001, 0.25, -0.5],
            magnus_prior_std: 0.125,
            magnus_axis_std: [0.1, 0.125, 0.05],
            drag_k,
            drag_prior_std: 0.0075,
            flights: 42,
        }
    }

    /// The four keys replace the table's own (wherever they were in it), the other keys, comments
    /// and tables stay, and writing again replaces the first writing instead of adding to it.
    #[test]
    fn physics_priors_replace_their_keys_in_constants_only() {
        let toml = "format = 1\n\n[constants]\nc_y2 = -1.5\ndrag_k = 0.14\n# a note\nmagnus_prior_std = 10\n\n[features]\ndrag_k = 7\n";
        let once = write_physics_priors(toml, &priors(0.2178), "cmd A").expect("written");
        assert_eq!(
            once,
            "format = 1\n\n[constants]\nc_y2 = -1.5\n# a note\n# Physics priors (calibrate-auto --physics-priors --write): fits of 42 whole pre-bounce flights,\n#   cmd A\ndrag_k = 0.2178\nmagnus_prior_mean = [0.001, 0.25, -0.5]\nmagnus_prior_std = 0.125\ndrag_prior_std = 0.0075\n\n[features]\ndrag_k = 7\n"
        );
        let twice = write_physics_priors(&once, &priors(0.3), "cmd B").expect("written");
        assert_eq!(
            twice,
            once.replace("cmd A", "cmd B")
                .replace("drag_k = 0.2178", "drag_k = 0.3")
        );
        let e = write_physics_priors("[features]\nx = 1\n", &priors(0.2), "cmd").unwrap_err();
        assert!(e.to_string().contains("no [constants]"), "{e}");
    }

    fn keys(scale: f64, accel: Option<f64>, after: Option<f64>) -> UncertaintyKeys<'static> {
        UncertaintyKeys {
            model_error_accel: accel,
            scale_after_bounce: after,
            ..UncertaintyKeys::scale(scale)
        }
    }

    #[test]
    fn the_uncertainty_scale_replaces_its_key_in_constants_only() {
        let toml = "format = 1\n\n[constants]\nc_y2 = -1.5\nuncertainty_scale = 7\n# a note\n\n[features]\nuncertainty_scale = 3\n";
        let once = write_uncertainty_scale(toml, &keys(0.96, None, None), 0.9, 132, "cmd A")
            .expect("written");
        assert_eq!(
            once,
            "format = 1\n\n[constants]\nc_y2 = -1.5\n# a note\n# Landing uncertainty scale (calibrate-auto --uncertainty --write):\n#   90 % of the physics crossings of 132 training flights inside the stated 90 % ellipse:\n#   cmd A\nuncertainty_scale = 0.96\n\n[features]\nuncertainty_scale = 3\n"
        );
        let twice = write_uncertainty_scale(&once, &keys(1.5, None, None), 0.9, 132, "cmd B")
            .expect("written");
        assert_eq!(
            twice,
            once.replace("cmd A", "cmd B")
                .replace("uncertainty_scale = 0.96", "uncertainty_scale = 1.5")
        );
        // A model error term goes under the scale, and a later write without one takes it out.
        let with = write_uncertainty_scale(&once, &keys(0.5, Some(0.04), None), 0.9, 132, "cmd C")
            .expect("written");
        assert_eq!(
            with,
            once.replace("cmd A", "cmd C").replace(
                "uncertainty_scale = 0.96\n",
                "uncertainty_scale = 0.5\nmodel_error_accel = 0.04\n"
            )
        );
        let without = write_uncertainty_scale(&with, &keys(0.96, None, None), 0.9, 132, "cmd A")
            .expect("written");
        assert_eq!(without, once);
        // The scale after the bounce goes last; a later write that fits none keeps it, and one
        // that fits one replaces it.
        let after =
            write_uncertainty_scale(&once, &keys(0.5, Some(0.04), Some(1.1)), 0.9, 132, "cmd D")
                .expect("written");
        assert_eq!(
            after,
            once.replace("cmd A", "cmd D").replace(
                "uncertainty_scale = 0.96\n",
                "uncertainty_scale = 0.5\nmodel_error_accel = 0.04\nuncertainty_scale_after_bounce = 1.1\n"
            )
        );
        let kept = write_uncertainty_scale(&after, &keys(0.96, None, None), 0.9, 132, "cmd A")
            .expect("written");
        assert_eq!(
            kept.matches("uncertainty_scale_after_bounce = 1.1").count(),
            1,
            "{kept}"
        );
        let again =
            write_uncertainty_scale(&after, &keys(0.5, Some(0.04), Some(1.2)), 0.9, 132, "cmd D")
                .expect("written");
        assert_eq!(again, after.replace("= 1.1", "= 1.2"));
        // The tables go last; a later write without a table before the bounce takes it out, one
        // without a table after it keeps that one with its scale.
        let before = [1.0, 2.0, 4.6, 6.0, 12.5];
        let after_table = [0.7, 2.0, 4.6, 6.5, 15.0];
        let tables = UncertaintyKeys {
            ellipses: Some(&before),
            ellipses_after_bounce: Some(&after_table),
            ..keys(0.5, Some(0.04), Some(1.2))
        };
        let with_tables =
            write_uncertainty_scale(&after, &tables, 0.9, 132, "cmd D").expect("written");
        assert_eq!(
            with_tables,
            again.replace(
                "uncertainty_scale_after_bounce = 1.2\n",
                "uncertainty_scale_after_bounce = 1.2\nellipse_mahalanobis2 = [1.0, 2.0, 4.6, 6.0, 12.5]\nellipse_mahalanobis2_after_bounce = [0.7, 2.0, 4.6, 6.5, 15.0]\n"
            )
        );
        let kept_after =
            write_uncertainty_scale(&with_tables, &keys(0.96, None, None), 0.9, 132, "cmd A")
                .expect("written");
        assert!(
            !kept_after.contains("ellipse_mahalanobis2 ="),
            "{kept_after}"
        );
        assert_eq!(
            kept_after
                .matches("ellipse_mahalanobis2_after_bounce = [0.7, 2.0, 4.6, 6.5, 15.0]")
                .count(),
            1,
            "{kept_after}"
        );
        // The time's keys go after the tables where they are not their defaults; a later write
        // with the defaults takes them out, one without a time scale after the bounce keeps that.
        let time_table = [0.66, 1.15, 1.64, 2.14, 3.69];
        let timed = UncertaintyKeys {
            time: (0.78, 0.08),
            time_scale_after_bounce: Some(1.1),
            time_half_widths: Some(&time_table),
            ..keys(0.96, None, None)
        };
        let with_time =
            write_uncertainty_scale(&kept_after, &timed, 0.9, 132, "cmd T").expect("written");
        assert!(
            with_time.contains(
                "uncertainty_scale = 0.96\ntime_uncertainty_scale = 0.78\ntime_model_error = 0.08\ntime_uncertainty_scale_after_bounce = 1.1\ntime_half_widths = [0.66, 1.15, 1.64, 2.14, 3.69]\n"
            ),
            "{with_time}"
        );
        let untimed =
            write_uncertainty_scale(&with_time, &keys(0.96, None, None), 0.9, 132, "cmd A")
                .expect("written");
        assert!(
            !untimed.contains("time_uncertainty_scale =")
                && !untimed.contains("time_model_error")
                && !untimed.contains("time_half_widths ="),
            "{untimed}"
        );
        assert_eq!(
            untimed
                .matches("time_uncertainty_scale_after_bounce = 1.1")
                .count(),
            1,
            "{untimed}"
        );
        let e = write_uncertainty_scale(
            "[features]\nx = 1\n",
            &UncertaintyKeys::scale(1.0),
            0.9,
            1,
            "cmd",
        )
        .unwrap_err();
        assert!(e.to_string().contains("no [constants]"), "{e}");
    }

    /// Written into a real model directory, the priors load back as the model's physics constants
    /// and nothing else changes.
    #[test]
    fn physics_priors_written_into_a_model_load_back() {
        let dir = tempfile::tempdir().expect("temp dir");
        for f in ["model.toml", "weights.safetensors"] {
            std::fs::copy(repo_model_dir().join(f), dir.path().join(f)).expect("copy");
        }
        let model = load_model(dir.path()).expect("model");
        let p = priors(0.15);
        write_priors_model(dir.path(), &model, &p, "cmd").expect("written");
        let back = load_model(dir.path()).expect("reloads");
        assert_eq!(back.drag_k, 0.15);
        assert_eq!(back.physics.magnus_prior_mean, p.magnus_prior_mean);
        assert_eq!(back.physics.magnus_prior_std, 0.125);
        assert_eq!(back.physics.drag_prior_std, 0.0075);
        assert_eq!(back.auto, model.auto);
        assert_eq!(back.bounce, model.bounce);
        assert_eq!(back.rebound_correction, model.rebound_correction);
    }

    fn repo_model_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/table_tennis/1")
    }

    /// A small simulated table-tennis data set (realistic camera noise), loaded as replay loads one.
    fn simulated(dir: &Path, count: usize) -> recording::Dataset {
        let opts = SimulateOptions {
            noise_mm: 1.0,
            ..SimulateOptions::clean("table_tennis", count, 11)
        };
        simulate::simulate_dataset(&opts, dir).unwrap();
        let ds = recording::load_dataset(dir, Units::default()).unwrap();
        assert_eq!(ds.files_failed(), 0);
        ds
    }

    /// Two groups: even and odd recording numbers.
    fn halves(ds: &recording::Dataset) -> Grouping {
        Grouping::Table(
            ds.recordings()
                .enumerate()
                .map(|(i, r)| {
                    let stem = r.name.strip_suffix(".csv").unwrap().to_string();
                    (stem, (i % 2).to_string())
                })
                .collect(),
        )
    }

    /// `--uncertainty` on simulated table-tennis flights (1 mm noise) with the shipped table-tennis
    /// model: every flight's physics landings are scored, the scale found puts 90 % inside the 90 %
    /// ellipse on all of them, each half is checked with the other's scale, and bad settings are
    /// refused.
    #[test]
    fn the_uncertainty_calibration_scores_physics_landings_and_checks_each_group() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = simulated(&tmp.path().join("data"), 12);
        let model = load_model(&repo_model_dir()).unwrap();
        let recs: Vec<&Recording> = ds.recordings().collect();
        let grouping = halves(&ds);
        let settings = |coverage: f64, truth_noise_m: f64| UncertaintySettings {
            coverage,
            truth_noise_m,
            plane_fractions: Vec::new(),
            model_error: false,
            after_bounce_fractions: Vec::new(),
            time_spread: false,
        };
        let u =
            uncertainty_calibration(&model, &recs, Some(&grouping), &settings(0.9, 0.001)).unwrap();
        assert!(u.flights >= 9, "{} flights", u.flights);
        assert_eq!(u.n, u.rows.iter().map(|r| r.n).sum::<usize>());
        assert!(u.n >= 3 * u.flights, "{} landings", u.n);
        assert!(u.scale.is_finite() && u.scale > 0.0, "{}", u.scale);
        assert_eq!(u.model_error_accel, model.physics.model_error_accel);
        let inside: f64 = u
            .rows
            .iter()
            .map(|r| r.within_90_calibrated.unwrap_or(0.0) * r.n as f64)
            .sum::<f64>()
            / u.n as f64;
        assert!(
            (0.85..=0.95).contains(&inside),
            "{inside} inside the 90 % ellipse"
        );
        assert_eq!(u.held_out.len(), 2);
        assert_eq!(u.held_out.iter().map(|g| g.n).sum::<usize>(), u.n);
        for bad in [(0.0, 0.0), (1.0, 0.0), (0.9, -1.0), (0.9, f64::NAN)] {
            assert!(uncertainty_calibration(&model, &recs, None, &settings(bad.0, bad.1)).is_err());
        }
        let bad_plane = UncertaintySettings {
            plane_fractions: vec![1.0],
            ..settings(0.9, 0.001)
        };
        assert!(uncertainty_calibration(&model, &recs, None, &bad_plane).is_err());
    }

    /// The ellipses of each level are the quantiles of the crossings' distances with the new
    /// constants: a model carrying them holds each level of its crossings (to a crossing or two),
    /// and calibrating it again measures the same table. Each group is checked with the others'.
    #[test]
    fn the_ellipses_of_each_level_are_measured_on_the_crossings_and_measure_again_the_same() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = simulated(&tmp.path().join("data"), 12);
        let mut model = load_model(&repo_model_dir()).unwrap();
        model.physics.ellipse_mahalanobis2 = None;
        let recs: Vec<&Recording> = ds.recordings().collect();
        let grouping = halves(&ds);
        let settings = UncertaintySettings {
            coverage: 0.9,
            truth_noise_m: 0.001,
            plane_fractions: vec![0.5],
            model_error: false,
            after_bounce_fractions: Vec::new(),
            time_spread: false,
        };
        let u = uncertainty_calibration(&model, &recs, Some(&grouping), &settings).unwrap();
        let e = &u.ellipses;
        assert!(!e.current_measured);
        assert_eq!(e.current, gaussian_ellipse_mahalanobis2().to_vec());
        assert_eq!(e.measured.len(), ELLIPSE_LEVELS.len());
        assert!(
            e.measured.windows(2).all(|w| w[1] > w[0]),
            "{:?}",
            e.measured
        );
        // The 90 % ellipse is near the Gaussian's: the scale was fitted there.
        assert!(
            (e.measured[2] / chi2_2(0.9) - 1.0).abs() < 0.1,
            "{:?}",
            e.measured
        );
        assert!(u.ellipses_after_bounce.is_none());
        assert_eq!(e.held_out.len(), 2);
        for g in &e.held_out {
            assert_eq!(g.within.len(), ELLIPSE_LEVELS.len());
            assert!(
                g.within
                    .iter()
                    .all(|w| w.is_some_and(|w| (0.0..=1.0).contains(&w)))
            );
        }
        let mut carrying = model.clone();
        carrying.physics.uncertainty_scale = u.scale;
        carrying.physics.ellipse_mahalanobis2 =
            Some(e.measured.clone().try_into().expect("five levels"));
        let again = uncertainty_calibration(&carrying, &recs, Some(&grouping), &settings).unwrap();
        assert_eq!(again.scale, u.scale);
        assert_eq!(again.ellipses.measured, e.measured);
        assert!(again.ellipses.current_measured);
        let slack = 3.0 / u.n as f64;
        for (w, q) in again.ellipses.within_current.iter().zip(ELLIPSE_LEVELS) {
            let w = w.expect("crossings");
            assert!(
                (w - q).abs() <= slack,
                "{w} inside the {q} ellipse (n {})",
                u.n
            );
        }
        // The Gaussian's ellipses at the same constants hold what they hold; the table differs
        // from them where they miss their level.
        for ((w, q), (m, g)) in e
            .within_gaussian
            .iter()
            .zip(ELLIPSE_LEVELS)
            .zip(e.measured.iter().zip(gaussian_ellipse_mahalanobis2()))
        {
            let w = w.expect("crossings");
            if w > q + slack {
                assert!(
                    *m < g,
                    "{w} inside the Gaussian's {q} ellipse, table {m} vs {g}"
                );
            }
            if w < q - slack {
                assert!(
                    *m > g,
                    "{w} inside the Gaussian's {q} ellipse, table {m} vs {g}"
                );
            }
        }
    }

    /// `--time-spread` fits the time's scale and model error on the crossings before the bounce
    /// (and the scale after it on those after it) so that the asked share of the times falls
    /// within the central interval; a model carrying them is served with them: calibrated again,
    /// its times hold that share now and the same constants come out. Without `--time-spread` the
    /// model's are kept.
    #[test]
    fn the_time_spread_is_fitted_on_the_crossings_and_served_as_fitted() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = simulated(&tmp.path().join("data"), 12);
        let mut model = load_model(&repo_model_dir()).unwrap();
        model.physics.time_uncertainty_scale = 1.0;
        model.physics.time_model_error = 0.0;
        model.physics.time_uncertainty_scale_after_bounce = None;
        let recs: Vec<&Recording> = ds.recordings().collect();
        let grouping = halves(&ds);
        let settings = UncertaintySettings {
            coverage: 0.9,
            truth_noise_m: 0.001,
            plane_fractions: vec![0.5],
            model_error: false,
            after_bounce_fractions: vec![0.5],
            time_spread: true,
        };
        let u = uncertainty_calibration(&model, &recs, Some(&grouping), &settings).unwrap();
        assert!(u.n_time > 0 && u.n_time <= u.n, "{} of {}", u.n_time, u.n);
        assert_eq!(
            u.n_time,
            u.rows
                .iter()
                .filter(|r| !r.after_bounce)
                .map(|r| r.n_time)
                .sum::<usize>()
        );
        let slack = 2.0 / u.n_time as f64;
        let within = u.time_within[1].expect("times");
        assert!(
            (within - 0.9).abs() <= slack,
            "{within} within the central 90 %"
        );
        assert!(u.time_scale > 0.0 && TIME_MODEL_ERROR_GRID.contains(&u.time_model_error));
        let s_after = u
            .time_scale_after_bounce
            .expect("a time scale after the bounce");
        let after = u.time_within_after_bounce[1].expect("times after the bounce");
        assert!(
            (after - 0.9).abs() <= 2.0 / u.n_time_after_bounce as f64,
            "{after} after the bounce"
        );
        assert_eq!(u.held_out.len(), 2);
        assert!(u.held_out.iter().all(|g| g.time_within.is_some()));
        // The time's intervals at each level, measured with the new constants: rising, the 90 %
        // one near a Gaussian's (the scale was fitted there).
        for t in [&u.time_half_widths, &u.time_half_widths_after_bounce] {
            assert_eq!(t.len(), ELLIPSE_LEVELS.len());
            assert!(t.windows(2).all(|w| w[1] > w[0]), "{t:?}");
            assert!((t[2] / 1.644_853_6 - 1.0).abs() < 0.05, "{t:?}");
        }
        // Served with the fitted constants (and the spread's): the same shares now, the same fit.
        let mut calibrated = model.clone();
        calibrated.physics.uncertainty_scale = u.scale;
        calibrated.physics.uncertainty_scale_after_bounce = u.scale_after_bounce;
        calibrated.physics.time_uncertainty_scale = u.time_scale;
        calibrated.physics.time_model_error = u.time_model_error;
        calibrated.physics.time_uncertainty_scale_after_bounce = Some(s_after);
        let again =
            uncertainty_calibration(&calibrated, &recs, Some(&grouping), &settings).unwrap();
        for (now, then) in again.time_within_now.iter().zip(u.time_within) {
            let (now, then) = (now.expect("times"), then.expect("times"));
            assert!(
                (now - then).abs() <= 1.0 / u.n_time as f64,
                "{now} vs {then}"
            );
        }
        let (now, then) = (again.time_within_after_bounce_now[1].expect("times"), after);
        assert!(
            (now - then).abs() <= 1.0 / u.n_time_after_bounce as f64,
            "{now} vs {then}"
        );
        assert_eq!(again.time_model_error, u.time_model_error);
        assert!((again.time_scale / u.time_scale - 1.0).abs() < 2e-3);
        let again_after = again.time_scale_after_bounce.expect("fitted again");
        assert!(
            (again_after / s_after - 1.0).abs() < 2e-3,
            "{again_after} vs {s_after}"
        );
        // Without --time-spread, the model's are kept and scored.
        let kept = uncertainty_calibration(
            &calibrated,
            &recs,
            None,
            &UncertaintySettings {
                time_spread: false,
                ..settings.clone()
            },
        )
        .unwrap();
        assert_eq!(
            (
                kept.time_scale,
                kept.time_model_error,
                kept.time_scale_after_bounce
            ),
            (u.time_scale, u.time_model_error, None)
        );
        assert_eq!(kept.time_within, kept.time_within_now);
        assert_eq!(
            kept.time_within_after_bounce,
            kept.time_within_after_bounce_now
        );
    }

    /// `--plane-fractions` scores each flight's crossing of the planes on the way down as well
    /// (a row per plane and remaining time), and `--model-error` picks a model error term from the
    /// grid whose rows are no further from the asked coverage than without one.
    #[test]
    fn the_model_error_is_fitted_over_the_landing_and_higher_planes() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = simulated(&tmp.path().join("data"), 12);
        let model = load_model(&repo_model_dir()).unwrap();
        let recs: Vec<&Recording> = ds.recordings().collect();
        let settings = UncertaintySettings {
            coverage: 0.9,
            truth_noise_m: 0.001,
            plane_fractions: vec![0.5],
            model_error: true,
            after_bounce_fractions: Vec::new(),
            time_spread: false,
        };
        let u = uncertainty_calibration(&model, &recs, None, &settings).unwrap();
        assert_eq!(u.rows.len(), 2 * REMAINING_MS.len());
        assert_eq!((u.scale_after_bounce, u.n_after_bounce), (None, 0));
        let on_plane: usize = u
            .rows
            .iter()
            .filter(|r| r.plane_fraction == Some(0.5))
            .map(|r| r.n)
            .sum();
        assert!(
            on_plane >= 2 * u.flights,
            "{on_plane} crossings of the plane"
        );
        assert!(MODEL_ERROR_GRID.contains(&u.model_error_accel) || u.model_error_accel > 0.0);
        assert!(u.misfit <= u.misfit_without_model_error + 1e-12);
    }

    /// `--after-bounce-fractions` scores each flight's rising crossings after its bounce, from
    /// fits of the flight after it (rows after the bounce at [`RISING_REMAINING_MS`]), and fits
    /// their own scale: it puts about 90 % of them inside the 90 % ellipse, and each half is
    /// checked with the other's. A fraction outside (0, 1) is refused.
    #[test]
    fn the_scale_after_the_bounce_is_fitted_on_the_rise_after_it() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = simulated(&tmp.path().join("data"), 12);
        let model = load_model(&repo_model_dir()).unwrap();
        let recs: Vec<&Recording> = ds.recordings().collect();
        let grouping = halves(&ds);
        let settings = UncertaintySettings {
            coverage: 0.9,
            truth_noise_m: 0.001,
            plane_fractions: Vec::new(),
            model_error: false,
            after_bounce_fractions: vec![0.5, 0.75],
            time_spread: false,
        };
        let u = uncertainty_calibration(&model, &recs, Some(&grouping), &settings).unwrap();
        let after: Vec<&CoverageRow> = u.rows.iter().filter(|r| r.after_bounce).collect();
        assert_eq!(after.len(), 3 * REMAINING_MS.len());
        let rising: Vec<&&CoverageRow> = after.iter().filter(|r| r.rising).collect();
        assert_eq!(rising.len(), 2 * REMAINING_MS.len());
        assert!(
            rising
                .iter()
                .all(|r| RISING_REMAINING_MS.contains(&r.remaining_ms))
        );
        let n: usize = after.iter().map(|r| r.n).sum();
        assert_eq!(n, u.n_after_bounce);
        assert!(
            n >= u.flights,
            "{n} crossings after the bounce of {} flights",
            u.flights
        );
        let k = u.scale_after_bounce.expect("a scale after the bounce");
        assert!(k.is_finite() && k > 0.0, "{k}");
        // Calibrated again with that scale (and the one before the bounce) in the model: the same.
        let mut calibrated = model.clone();
        calibrated.physics.uncertainty_scale = u.scale;
        calibrated.physics.uncertainty_scale_after_bounce = Some(2.0 * k);
        let again = uncertainty_calibration(&calibrated, &recs, None, &settings).unwrap();
        assert_eq!(again.current_scale_after_bounce, 2.0 * k);
        assert_eq!(again.scale_after_bounce, Some(k));
        // Its ellipses are measured on the crossings after the bounce, and again the same.
        let table = &u.ellipses_after_bounce.as_ref().expect("a table").measured;
        assert!(table.windows(2).all(|w| w[1] > w[0]), "{table:?}");
        assert_eq!(
            &again
                .ellipses_after_bounce
                .as_ref()
                .expect("a table")
                .measured,
            table
        );
        let inside = after
            .iter()
            .map(|r| r.within_90_calibrated.unwrap_or(0.0) * r.n as f64)
            .sum::<f64>()
            / n as f64;
        assert!(
            (0.85..=0.95).contains(&inside),
            "{inside} inside the 90 % ellipse"
        );
        // The flights before the bounce are scored as without the flag.
        let without = uncertainty_calibration(
            &model,
            &recs,
            Some(&grouping),
            &UncertaintySettings {
                after_bounce_fractions: Vec::new(),
                time_spread: false,
                ..settings.clone()
            },
        )
        .unwrap();
        assert_eq!((without.scale, without.n), (u.scale, u.n));
        assert_eq!(u.held_out.len(), 2);
        assert!(u.held_out.iter().all(|g| g.scale_after_bounce.is_some()));
        assert_eq!(
            u.held_out.iter().map(|g| g.n_after_bounce).sum::<usize>(),
            n
        );
        let bad = UncertaintySettings {
            after_bounce_fractions: vec![0.0],
            time_spread: false,
            ..settings
        };
        assert!(uncertainty_calibration(&model, &recs, None, &bad).is_err());
    }

    /// The rise's crossing is where the recorded ball goes up through the height, between the
    /// frames around it, before its highest point.
    #[test]
    fn a_rising_truth_is_the_upward_crossing_before_the_top() {
        use balltraj_predictor::Point;
        // Up from z = 0 to a top of 1.25 m at t = 0.5 s, then down.
        let points: Vec<Point> = (0..=80)
            .map(|i| {
                let t = i as f64 * 0.01;
                Point::new(t, t, 0.0, 5.0 * t - 5.0 * t * t)
            })
            .collect();
        let truth = rising_truth(&points, 0.0, 0.5).expect("a crossing");
        assert!((truth.p_l.z - 0.625).abs() < 1e-12);
        assert!(points[truth.last_index].z < 0.625 && points[truth.last_index + 1].z >= 0.625);
        let t_exact = 0.5 - (0.25 - 0.625 / 5.0f64).sqrt();
        assert!((truth.p_l.t - t_exact).abs() < 1e-3, "{}", truth.p_l.t);
        assert!(truth.p_l.t < 0.5);
        assert!(rising_truth(&points, 0.0, 1.0).is_none());
        assert!(rising_truth(&points, 2.0, 0.5).is_none());
    }

    /// The plane's crossing is where the recorded ball comes down through it, between the frames
    /// around it; a fraction outside (0, 1) has none.
    #[test]
    fn a_plane_truth_is_the_downward_crossing_between_frames() {
        use balltraj_predictor::Point;
        // Up from z = 0 to an apex of 1.25 m at t = 0.5 s and down to z = 0 at t = 1.
        let points: Vec<Point> = (0..=100)
            .map(|i| {
                let t = i as f64 * 0.01;
                Point::new(t, t, 0.0, 5.0 * t - 5.0 * t * t)
            })
            .collect();
        let landing = BounceTruth {
            bounce_index: 100,
            last_index: 99,
            p_l: points[99],
        };
        let z_l = points[99].z;
        let truth = plane_truth(&points, &landing, 0.5).expect("a crossing");
        let h = z_l + 0.5 * (1.25 - z_l);
        assert!((truth.p_l.z - h).abs() < 1e-12);
        assert!(points[truth.last_index].z >= h && points[truth.last_index + 1].z < h);
        // On the parabola, to the chord's error.
        let t_exact = 0.5 + (0.25 - h / 5.0).sqrt();
        assert!((truth.p_l.t - t_exact).abs() < 1e-3, "{}", truth.p_l.t);
        assert!(plane_truth(&points, &landing, 0.0).is_none());
        assert!(plane_truth(&points, &landing, 1.0).is_none());
    }

    #[test]
    fn simulated_flights_give_positive_priors_physics_beats_the_parabola_far_ahead_and_write_round_trips()
     {
        let tmp = tempfile::tempdir().unwrap();
        let ds = simulated(&tmp.path().join("data"), 16);
        let model = load_model(&repo_model_dir()).unwrap();
        let recs: Vec<&Recording> = ds.recordings().collect();
        let grouping = halves(&ds);
        let cal = calibrate(&model, &recs, Some(&grouping), &[0.8, 1.0], None).unwrap();
        assert_eq!(cal.flights + cal.no_bounce, 16);
        assert!(cal.flights >= 12, "{} flights bounced", cal.flights);
        for t in [&cal.prior_horizontal_m, &cal.prior_vertical_m] {
            for row in t {
                for &v in row {
                    assert!(v.is_finite() && v > 0.0 && v < 1.0, "prior {v}");
                }
            }
        }
        // The simulator's flights follow drag and Magnus: the physics fit extrapolates them 400 ms
        // far better than a fitted parabola (rows: seed, seed_free, physics, parabola).
        let (physics, parabola) = (2, 3);
        assert_eq!(AUTO_METHODS[physics], Method::Physics);
        assert_eq!(AUTO_METHODS[parabola], Method::Parabola);
        let far = LOOKAHEADS - 1;
        assert!(
            cal.prior_horizontal_m[physics][far] < cal.prior_horizontal_m[parabola][far],
            "{:?}",
            cal.prior_horizontal_m
        );
        // Errors grow with the look-ahead for the parabola.
        assert!(cal.prior_horizontal_m[parabola][0] < cal.prior_horizontal_m[parabola][far]);
        assert_eq!(cal.groups.len(), 2);
        assert_eq!(cal.margins.len(), 3);
        let chosen = cal.physics_margin.unwrap();
        assert!(chosen == 0.8 || chosen == 1.0);
        let best = cal
            .margins
            .iter()
            .filter(|r| !r.stacked)
            .map(|r| (r.worse, r.worst_ratio))
            .min_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)))
            .unwrap();
        let picked = cal
            .margins
            .iter()
            .find(|r| !r.stacked && r.physics_margin == chosen)
            .unwrap();
        assert_eq!((picked.worse, picked.worst_ratio), best);
        // The stacking candidate was cross-validated too, and its weights (fitted on all flights)
        // are a blend per look-ahead.
        let stacked = cal.margins.iter().filter(|r| r.stacked).count();
        assert_eq!(stacked, 1);
        let weights = cal.stack_weights.expect("stacking weights with grouping");
        for axis in &weights {
            for k in 0..LOOKAHEADS {
                let sum: f64 = axis.iter().map(|row| row[k]).sum();
                assert!((sum - 1.0).abs() < 1e-9, "{weights:?}");
            }
        }

        // --write: a copy of the shipped model, rewritten, loads back with the calibrated [auto] and
        // everything outside [auto] unchanged.
        let mdir = tmp.path().join("model");
        std::fs::create_dir_all(&mdir).unwrap();
        for f in ["model.toml", "weights.safetensors"] {
            std::fs::copy(repo_model_dir().join(f), mdir.join(f)).unwrap();
        }
        let before = std::fs::read_to_string(mdir.join("model.toml")).unwrap();
        write_model(&mdir, &model, &cal, "balltraj calibrate-auto (test)").unwrap();
        let after = std::fs::read_to_string(mdir.join("model.toml")).unwrap();
        assert!(after.contains("# Written by `balltraj calibrate-auto (test)`"));
        let loaded = load_model(&mdir).unwrap();
        assert_eq!(loaded.auto.prior_horizontal_m, cal.prior_horizontal_m);
        assert_eq!(loaded.auto.prior_vertical_m, cal.prior_vertical_m);
        assert_eq!(loaded.auto.physics_margin, chosen);
        assert_eq!(loaded.auto.fixed_weights, chosen_stack(&cal));
        let mut rest = loaded.clone();
        rest.auto = model.auto;
        assert_eq!(rest, model);
        let outside = |t: &str| -> Vec<String> {
            let mut inside = false;
            t.lines()
                .filter(|l| {
                    if l.trim().starts_with('[') {
                        inside = l.trim() == "[auto]";
                    }
                    !inside
                })
                .map(str::to_string)
                .collect()
        };
        assert_eq!(outside(&before), outside(&after));
        // Writing the same calibration again changes nothing.
        write_model(&mdir, &loaded, &cal, "balltraj calibrate-auto (test)").unwrap();
        assert_eq!(
            std::fs::read_to_string(mdir.join("model.toml")).unwrap(),
            after
        );
    }

    /// A model of the ball's physics alone (no seed network) calibrates too: its seed row is the
    /// largest prior a file accepts (never chosen), the stacking gives seed no weight, and the
    /// written file, with no weights file beside it, loads back.
    #[test]
    fn a_model_without_the_seed_network_calibrates_without_a_seed_row() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = simulated(&tmp.path().join("data"), 12);
        let mut ball = balltraj_predictor::physics_model::BallPhysics::from_catalogue(
            &balltraj_predictor::physics::balls::TABLE_TENNIS,
        );
        ball.version = "1".into();
        let model = balltraj_predictor::physics_model::physics_model(&ball).unwrap();
        let recs: Vec<&Recording> = ds.recordings().collect();
        let grouping = halves(&ds);
        let cal = calibrate(&model, &recs, Some(&grouping), &[0.8, 1.0], None).unwrap();
        let seed = 0;
        assert_eq!(AUTO_METHODS[seed], Method::SeedMlp);
        for t in [&cal.prior_horizontal_m, &cal.prior_vertical_m] {
            assert_eq!(t[seed], [UNAVAILABLE_PRIOR_M; LOOKAHEADS]);
            for row in &t[1..] {
                for &v in row {
                    assert!(v.is_finite() && v > 0.0 && v < 1.0, "prior {v}");
                }
            }
        }
        let weights = cal.stack_weights.expect("stacking weights with grouping");
        for axis in &weights {
            assert_eq!(axis[seed], [0.0; LOOKAHEADS], "{weights:?}");
        }
        assert!(report_text(&cal).contains("the model cannot run it"));
        let mdir = tmp.path().join("model");
        std::fs::create_dir_all(&mdir).unwrap();
        let (toml, _) = model.to_parts().unwrap();
        std::fs::write(mdir.join("model.toml"), toml).unwrap();
        write_model(&mdir, &model, &cal, "balltraj calibrate-auto (test)").unwrap();
        let loaded = load_model(&mdir).unwrap();
        assert!(loaded.net.is_none());
        assert_eq!(loaded.auto.prior_horizontal_m, cal.prior_horizontal_m);
    }

    #[test]
    fn cross_fitted_seed_models_score_the_seed_rows_and_each_group_must_have_one() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = simulated(&tmp.path().join("data"), 12);
        let model = load_model(&repo_model_dir()).unwrap();
        let recs: Vec<&Recording> = ds.recordings().collect();
        let grouping = halves(&ds);
        let plain = calibrate(&model, &recs, Some(&grouping), &[1.0], None).unwrap();
        // The model's own MLP for both groups: the same calibration.
        let same: BTreeMap<String, SeedModel> =
            ["0", "1"].map(|g| (g.to_string(), model.clone())).into();
        let crossed = calibrate(&model, &recs, Some(&grouping), &[1.0], Some(&same)).unwrap();
        assert_eq!(crossed, plain);
        // Another MLP for group 1 (its output layer's biases moved): the seed rows change, the
        // other methods' rows do not.
        let mut other = model.clone();
        if let Some(b) = other.net.as_mut().and_then(|n| n.mlp.biases.last_mut()) {
            for v in b.iter_mut() {
                *v += 0.5;
            }
        }
        let mixed: BTreeMap<String, SeedModel> =
            [("0".to_string(), model.clone()), ("1".to_string(), other)].into();
        let crossed = calibrate(&model, &recs, Some(&grouping), &[1.0], Some(&mixed)).unwrap();
        assert_ne!(crossed.prior_horizontal_m[0], plain.prior_horizontal_m[0]);
        for m in 1..METHODS {
            assert_eq!(crossed.prior_horizontal_m[m], plain.prior_horizontal_m[m]);
            assert_eq!(crossed.prior_vertical_m[m], plain.prior_vertical_m[m]);
        }
        // A group without a model, or cross-fitting without groups: errors.
        let partial: BTreeMap<String, SeedModel> = [("0".to_string(), model.clone())].into();
        let e = calibrate(&model, &recs, Some(&grouping), &[1.0], Some(&partial)).unwrap_err();
        assert!(e.to_string().contains("group `1`"), "{e}");
        let e = calibrate(&model, &recs, None, &[1.0], Some(&same)).unwrap_err();
        assert!(e.to_string().contains("need groups"), "{e}");
    }

    #[test]
    fn one_group_or_a_bad_margin_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = simulated(tmp.path(), 3);
        let model = load_model(&repo_model_dir()).unwrap();
        let recs: Vec<&Recording> = ds.recordings().collect();
        let one = Grouping::Table(
            ds.recordings()
                .map(|r| {
                    (
                        r.name.strip_suffix(".csv").unwrap().to_string(),
                        "a".to_string(),
                    )
                })
                .collect(),
        );
        let e = calibrate(&model, &recs, Some(&one), &[1.0], None).unwrap_err();
        assert!(e.to_string().contains("at least two groups"), "{e}");
        let e = calibrate(&model, &recs, None, &[1.5], None).unwrap_err();
        assert!(e.to_string().contains("(0, 1]"), "{e}");
        let e = calibrate(&model, &[], None, &[1.0], None).unwrap_err();
        assert!(
            e.to_string().contains("no recording has a first bounce"),
            "{e}"
        );
    }

    #[test]
    fn the_stacking_grid_covers_the_simplex_and_the_linearised_landing_is_exact_for_a_straight_descent()
     {
        let grid = simplex(STACK_STEPS);
        // Compositions of 10 into 4 parts: C(13, 3).
        assert_eq!(grid.len(), 286);
        for w in &grid {
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12, "{w:?}");
            assert!(w.iter().all(|v| (0.0..=1.0).contains(v)));
        }
        assert!(grid.contains(&[0.0, 0.0, 1.0, 0.0]));
        // A prediction 0.1 m too high at t_l, falling at 2 m/s and moving at 3 m/s along x, lands
        // 0.05 s later: 0.15 m further along x; its 3D error at t_l is the 0.1 m.
        let o = [1.0, 2.0, 0.5];
        let (land, at) = blend_errors([1.0, 2.0, 3.0, 0.0], [0.6, -2.0], o);
        assert!((land - 0.15).abs() < 1e-12, "{land}");
        assert!((at - 0.1).abs() < 1e-12, "{at}");
        // Not falling: the landing moves by the cap.
        let (land, _) = blend_errors([1.0, 2.0, 0.0, 1.0], [0.6, 0.0], o);
        assert!((land - 0.2).abs() < 1e-12, "{land}");
    }

    #[test]
    fn the_physics_grid_prefers_the_simulators_own_drag_and_checks_each_group_on_the_others_choice()
    {
        let tmp = tempfile::tempdir().unwrap();
        let ds = simulated(&tmp.path().join("data"), 12);
        let model = load_model(&repo_model_dir()).unwrap();
        let recs: Vec<&Recording> = ds.recordings().collect();
        let grouping = halves(&ds);
        // The simulator flies table-tennis balls with the catalogue's drag; four times it is far off.
        let k = balltraj_predictor::physics::balls::TABLE_TENNIS
            .aero()
            .drag_k;
        let grid = vec![
            ("drag_k".to_string(), vec![4.0 * k, k]),
            (
                "drag_prior_std".to_string(),
                vec![model.physics.drag_prior_std],
            ),
        ];
        let g = physics_grid(&model, &recs, &grouping, &grid).unwrap();
        assert_eq!(g.settings.len(), 2);
        assert_eq!(g.groups.len(), 2);
        assert_eq!(g.held_out.len(), 2);
        assert_eq!(g.settings[g.chosen].values[0], ("drag_k".to_string(), k));
        assert!(
            g.settings[0].objective > g.settings[1].objective,
            "{:?}",
            g.settings
        );
        for (_, chosen, objective) in &g.held_out {
            assert!(*chosen < 2 && objective.is_finite());
        }
        assert!(physics_grid_text(&g).contains("chosen on all flights: drag_k="));
        // A setting equal to the model's own constants scores 0.
        let own = vec![("drag_k".to_string(), vec![model.drag_k])];
        let g = physics_grid(&model, &recs, &grouping, &own).unwrap();
        assert_eq!(g.settings[0].objective, 0.0);
        // An unknown key, an invalid value, an empty grid: errors, not panics.
        let bad = vec![("spin".to_string(), vec![1.0])];
        let e = physics_grid(&model, &recs, &grouping, &bad).unwrap_err();
        assert!(e.to_string().contains("not one of"), "{e}");
        let bad = vec![("drag_k".to_string(), vec![-1.0])];
        assert!(physics_grid(&model, &recs, &grouping, &bad).is_err());
        assert!(physics_grid(&model, &recs, &grouping, &[]).is_err());
        // The launch frames: a whole count, a weight in (0, 1]; the model's own pair scores 0.
        let launch = vec![
            (
                "launch_frames".to_string(),
                vec![0.0, model.physics.launch_frames as f64],
            ),
            (
                "launch_frame_weight".to_string(),
                vec![model.physics.launch_frame_weight],
            ),
        ];
        let g = physics_grid(&model, &recs, &grouping, &launch).unwrap();
        assert_eq!(g.settings.len(), 2);
        assert_eq!(g.settings[1].objective, 0.0);
        assert!(g.settings[0].objective.is_finite());
        for bad in [
            vec![("launch_frames".to_string(), vec![2.5])],
            vec![("launch_frame_weight".to_string(), vec![0.0])],
            vec![("launch_frame_weight".to_string(), vec![1.5])],
        ] {
            let e = physics_grid(&model, &recs, &grouping, &bad).unwrap_err();
            assert!(e.to_string().contains("launch_frame"), "{bad:?}: {e}");
        }
    }

    #[test]
    fn row_names_follow_auto_methods() {
        assert_eq!(
            AUTO_METHODS,
            [
                Method::SeedMlp,
                Method::SeedFit,
                Method::Physics,
                Method::Parabola
            ]
        );
        assert_eq!(ROW_NAMES, ["seed", "seed_free", "physics", "parabola"]);
    }

    #[test]
    fn groups_from_a_prefix_or_a_folds_file() {
        let p = Grouping::Prefix("session".to_string());
        assert_eq!(p.group_of("session3_b10.csv").unwrap(), "session3");
        assert_eq!(p.group_of("session12.csv").unwrap(), "session12");
        assert!(p.group_of("shot_0001.csv").is_err());
        assert!(p.group_of("session_b1.csv").is_err());
        let tmp = tempfile::tempdir().unwrap();
        let f = tmp.path().join("shot_index.csv");
        std::fs::write(
            &f,
            "shot_id,n_frames,used_in_evaluation,cv_fold\nshot_0000,95,True,3\nshot_0001,87,True,1\n",
        )
        .unwrap();
        let g = Grouping::from_csv(&f, "cv_fold").unwrap();
        assert_eq!(g.group_of("shot_0001.csv").unwrap(), "1");
        assert_eq!(g.group_of("shot_0000.csv").unwrap(), "3");
        let e = g.group_of("shot_0002.csv").unwrap_err();
        assert!(e.to_string().contains("not in the folds file"), "{e}");
        assert!(Grouping::from_csv(&f, "fold").is_err());
    }

    #[test]
    fn the_auto_table_is_replaced_in_place_or_appended() {
        let text = "[a]\nx = 1\n\n[auto]\n# old\nphysics_margin = 0.5\n\n# about b\n[b]\ny = 2\n";
        let out = replace_auto_table(text, "[auto]\nphysics_margin = 0.9\n");
        assert_eq!(
            out,
            "[a]\nx = 1\n\n[auto]\nphysics_margin = 0.9\n\n# about b\n[b]\ny = 2\n"
        );
        let out = replace_auto_table("[a]\nx = 1\n", "[auto]\nsharpness = 1.0\n");
        assert_eq!(out, "[a]\nx = 1\n\n[auto]\nsharpness = 1.0\n");
        let out = replace_auto_table(
            "[a]\n[auto]\nsharpness = 2.0\n",
            "[auto]\nsharpness = 1.0\n",
        );
        assert_eq!(out, "[a]\n[auto]\nsharpness = 1.0\n");
    }
}
