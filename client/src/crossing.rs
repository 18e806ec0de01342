//! `balltraj crossing`: the published table-tennis comparison of tt-aarinkhadpe, scored in process
//! (no server: `balltraj_predictor::predict` and `bounce_predict` are called directly, so a full
//! 5-fold run takes about a minute, most of it the kernel corrections' inner CV). From each test
//! shot's first `frames` frames a method predicts the pre-bounce flight; its landing on the table
//! plane is bounced and flown on to the rising crossing of `strike_z`; the score is the 3D distance
//! between that predicted crossing point and the recording's position at the published
//! `crossing_t_s` (the observed crossing). Everything data-driven (the table plane, restitution and
//! friction, the seed constants c_y2/c_z3) is fitted on the four training folds of `shot_index.csv`
//! only.
//! Reads the data set's own files at run time (`shot_index.csv`, `crossing_errors.csv`,
//! `recordings/*.csv`); nothing of it is copied into the repository.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use balltraj_predictor::bounce_predict::{
    self, BounceModel, Contact, KernelRidge, ObservedBounce, Ridge, SpinFit, SpinPrior, SpinState,
    TablePlane, ballistic_landing, fit_bounce_surface, fit_bounce_to_crossings, fit_flight_aero,
    fit_plane, fit_spin_flight, landing_on_plane, observe_bounce, position_at,
    predict_strike_crossing,
};
use balltraj_predictor::model::{BallConstants, SeedModel};
use balltraj_predictor::physics::balls;
use balltraj_predictor::seed::{flight_rss_y, flight_rss_z};
use balltraj_predictor::{Method, Point, PredictOptions, Prediction, WarmStart, predict};
use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::Serialize;

use crate::accuracy::percentile;
use crate::recording::{self, Units};

/// Why the comparison could not run.
#[derive(Debug, thiserror::Error)]
pub enum CrossingError {
    #[error("{file}: {reason}")]
    Io { file: String, reason: String },
    #[error("{file}:{line}: {reason}")]
    Parse {
        file: String,
        line: usize,
        reason: String,
    },
    #[error("{0}")]
    Data(String),
}

/// One row of `shot_index.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct ShotIndex {
    pub shot_id: String,
    pub used: bool,
    /// `None` for a shot not used in the evaluation.
    pub fold: Option<usize>,
}

/// One shot's published scoring: the crossing time (when its status is `ok`) and each published
/// predictor's error, millimetres.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PublishedShot {
    pub crossing_t: Option<f64>,
    pub errors_mm: BTreeMap<String, f64>,
}

fn read(path: &Path) -> Result<String, CrossingError> {
    std::fs::read_to_string(path).map_err(|e| CrossingError::Io {
        file: path.display().to_string(),
        reason: e.to_string(),
    })
}

/// Splits a CSV text into header-named rows; `file` names errors. No quoting (these files have none).
fn csv_rows<'a>(
    file: &str,
    text: &'a str,
    columns: &[&str],
) -> Result<Vec<(usize, Vec<&'a str>)>, CrossingError> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        return Err(CrossingError::Parse {
            file: file.into(),
            line: 1,
            reason: "empty file".into(),
        });
    };
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let idx: Vec<usize> = columns
        .iter()
        .map(|c| {
            names
                .iter()
                .position(|n| n == c)
                .ok_or_else(|| CrossingError::Parse {
                    file: file.into(),
                    line: 1,
                    reason: format!("missing column `{c}` (header: {header})"),
                })
        })
        .collect::<Result<_, _>>()?;
    lines
        .map(|(i, l)| {
            let cells: Vec<&str> = l.split(',').map(str::trim).collect();
            idx.iter()
                .map(|&k| cells.get(k).copied())
                .collect::<Option<Vec<_>>>()
                .map(|row| (i + 1, row))
                .ok_or_else(|| CrossingError::Parse {
                    file: file.into(),
                    line: i + 1,
                    reason: format!("expected {} cells", names.len()),
                })
        })
        .collect()
}

fn number(file: &str, line: usize, what: &str, s: &str) -> Result<f64, CrossingError> {
    s.parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .ok_or_else(|| CrossingError::Parse {
            file: file.into(),
            line,
            reason: format!("{what} `{s}` is not a finite number"),
        })
}

/// The cross-validation folds a model's provenance says were held out of its training, from a
/// `trained_on` text such as "..., cv folds 0-3; fold 4 held out" (`None` when it says none).
pub fn held_out_folds(trained_on: &str) -> Option<Vec<usize>> {
    let at = trained_on.find(" held out")?;
    let before = &trained_on[..at];
    let start = before.rfind("fold")?;
    let folds: Vec<usize> = before[start + 4..]
        .split(|c: char| c == ',' || c == 's' || c.is_whitespace())
        .filter_map(|w| w.trim().parse().ok())
        .collect();
    (!folds.is_empty()).then_some(folds)
}

/// Parses `shot_index.csv` (`shot_id,n_frames,used_in_evaluation,cv_fold`).
pub fn parse_shot_index(file: &str, text: &str) -> Result<Vec<ShotIndex>, CrossingError> {
    csv_rows(file, text, &["shot_id", "used_in_evaluation", "cv_fold"])?
        .into_iter()
        .map(|(line, r)| {
            let used = r[1].eq_ignore_ascii_case("true");
            // A shot left out of the evaluation has no fold.
            let fold = match r[2].parse::<usize>() {
                Ok(f) => Some(f),
                Err(_) if !used && r[2].is_empty() => None,
                Err(_) => {
                    return Err(CrossingError::Parse {
                        file: file.into(),
                        line,
                        reason: format!("cv_fold `{}` is not a fold number", r[2]),
                    });
                }
            };
            Ok(ShotIndex {
                shot_id: r[0].to_string(),
                used,
                fold,
            })
        })
        .collect()
}

/// Parses `crossing_errors.csv` (`shot_id,cv_fold,predictor,status,crossing_t_s,error_mm`): per shot,
/// the crossing time of its `ok` rows and each predictor's error.
pub fn parse_crossing_errors(
    file: &str,
    text: &str,
) -> Result<BTreeMap<String, PublishedShot>, CrossingError> {
    let mut out: BTreeMap<String, PublishedShot> = BTreeMap::new();
    for (line, r) in csv_rows(
        file,
        text,
        &["shot_id", "predictor", "status", "crossing_t_s", "error_mm"],
    )? {
        let shot = out.entry(r[0].to_string()).or_default();
        if r[2] != "ok" {
            continue;
        }
        shot.crossing_t = Some(number(file, line, "crossing_t_s", r[3])?);
        shot.errors_mm
            .insert(r[1].to_string(), number(file, line, "error_mm", r[4])?);
    }
    Ok(out)
}

/// What the comparison runs.
#[derive(Debug, Clone)]
pub struct CrossingOptions {
    /// Observation window: the first this many frames of each shot.
    pub frames: usize,
    /// Strike height (world z, metres) whose rising crossing after the bounce is scored.
    pub strike_z: f64,
    /// A trained table-tennis model for SeedMlp, when one exists (`None`: physics and seed-fit only).
    pub mlp_model: Option<SeedModel>,
    /// The folds the model did not see in training: seed-mlp is scored on these only (`None`: all).
    pub mlp_test_folds: Option<Vec<usize>>,
    /// Fit restitution and friction on the training folds (else the catalogue's constants).
    pub fit_bounce: bool,
    /// Frames fitted on each side of an observed bounce (training folds).
    pub bounce_window: usize,
    /// Degree of those fits: 2 (constant acceleration over the window) or 3.
    pub bounce_degree: usize,
    /// Score a rebound that peaks below `strike_z` at its apex (else it is a miss).
    pub apex_fallback: bool,
    /// What ballistic-fit's aerodynamics are fitted to on the training folds.
    pub aero_objective: AeroObjective,
    /// What each method's restitution and friction are fitted to on the training folds.
    pub bounce_objective: BounceObjective,
    /// Also run the earlier chains (physics, seed-fit, ballistic-fit, seed-mlp, the diagnostic);
    /// false: the spin chain's rows only (faster).
    pub legacy: bool,
}

/// The training objective of the bounce constants a method is scored with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BounceObjective {
    /// The observed rebound velocities (one physical fit shared by every method).
    Rebound,
    /// Per method: the crossing error from its own predicted contacts (absorbs its contact bias).
    Crossing,
}

/// The training objective of ballistic-fit's pre-bounce aerodynamics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AeroObjective {
    /// Mean distance of the predicted contact from the observed bounce.
    Landing,
    /// Mean error of the whole chain at the strike-height crossing (the scored quantity).
    Crossing,
}

impl Default for CrossingOptions {
    fn default() -> Self {
        Self {
            frames: 20,
            strike_z: 0.25,
            mlp_model: None,
            mlp_test_folds: None,
            fit_bounce: true,
            // Measured on tt-aarinkhadpe: quadratics over 10 frames (80 ms) give rebound velocities
            // with about a third of the scatter of cubics over 8 (whose derivative at the window's end
            // amplifies the camera noise).
            bounce_window: 10,
            bounce_degree: 2,
            apex_fallback: true,
            aero_objective: AeroObjective::Crossing,
            bounce_objective: BounceObjective::Crossing,
            legacy: true,
        }
    }
}

/// What was fitted on one fold's training shots.
#[derive(Debug, Clone, Serialize)]
pub struct FoldFit {
    pub fold: usize,
    pub train_shots: usize,
    pub train_bounces: usize,
    /// Table plane of the ball's centre at contact: z = a + b x + c y (metres).
    pub plane: [f64; 3],
    pub restitution: f64,
    pub friction: f64,
    /// RMS rebound-velocity error of the bounce model on the training bounces, m/s.
    pub bounce_rms_m_per_s: f64,
    pub c_y2: f64,
    pub c_z3: f64,
    /// Pre-bounce drag (1/m), vertical extra acceleration (m/s^2) and own-acceleration weight of
    /// ballistic-fit.
    pub flight_drag_k: f64,
    pub flight_extra_az: f64,
    pub flight_observed_weight: f64,
    /// Per method: [restitution, friction] fitted to its own contacts' crossing error (when the
    /// bounce objective is `Crossing`).
    pub chain_bounce: BTreeMap<String, [f64; 2]>,
    pub test_shots: usize,
    /// What the spin chain fitted on this fold's training shots.
    pub spin: SpinFoldFit,
    /// Median error (mm) on this fold's test shots, per method and per published predictor.
    pub median_mm: BTreeMap<String, Option<f64>>,
}

/// One method's score over the scored shots.
#[derive(Debug, Clone, Serialize)]
pub struct MethodScore {
    pub method: String,
    /// Shots with a published crossing that this method predicted a crossing for.
    pub scored: usize,
    /// Shots with a published crossing that it did not (no landing, no rising crossing, an error).
    pub missed: usize,
    pub median_mm: Option<f64>,
    pub p90_mm: Option<f64>,
    pub mean_mm: Option<f64>,
    /// Scored shots whose predicted rebound peaked below the strike height (scored at its apex).
    pub at_apex: usize,
    /// Median distance of the predicted contact with the table from the observed one, millimetres.
    pub median_landing_error_mm: Option<f64>,
    /// Median |predicted - observed| crossing time, milliseconds.
    pub median_time_error_ms: Option<f64>,
    /// Median over the shots both scored of (this error - Hybrid-GP's published error), millimetres.
    pub median_minus_hybrid_gp_mm: Option<f64>,
    /// False for a diagnostic row that looks at frames past the observation window.
    pub predictor: bool,
}

/// A published predictor's median, recomputed from `crossing_errors.csv`.
#[derive(Debug, Clone, Serialize)]
pub struct PublishedScore {
    pub predictor: String,
    pub scored: usize,
    pub median_mm: Option<f64>,
    pub p90_mm: Option<f64>,
}

/// The whole comparison.
#[derive(Debug, Clone, Serialize)]
pub struct CrossingReport {
    pub data: PathBuf,
    pub shots_evaluated: usize,
    pub shots_with_crossing: usize,
    pub frames: usize,
    pub strike_z: f64,
    pub folds: Vec<FoldFit>,
    pub methods: Vec<MethodScore>,
    pub published: Vec<PublishedScore>,
    /// Every evaluated shot's error per method (millimetres; `None`: not scored).
    pub shots: Vec<ShotScore>,
    pub wall_s: f64,
}

/// One shot's errors.
#[derive(Debug, Clone, Serialize)]
pub struct ShotScore {
    pub shot_id: String,
    pub fold: usize,
    pub errors_mm: BTreeMap<String, Option<f64>>,
}

/// The pre-bounce part of a recording (frames before its observed first bounce), for calibration.
fn pre_bounce<'a>(points: &'a [Point], bounce: Option<&ObservedBounce>) -> &'a [Point] {
    match bounce {
        Some(b) => &points[..b.lowest.min(points.len())],
        None => points,
    }
}

/// Pooled c_y2, c_z3 of seed Secs. 3.3-3.4 over `flights`: the minimum of a log grid (flights whose
/// fit fails at some grid value left out), then `calibrate_ball_constants`' golden-section search
/// inside the grid bracket; the grid minimum when that search fails.
fn calibrate(flights: &[&[Point]]) -> BallConstants {
    let grid: Vec<f64> = (0..24)
        .map(|i| -(0.05f64.ln() + (200.0f64.ln() - 0.05f64.ln()) * i as f64 / 23.0).exp())
        .collect();
    let kept: Vec<&[Point]> = flights
        .iter()
        .copied()
        .filter(|f| {
            grid.iter().all(|&c| {
                flight_rss_y(f, c).is_ok_and(f64::is_finite)
                    && flight_rss_z(f, c).is_ok_and(f64::is_finite)
            })
        })
        .collect();
    // (bracket low, bracket high, grid minimum) of one pooled residual.
    let best = |rss: &dyn Fn(&[Point], f64) -> f64| -> (f64, f64, f64) {
        let sums: Vec<f64> = grid
            .iter()
            .map(|&c| kept.iter().map(|f| rss(f, c)).sum())
            .collect();
        let k = sums
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .map_or(0, |(i, _)| i);
        (
            grid[(k + 1).min(grid.len() - 1)],
            grid[k.saturating_sub(1)],
            grid[k],
        )
    };
    let ry = best(&|f, c| flight_rss_y(f, c).unwrap_or(0.0));
    let rz = best(&|f, c| flight_rss_z(f, c).unwrap_or(0.0));
    balltraj_predictor::seed::calibrate_ball_constants(&kept, (ry.0, ry.1), (rz.0, rz.1)).unwrap_or(
        BallConstants {
            c_y2: ry.2,
            c_z3: rz.2,
        },
    )
}

/// Where a method's pre-bounce flight comes from.
enum Pre {
    /// `balltraj_predictor::predict` with this method.
    Predictor(Method),
    /// `bounce_predict::ballistic_landing` with aerodynamics fitted on the training folds.
    Ballistic,
    /// The shot's observed contact (a diagnostic of the bounce model alone).
    ObservedContact,
    /// The spin chain (`spin_fold`), at one of its stages.
    Spin(SpinStage),
}

/// Stages of the spin chain, each a row of the report.
#[derive(Clone, Copy)]
enum SpinStage {
    /// Drag + Magnus fitted freely to the frames, linear bounce map.
    Free,
    /// The MAP fit under the training flights' spin prior, linear bounce map.
    Prior,
    /// The MAP chain with the ridge correction of its crossing.
    Ridge,
    /// The MAP fit under a conditional prior: spin and drag predicted from the observed frames by
    /// ridge regression on the training flights, residual covariance as the prior's; linear bounce.
    Conditional,
    /// The conditional-prior chain with the ridge correction of its crossing.
    ConditionalRidge,
    /// Diagnostic: spin and drag of the shot's whole pre-bounce flight (frames past the window),
    /// with the ridge correction.
    TrueSpin,
    /// The MAP chain with the kernel (RBF + linear, GP posterior mean) correction of its crossing.
    PriorKernel,
    /// The conditional-prior chain with the kernel correction.
    ConditionalKernel,
    /// A weighted mean of the prior and conditional chains' ridge-corrected crossings, the weight
    /// chosen on the training folds' out-of-fold crossings.
    Blend,
    /// The same blend of the kernel-corrected crossings.
    BlendKernel,
    /// Per fold, the one of the six corrected chains above (prior/cond x ridge/kernel, two blends)
    /// with the lowest inner-CV median crossing error on the training folds.
    Selected,
}

struct Shot {
    id: String,
    fold: usize,
    points: Vec<Point>,
    crossing_t: Option<f64>,
    published: BTreeMap<String, f64>,
    bounce: Option<ObservedBounce>,
    spin: SpinShot,
}

#[derive(Clone, Copy)]
struct Outcome {
    error_m: f64,
    /// Predicted contact vs the observed one (when the shot's bounce was observed).
    landing_error_m: Option<f64>,
    /// False: scored at the rebound's apex (it peaked below the strike height).
    reached: bool,
    time_error_s: f64,
    hybrid_mm: Option<f64>,
}

/// A pre-bounce method's predicted contact with the table for one shot, from its first frames.
fn predicted_contact(
    shot: &Shot,
    method: Method,
    model: &SeedModel,
    plane: &TablePlane,
    opts: &CrossingOptions,
) -> Option<Contact> {
    let obs = &shot.points[..opts.frames.min(shot.points.len())];
    let lowest = (shot
        .points
        .iter()
        .map(|p| p.z)
        .fold(f64::INFINITY, f64::min))
    .min(plane.a);
    let popts = PredictOptions {
        method,
        // Below every point of the tilted plane over the table, so the samples cross it.
        landing_z: lowest - 0.3,
        step: 0.002,
        horizon: 1.5,
        ..PredictOptions::default()
    };
    let mut out = Prediction::default();
    predict(model, obs, &popts, &mut WarmStart::default(), &mut out).ok()?;
    landing_on_plane(&out.samples, plane)
}

fn finish(
    shot: &Shot,
    crossing_t: f64,
    contact: &Contact,
    plane: &TablePlane,
    bounce: &BounceModel,
    opts: &CrossingOptions,
) -> Option<Outcome> {
    let cross =
        predict_strike_crossing(contact, plane, bounce, opts.strike_z, 0.001, 1.5).ok()??;
    if !cross.reached && !opts.apex_fallback {
        return None;
    }
    let observed = position_at(&shot.points, crossing_t)?;
    Some(Outcome {
        error_m: (cross.pos - observed).norm(),
        landing_error_m: shot.bounce.map(|b| (b.pos - contact.pos).norm()),
        reached: cross.reached,
        time_error_s: (cross.t - crossing_t).abs(),
        hybrid_mm: shot.published.get("Hybrid-GP").copied(),
    })
}

/// The evaluated shots of the data set: recordings, folds, published crossings, observed first
/// bounces and the spin chain's per-shot fits.
fn load_shots(dir: &Path, opts: &CrossingOptions) -> Result<Vec<Shot>, CrossingError> {
    let index_file = dir.join("shot_index.csv");
    let index = parse_shot_index(&index_file.display().to_string(), &read(&index_file)?)?;
    let errors_file = dir.join("crossing_errors.csv");
    let published =
        parse_crossing_errors(&errors_file.display().to_string(), &read(&errors_file)?)?;
    let mut shots = Vec::new();
    for (s, fold) in index
        .iter()
        .filter(|s| s.used)
        .filter_map(|s| Some((s, s.fold?)))
    {
        let path = dir.join("recordings").join(format!("{}.csv", s.shot_id));
        let rec = recording::load_recording(&path, Units::default(), 0.0).map_err(|e| {
            CrossingError::Io {
                file: path.display().to_string(),
                reason: e.to_string(),
            }
        })?;
        let p = published.get(&s.shot_id).cloned().unwrap_or_default();
        let bounce = observe_bounce(
            &rec.points,
            opts.frames,
            opts.bounce_window,
            opts.bounce_degree,
        );
        let spin = spin_shot(&rec.points, opts.frames, bounce.as_ref(), p.crossing_t);
        shots.push(Shot {
            spin,
            id: s.shot_id.clone(),
            fold,
            points: rec.points,
            crossing_t: p.crossing_t,
            published: p.errors_mm,
            bounce,
        });
    }
    Ok(shots)
}

/// Runs the 5-fold comparison on the data set in `dir`.
pub fn run(dir: &Path, opts: &CrossingOptions) -> Result<CrossingReport, CrossingError> {
    let started = std::time::Instant::now();
    if opts.frames < balltraj_predictor::seed::MIN_POINTS {
        return Err(CrossingError::Data(format!(
            "--frames {} is below the predictor's minimum of {}",
            opts.frames,
            balltraj_predictor::seed::MIN_POINTS
        )));
    }
    let index_file = dir.join("shot_index.csv");
    let shots = load_shots(dir, opts)?;
    if shots.is_empty() {
        return Err(CrossingError::Data(format!(
            "{}: no evaluated shots",
            index_file.display()
        )));
    }
    let folds: Vec<usize> = {
        let mut f: Vec<usize> = shots.iter().map(|s| s.fold).collect();
        f.sort_unstable();
        f.dedup();
        f
    };
    let mut methods: Vec<(&str, Pre)> = Vec::new();
    if opts.legacy {
        methods.extend([
            ("physics+bounce", Pre::Predictor(Method::Physics)),
            ("seed-fit+bounce", Pre::Predictor(Method::SeedFit)),
            ("ballistic-fit+bounce", Pre::Ballistic),
        ]);
        if opts.mlp_model.is_some() {
            methods.push(("seed-mlp+bounce", Pre::Predictor(Method::SeedMlp)));
        }
        // Diagnostic: the bounce model alone, from the observed contact (uses frames past the window).
        methods.push(("observed-contact+bounce (diagnostic)", Pre::ObservedContact));
    }
    methods.extend([
        ("spin-free+linear-bounce", Pre::Spin(SpinStage::Free)),
        ("spin-prior+linear-bounce", Pre::Spin(SpinStage::Prior)),
        (
            "spin-prior+linear-bounce+ridge",
            Pre::Spin(SpinStage::Ridge),
        ),
        (
            "spin-cond-prior+linear-bounce",
            Pre::Spin(SpinStage::Conditional),
        ),
        (
            "spin-cond-prior+linear-bounce+ridge",
            Pre::Spin(SpinStage::ConditionalRidge),
        ),
        (
            "spin-prior+linear-bounce+kernel",
            Pre::Spin(SpinStage::PriorKernel),
        ),
        (
            "spin-cond-prior+linear-bounce+kernel",
            Pre::Spin(SpinStage::ConditionalKernel),
        ),
        (
            "blend(spin-prior, spin-cond-prior)+ridge",
            Pre::Spin(SpinStage::Blend),
        ),
        (
            "blend(spin-prior, spin-cond-prior)+kernel",
            Pre::Spin(SpinStage::BlendKernel),
        ),
        (
            "spin chain selected by inner CV",
            Pre::Spin(SpinStage::Selected),
        ),
        (
            "true-spin+linear-bounce+ridge (diagnostic)",
            Pre::Spin(SpinStage::TrueSpin),
        ),
    ]);
    let mut outcomes: Vec<Vec<Option<Outcome>>> = methods.iter().map(|_| Vec::new()).collect();
    let mut per_shot: Vec<ShotScore> = Vec::new();
    let mut fits = Vec::new();
    let catalogue = BounceModel::from_spec(&balls::TABLE_TENNIS);
    for &fold in &folds {
        let train: Vec<&Shot> = shots.iter().filter(|s| s.fold != fold).collect();
        let test: Vec<&Shot> = shots.iter().filter(|s| s.fold == fold).collect();
        let bounces: Vec<ObservedBounce> = train.iter().filter_map(|s| s.bounce).collect();
        let contacts: Vec<Vector3<f64>> = bounces.iter().map(|b| b.pos).collect();
        let plane = fit_plane(&contacts).map_err(|e| {
            CrossingError::Data(format!(
                "fold {fold}: table plane from the training bounces: {e}"
            ))
        })?;
        let bounce_model = if opts.fit_bounce {
            fit_bounce_surface(&bounces, &plane, &catalogue)
                .map_err(|e| CrossingError::Data(format!("fold {fold}: bounce fit: {e}")))?
        } else {
            catalogue
        };
        let flights: Vec<&[Point]> = train
            .iter()
            .map(|s| pre_bounce(&s.points, s.bounce.as_ref()))
            .filter(|f| f.len() >= 8)
            .collect();
        let constants = calibrate(&flights);
        // Physics and seed-fit use no MLP: a constant one fills the slot; their constants are the
        // training folds'. A trained model (seed-mlp) keeps its own constants: its MLP was fitted with
        // them.
        let mut model = SeedModel::with_constant_targets("table_tennis", constants, [0.0; 3]);
        model.drag_k = catalogue.aero.drag_k;
        let aero_shots: Vec<(&Shot, ObservedBounce)> =
            train.iter().filter_map(|s| Some((*s, s.bounce?))).collect();
        let observed: Vec<&[Point]> = aero_shots
            .iter()
            .map(|(s, _)| &s.points[..opts.frames.min(s.points.len())])
            .collect();
        let spin = spin_fold(&train, &test, &plane, opts)
            .map_err(|e| CrossingError::Data(format!("fold {fold}: spin chain: {e}")))?;
        let mut spin_outcomes = spin.stages;
        let (flight_aero, _) = if !opts.legacy {
            (
                bounce_predict::FlightAero {
                    drag_k: 0.0,
                    extra_acc: Vector3::zeros(),
                    observed_weight: 0.0,
                },
                0.0,
            )
        } else {
            fit_flight_aero(&observed, opts.frames, &plane, |i, contact| {
                let (shot, b) = &aero_shots[i];
                match (opts.aero_objective, contact, shot.crossing_t) {
                    (AeroObjective::Crossing, Some(c), Some(ct)) => {
                        finish(shot, ct, c, &plane, &bounce_model, opts).map_or(1.0, |o| o.error_m)
                    }
                    _ => bounce_predict::landing_distance(contact, b),
                }
            })
            .map_err(|e| CrossingError::Data(format!("fold {fold}: flight aero fit: {e}")))?
        };
        let first = per_shot.len();
        per_shot.extend(test.iter().map(|s| ShotScore {
            shot_id: s.id.clone(),
            fold,
            errors_mm: BTreeMap::new(),
        }));
        let mlp_here = opts.mlp_model.as_ref().filter(|_| {
            opts.mlp_test_folds
                .as_ref()
                .is_none_or(|f| f.contains(&fold))
        });
        // Each method's contact for a shot (None: no prediction, or not scored on this fold).
        let contact_of = |method: &Pre, shot: &Shot| -> Option<Contact> {
            match method {
                Pre::Predictor(Method::SeedMlp) => {
                    predicted_contact(shot, Method::SeedMlp, mlp_here?, &plane, opts)
                }
                Pre::Predictor(m) => predicted_contact(shot, *m, &model, &plane, opts),
                Pre::Ballistic => {
                    let obs = &shot.points[..opts.frames.min(shot.points.len())];
                    ballistic_landing(obs, opts.frames, &flight_aero, &plane, 0.002, 1.5)
                }
                Pre::ObservedContact => shot.bounce.map(|b| Contact {
                    t: b.t,
                    pos: b.pos,
                    vel: b.vel_in,
                }),
                Pre::Spin(_) => None,
            }
        };
        let mut chain = BTreeMap::new();
        let mut fold_median = BTreeMap::new();
        for (k, (name, method)) in methods.iter().enumerate() {
            if let Pre::Spin(stage) = method {
                let outs = std::mem::take(&mut spin_outcomes[*stage as usize]);
                for (j, o) in outs.into_iter().enumerate() {
                    per_shot[first + j]
                        .errors_mm
                        .insert(name.to_string(), o.as_ref().map(|o| o.error_m * 1000.0));
                    outcomes[k].push(o);
                }
                let here = &outcomes[k][outcomes[k].len() - test.len()..];
                let mm: Vec<f64> = here.iter().flatten().map(|o| o.error_m * 1000.0).collect();
                fold_median.insert(name.to_string(), percentile(&mm, 0.5));
                continue;
            }
            // The bounce each method is scored with: fitted on observed rebounds, or (per method) on
            // its own training-fold contacts against the observed crossings.
            let method_bounce = match (opts.bounce_objective, method) {
                (BounceObjective::Crossing, Pre::Predictor(_) | Pre::Ballistic)
                    if !matches!(method, Pre::Predictor(Method::SeedMlp)) || mlp_here.is_some() =>
                {
                    let pairs: Vec<(Contact, Vector3<f64>)> = train
                        .iter()
                        .filter_map(|s| {
                            let observed = position_at(&s.points, s.crossing_t?)?;
                            Some((contact_of(method, s)?, observed))
                        })
                        .collect();
                    let (m, _) =
                        fit_bounce_to_crossings(&pairs, &plane, &bounce_model, opts.strike_z)
                            .map_err(|e| {
                                CrossingError::Data(format!("fold {fold}: {name} bounce fit: {e}"))
                            })?;
                    chain.insert(
                        name.to_string(),
                        [m.surface.restitution, m.surface.friction],
                    );
                    m
                }
                _ => bounce_model,
            };
            for (j, shot) in test.iter().enumerate() {
                let o = shot.crossing_t.and_then(|ct| {
                    finish(
                        shot,
                        ct,
                        &contact_of(method, shot)?,
                        &plane,
                        &method_bounce,
                        opts,
                    )
                });
                per_shot[first + j]
                    .errors_mm
                    .insert(name.to_string(), o.as_ref().map(|o| o.error_m * 1000.0));
                outcomes[k].push(o);
            }
            let here = &outcomes[k][outcomes[k].len() - test.len()..];
            let mm: Vec<f64> = here.iter().flatten().map(|o| o.error_m * 1000.0).collect();
            fold_median.insert(name.to_string(), percentile(&mm, 0.5));
        }
        let mut published_here: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        for s in &test {
            for (p, e) in &s.published {
                published_here.entry(p.as_str()).or_default().push(*e);
            }
        }
        for (p, v) in published_here {
            fold_median.insert(format!("published: {p}"), percentile(&v, 0.5));
        }
        fits.push(FoldFit {
            fold,
            train_shots: train.len(),
            train_bounces: bounces.len(),
            plane: [plane.a, plane.b, plane.c],
            restitution: bounce_model.surface.restitution,
            friction: bounce_model.surface.friction,
            bounce_rms_m_per_s: bounce_predict::bounce_mse(&bounces, &plane, &bounce_model).sqrt(),
            c_y2: constants.c_y2,
            c_z3: constants.c_z3,
            flight_drag_k: flight_aero.drag_k,
            flight_extra_az: flight_aero.extra_acc.z,
            flight_observed_weight: flight_aero.observed_weight,
            chain_bounce: chain,
            test_shots: test.len(),
            spin: spin.fit,
            median_mm: fold_median,
        });
    }
    let shots_with_crossing = shots.iter().filter(|s| s.crossing_t.is_some()).count();
    // Shots with a published crossing that a method is scored on (seed-mlp: its held-out folds).
    let applicable = |method: &Pre| match (method, &opts.mlp_test_folds) {
        (Pre::Predictor(Method::SeedMlp), Some(folds)) => shots
            .iter()
            .filter(|s| s.crossing_t.is_some() && folds.contains(&s.fold))
            .count(),
        _ => shots_with_crossing,
    };
    let scores = methods
        .iter()
        .zip(&outcomes)
        .map(|((name, method), outs)| {
            let ok: Vec<&Outcome> = outs.iter().flatten().collect();
            let mm: Vec<f64> = ok.iter().map(|o| o.error_m * 1000.0).collect();
            let paired: Vec<f64> = ok
                .iter()
                .filter_map(|o| o.hybrid_mm.map(|h| o.error_m * 1000.0 - h))
                .collect();
            let dt: Vec<f64> = ok.iter().map(|o| o.time_error_s * 1000.0).collect();
            let landing: Vec<f64> = ok
                .iter()
                .filter_map(|o| o.landing_error_m.map(|e| e * 1000.0))
                .collect();
            MethodScore {
                method: name.to_string(),
                scored: ok.len(),
                missed: applicable(method) - ok.len(),
                at_apex: ok.iter().filter(|o| !o.reached).count(),
                median_landing_error_mm: percentile(&landing, 0.5),
                median_mm: percentile(&mm, 0.5),
                p90_mm: percentile(&mm, 0.9),
                mean_mm: (!mm.is_empty()).then(|| mm.iter().sum::<f64>() / mm.len() as f64),
                median_time_error_ms: percentile(&dt, 0.5),
                median_minus_hybrid_gp_mm: percentile(&paired, 0.5),
                predictor: !matches!(
                    method,
                    Pre::ObservedContact | Pre::Spin(SpinStage::TrueSpin)
                ),
            }
        })
        .collect();
    let mut by_predictor: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    for s in &shots {
        for (p, e) in &s.published {
            by_predictor.entry(p.as_str()).or_default().push(*e);
        }
    }
    let published = by_predictor
        .iter()
        .map(|(p, v)| PublishedScore {
            predictor: p.to_string(),
            scored: v.len(),
            median_mm: percentile(v, 0.5),
            p90_mm: percentile(v, 0.9),
        })
        .collect();
    Ok(CrossingReport {
        data: dir.to_path_buf(),
        shots_evaluated: shots.len(),
        shots_with_crossing,
        frames: opts.frames,
        strike_z: opts.strike_z,
        folds: fits,
        methods: scores,
        published,
        shots: per_shot,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

fn mm(v: Option<f64>) -> String {
    v.map_or_else(|| "-".to_string(), |m| format!("{m:.1}"))
}

/// The human report: our methods next to the published predictors, then what each fold fitted.
pub fn format_table(r: &CrossingReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    // Writing into a String cannot fail.
    let _ = writeln!(
        s,
        "{} evaluated shots, {} with a published crossing; first {} frames; strike height {:.3} m; \
         5-fold CV by shot_index.csv; in process ({:.2} s)",
        r.shots_evaluated, r.shots_with_crossing, r.frames, r.strike_z, r.wall_s
    );
    let _ = writeln!(
        s,
        "{:<38} {:>6} {:>6} {:>5} {:>8} {:>8} {:>8} {:>9} {:>10} {:>12}",
        "predictor",
        "scored",
        "missed",
        "apex",
        "median",
        "p90",
        "mean",
        "land med",
        "|dt| med",
        "vs Hybrid-GP"
    );
    for m in &r.methods {
        let _ = writeln!(
            s,
            "{:<38} {:>6} {:>6} {:>5} {:>8} {:>8} {:>8} {:>9} {:>10} {:>12}",
            m.method,
            m.scored,
            m.missed,
            m.at_apex,
            mm(m.median_mm),
            mm(m.p90_mm),
            mm(m.mean_mm),
            mm(m.median_landing_error_mm),
            m.median_time_error_ms
                .map_or_else(|| "-".into(), |v| format!("{v:.1} ms")),
            m.median_minus_hybrid_gp_mm
                .map_or_else(|| "-".into(), |v| format!("{v:+.1}")),
        );
    }
    for p in &r.published {
        let _ = writeln!(
            s,
            "{:<38} {:>6} {:>6} {:>5} {:>8} {:>8}",
            format!("published: {}", p.predictor),
            p.scored,
            r.shots_with_crossing - p.scored.min(r.shots_with_crossing),
            "",
            mm(p.median_mm),
            mm(p.p90_mm),
        );
    }
    let _ = writeln!(
        s,
        "(errors in mm: 3D distance, predicted crossing point vs the recording at crossing_t_s)"
    );
    let _ = writeln!(
        s,
        "fold  train  bounces  plane z = a + b x + c y (mm, mm/m)   e      mu     rms m/s  c_y2    c_z3     drag_k  extra_az  own_w"
    );
    for f in &r.folds {
        let _ = writeln!(
            s,
            "{:>4} {:>6} {:>8}  a {:>6.1} b {:>6.1} c {:>6.1}             {:.3}  {:.3}  {:.3}  {:>6.2}  {:>7.2}  {:>6.3}  {:>7.2}  {:>5.2}",
            f.fold,
            f.train_shots,
            f.train_bounces,
            f.plane[0] * 1000.0,
            f.plane[1] * 1000.0,
            f.plane[2] * 1000.0,
            f.restitution,
            f.friction,
            f.bounce_rms_m_per_s,
            f.c_y2,
            f.c_z3,
            f.flight_drag_k,
            f.flight_extra_az,
            f.flight_observed_weight
        );
    }
    let _ = writeln!(
        s,
        "spin chain per fold: prior n, prior mean (side, fwd, up; 1/s), sigma mm, bounce-map rows, ridge rows, lambda (prior chain); cond width, lambda, inner-CV median mm (cond chain)"
    );
    for f in &r.folds {
        let p = &f.spin;
        let _ = writeln!(
            s,
            "{:>4} {:>4}  ({:>6.3} {:>6.3} {:>6.3})  {:>5.2}  {:>4}  {:>4}  {:>7}   {:>4}  {:>7}  {:>5.1}",
            f.fold,
            p.prior_samples,
            p.prior_mean[0],
            p.prior_mean[1],
            p.prior_mean[2],
            p.sigma_m * 1000.0,
            p.bounce_map_rows,
            p.ridge_rows,
            p.ridge_lambda,
            p.cond_width,
            p.cond_lambda,
            p.cond_inner_cv_mm
        );
    }
    let _ = writeln!(
        s,
        "kernel corrections per fold (length, linear weight, lambda, inner-CV median mm): prior chain; cond chain; blend weight of the prior chain and inner-CV mm: ridge, kernel; selected stage"
    );
    for f in &r.folds {
        let p = &f.spin;
        let _ = writeln!(
            s,
            "{:>4}  {:>4} {:>5} {:>5} h {:>3} {:>6.1};  {:>4} {:>5} {:>5} h {:>3} {:>6.1};  {:.2} {:>5.1}, {:.2} {:>5.1};  {}",
            f.fold,
            p.prior_kernel_length,
            p.prior_kernel_linear,
            p.prior_kernel_lambda,
            p.prior_kernel_huber,
            p.prior_kernel_inner_cv_mm,
            p.cond_kernel_length,
            p.cond_kernel_linear,
            p.cond_kernel_lambda,
            p.cond_kernel_huber,
            p.cond_kernel_inner_cv_mm,
            p.blend_weight,
            p.blend_inner_cv_mm,
            p.blend_kernel_weight,
            p.blend_kernel_inner_cv_mm,
            p.selected
        );
    }
    let _ = writeln!(s, "per-fold medians (mm), test shots of each fold:");
    let names: Vec<&String> = r
        .folds
        .first()
        .map_or(Vec::new(), |f| f.median_mm.keys().collect());
    for name in names {
        let _ = write!(s, "{name:<38}");
        for f in &r.folds {
            let _ = write!(s, " {:>7}", mm(f.median_mm.get(name).copied().flatten()));
        }
        let _ = writeln!(s);
    }
    s
}

/// Drag (1/m) of the spin chain's post-bounce flight and of its free 20-frame fit (which cannot
/// resolve the drag): the catalogue's table-tennis value.
const SPIN_DRAG: f64 = 0.14;
/// The camera's nominal frame period (125 Hz), for `steady_clock`.
const FRAME_PERIOD: f64 = 0.008;
/// Widths (covariance multipliers) of the conditional spin prior tried by the inner CV: the
/// out-of-fold residual covariance is a fair width for the regression's error, but a narrower
/// prior trusts the regression more against 20 noisy frames.
const PRIOR_WIDTHS: [f64; 3] = [0.1, 0.3, 1.0];
/// Precision (m^2) of the drag's pull to `SPIN_DRAG` in a fit that leaves the drag free.
const FREE_DRAG: f64 = 1e-2;
/// Precision that pins the drag.
const PINNED_DRAG: f64 = 1e12;
/// Camera noise assumed by the per-shot fits (m): it only scales their weak regularisers.
const FIT_SIGMA: f64 = 0.003;

/// Per-shot fits of the spin chain that depend on nothing but the shot itself (no other shot, no
/// fold): its heading, the free drag + Magnus fit of its first frames, of its whole pre-bounce
/// flight, and of its rebound (state at the observed contact). Only training shots' whole-flight
/// and rebound fits are ever used (as the prior's samples and the bounce map's targets).
#[derive(Debug, Clone)]
struct SpinShot {
    /// The observed frames on a steady clock (`steady_clock`), the spin chain's input.
    obs: Vec<Point>,
    /// World to the shot's own axes (x to the side, y along its horizontal direction of travel over
    /// the observed frames, z up): shots come from both ends of the table, so spin and bounce are
    /// learned in these axes.
    heading: Rotation3<f64>,
    free: Option<SpinFit>,
    whole: Option<SpinFit>,
    rebound: Option<SpinState>,
}

fn heading_of(obs: &[Point]) -> Rotation3<f64> {
    let (Some(a), Some(b)) = (obs.first(), obs.last()) else {
        return Rotation3::identity();
    };
    let angle = (b.y - a.y).atan2(b.x - a.x);
    let angle = if angle.is_finite() {
        angle
    } else {
        std::f64::consts::FRAC_PI_2
    };
    Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2 - angle)
}

fn spin_shot(
    points: &[Point],
    frames: usize,
    bounce: Option<&ObservedBounce>,
    crossing_t: Option<f64>,
) -> SpinShot {
    let clocked = |p: &[Point]| bounce_predict::steady_clock(p, FRAME_PERIOD);
    let obs_v = clocked(&points[..frames.min(points.len())]);
    let obs = &obs_v[..];
    let heading = heading_of(obs);
    let free = fit_spin_flight(obs, SPIN_DRAG, PINNED_DRAG, None, FIT_SIGMA).ok();
    let Some(b) = bounce else {
        return SpinShot {
            obs: obs_v,
            heading,
            free,
            whole: None,
            rebound: None,
        };
    };
    let pre: Vec<Point> = clocked(
        &points
            .iter()
            .filter(|p| p.t < b.t - 0.002)
            .copied()
            .collect::<Vec<_>>(),
    );
    let whole = fit_spin_flight(&pre, SPIN_DRAG, FREE_DRAG, None, FIT_SIGMA).ok();
    let rebound = crossing_t.and_then(|ct| {
        // The rebound's frames, up to 100 ms past the crossing, stopping when it comes down low
        // (toward another bounce).
        let mut post: Vec<Point> = Vec::new();
        for p in points
            .iter()
            .filter(|p| p.t > b.t + 0.002 && p.t <= ct + 0.1)
        {
            if post.last().is_some_and(|q| p.z < q.z && p.z < 0.12) {
                break;
            }
            post.push(*p);
        }
        // A weak pull of the Magnus vector to zero (short rebounds determine it poorly).
        let weak = SpinPrior {
            mean: Vector3::zeros(),
            precision: Matrix3::identity(),
        };
        let fit = fit_spin_flight(
            &clocked(&post),
            SPIN_DRAG,
            PINNED_DRAG,
            Some(&weak),
            FIT_SIGMA,
        )
        .ok()?;
        Some(fit.state.advanced(b.t - fit.state.t))
    });
    SpinShot {
        obs: obs_v,
        heading,
        free,
        whole,
        rebound,
    }
}

/// One shot through the spin chain: the flight fit, its contact, the rebound from the bounce map,
/// and the predicted crossing (before any correction).
#[derive(Debug, Clone, Copy)]
struct SpinChain {
    fit: SpinFit,
    contact: Contact,
    rebound: SpinState,
    t: f64,
    pos: Vector3<f64>,
    reached: bool,
}

impl SpinChain {
    /// Features of the crossing correction, in the shot's axes: the fitted state and spin, the
    /// contact, the rebound, the predicted crossing and its lead time.
    fn features(&self, r: &Rotation3<f64>) -> Vec<f64> {
        let s = &self.fit.state;
        let mut f = Vec::with_capacity(28);
        for v in [
            s.pos,
            s.vel,
            s.magnus,
            self.contact.pos,
            self.contact.vel,
            self.rebound.vel,
            self.rebound.magnus,
        ] {
            f.extend((r * v).iter());
        }
        let x = r * self.pos;
        f.extend([
            x.x,
            x.y,
            self.t - s.t,
            s.drag_k,
            f64::from(u8::from(self.reached)),
        ]);
        f
    }
}

/// The kernel correction's features of a chain: the ridge's (`SpinChain::features`, shot axes)
/// and the shot's observed-frame features (`spin_features`: its world position and heading among
/// them, which the shot-axes features do not carry); zeros when the free fit failed.
fn kernel_features(s: &Shot, c: &SpinChain) -> Vec<f64> {
    let mut f = c.features(&s.spin.heading);
    f.extend(spin_features(s).unwrap_or_else(|| vec![0.0; SPIN_FEATURES]));
    f
}

/// The bounce map's inputs in the shot's axes: velocity into the contact and the Magnus vector.
fn bounce_inputs(r: &Rotation3<f64>, c: &Contact, m: &Vector3<f64>) -> Vec<f64> {
    let (v, m) = (r * c.vel, r * m);
    vec![v.x, v.y, v.z, m.x, m.y, m.z]
}

/// A fit's contact, the rebound the learned linear map gives it (velocity and Magnus vector after
/// the bounce, mapped in the shot's axes `r`), and its flight to the strike height.
fn chain_of(
    fit: SpinFit,
    r: &Rotation3<f64>,
    plane: &TablePlane,
    map: &Ridge,
    strike_z: f64,
) -> Option<SpinChain> {
    let contact = fit.state.landing(plane, 0.002, 1.5)?;
    let out = map.predict(&bounce_inputs(r, &contact, &fit.state.magnus));
    let back = r.inverse();
    let rebound = SpinState {
        t: contact.t,
        pos: contact.pos,
        vel: back * Vector3::new(out[0], out[1], out[2]),
        magnus: back * Vector3::new(out[3], out[4], out[5]),
        drag_k: SPIN_DRAG,
    };
    if plane.normal().dot(&rebound.vel) <= 0.0 {
        return None;
    }
    let (t, pos, reached) = rebound.strike(strike_z, 0.001, 1.5)?;
    Some(SpinChain {
        fit,
        contact,
        rebound,
        t,
        pos,
        reached,
    })
}

/// Ridge lambdas tried by the inner cross-validation (standardised features).
const RIDGE_LAMBDAS: [f64; 10] = [0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 1e9];

/// What the spin chain fitted on one fold's training shots.
#[derive(Debug, Clone, Serialize)]
pub struct SpinFoldFit {
    pub prior_samples: usize,
    /// Mean Magnus vector of the training flights in the shot's axes (side, forward, up), 1/s.
    pub prior_mean: [f64; 3],
    /// Its standard deviations along those axes, 1/s.
    pub prior_sd: [f64; 3],
    /// Mean and standard deviation of the training flights' drag, 1/m.
    pub drag_mean: f64,
    pub drag_sd: f64,
    /// Camera noise used in the MAP fit (median whole-flight RMS of the training shots), metres.
    pub sigma_m: f64,
    pub bounce_map_rows: usize,
    pub ridge_rows: usize,
    pub ridge_lambda: f64,
    /// The conditional chain: prior width chosen by inner CV, its ridge lambda, and its inner-CV
    /// median crossing error on the training folds (mm).
    pub cond_width: f64,
    pub cond_lambda: f64,
    pub cond_inner_cv_mm: f64,
    /// The kernel corrections: length scale, linear weight, lambda and inner-CV median (mm) of the
    /// prior and conditional chains'.
    pub prior_kernel_length: f64,
    pub prior_kernel_linear: f64,
    pub prior_kernel_lambda: f64,
    pub prior_kernel_inner_cv_mm: f64,
    /// Huber thresholds of the two kernel corrections (0: plain least squares).
    pub prior_kernel_huber: f64,
    pub cond_kernel_huber: f64,
    pub cond_kernel_length: f64,
    pub cond_kernel_linear: f64,
    pub cond_kernel_lambda: f64,
    pub cond_kernel_inner_cv_mm: f64,
    /// Weight of the prior chain in the blends of the ridge- and kernel-corrected crossings
    /// (chosen on the training folds) and their inner-CV medians (mm).
    pub blend_weight: f64,
    pub blend_inner_cv_mm: f64,
    pub blend_kernel_weight: f64,
    pub blend_kernel_inner_cv_mm: f64,
    /// The stage the selected row took on this fold (`SpinStage` index).
    pub selected: usize,
}

/// The spin chain's test-fold outcomes per stage (indexed by `SpinStage as usize`).
struct SpinStages {
    stages: [Vec<Option<Outcome>>; 11],
    fit: SpinFoldFit,
}

fn outcome(
    shot: &Shot,
    pos: &Vector3<f64>,
    t: f64,
    reached: bool,
    contact: &Contact,
) -> Option<Outcome> {
    let ct = shot.crossing_t?;
    let observed = position_at(&shot.points, ct)?;
    Some(Outcome {
        error_m: (pos - observed).norm(),
        landing_error_m: shot.bounce.map(|b| (b.pos - contact.pos).norm()),
        reached,
        time_error_s: (t - ct).abs(),
        hybrid_mm: shot.published.get("Hybrid-GP").copied(),
    })
}

/// A bounce map (linear, least squares, in the shots' axes) from training chains' contacts to the
/// rebound fitted on the same shots' observed post-bounce frames.
fn bounce_map(train: &[(&Shot, SpinFit)], plane: &TablePlane) -> Option<(Ridge, usize)> {
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for (s, fit) in train {
        let (Some(c), Some(reb)) = (fit.state.landing(plane, 0.002, 1.5), s.spin.rebound) else {
            continue;
        };
        let r = &s.spin.heading;
        x.push(bounce_inputs(r, &c, &fit.state.magnus));
        let (v, m) = (r * reb.vel, r * reb.magnus);
        y.push(vec![v.x, v.y, v.z, m.x, m.y, m.z]);
    }
    let n = x.len();
    Ridge::fit(&x, &y, 1e-3).ok().map(|m| (m, n))
}

/// One training chain's row of the crossing correction, in its shot's axes.
struct CorrectionRow {
    fold: usize,
    /// The shot's id.
    shot: String,
    x: Vec<f64>,
    /// The kernel correction's features: `x` and the shot's observed-frame features.
    xk: Vec<f64>,
    y: Vec<f64>,
    pred: Vector3<f64>,
    observed: Vector3<f64>,
}

/// The kernel (GP posterior mean) correction of the crossing, hyper-parameters by inner CV.
struct KernelCorrection {
    /// The `KERNEL_TOP` best settings' fits on every row; the correction is their mean.
    models: Vec<KernelRidge>,
    /// Inner-CV median of the (averaged) corrected crossing error (training folds), m.
    cv_median: f64,
    /// The best setting: length, linear weight, lambda, Huber threshold (times the median
    /// residual; 0: plain least squares).
    best: [f64; 4],
    /// Inner-CV out-of-fold corrected crossing per training shot (shot axes), for the blend.
    oof: BTreeMap<String, Vector3<f64>>,
}

/// The learned parts after the flight fit: the bounce map and the crossing correction.
struct LearnedChain {
    /// Inner-CV median of the corrected crossing error at the chosen lambda (training folds), m.
    cv_median: f64,
    bounce: Ridge,
    bounce_rows: usize,
    ridge: Ridge,
    ridge_rows: usize,
    lambda: f64,
    /// Inner-CV out-of-fold ridge-corrected crossing per training shot (shot axes), for the blend.
    oof: BTreeMap<String, Vector3<f64>>,
    rows: Vec<CorrectionRow>,
}

/// Grids of the kernel correction's inner CV: RBF length scale (standardised units, per
/// sqrt(feature)), weight of the linear kernel (0: RBF alone), noise-to-signal ratio.
const KERNEL_LENGTHS: [f64; 4] = [0.25, 0.5, 1.0, 2.0];
const KERNEL_LINEAR: [f64; 4] = [0.0, 0.1, 1.0, 10.0];
const KERNEL_LAMBDAS: [f64; 8] = [0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0];
/// Huber thresholds tried (0: plain least squares) and the robust fit's reweighting rounds.
const KERNEL_HUBER: [f64; 2] = [0.0, 1.5];
const KERNEL_ROBUST_ROUNDS: usize = 3;
/// How many of the best settings the kernel correction averages.
const KERNEL_TOP: usize = 5;

impl KernelCorrection {
    /// The averaged correction of one feature row.
    fn predict(&self, x: &[f64]) -> Vector3<f64> {
        let n = self.models.len().max(1) as f64;
        self.models
            .iter()
            .map(|m| {
                let d = m.predict(x);
                Vector3::new(d[0], d[1], d[2])
            })
            .sum::<Vector3<f64>>()
            / n
    }
}

impl LearnedChain {
    /// Learns the bounce map and the ridge correction (lambda by leave-one-fold-out CV over the
    /// training folds, minimising the median corrected crossing error) from training shots' fits.
    fn learn(
        train: &[(&Shot, SpinFit)],
        plane: &TablePlane,
        strike_z: f64,
    ) -> Result<Self, CrossingError> {
        let (bounce, bounce_rows) =
            bounce_map(train, plane).ok_or_else(|| CrossingError::Data("bounce map".into()))?;
        // Ridge rows: training chains against their observed crossings, in each shot's axes.
        type Row = CorrectionRow;
        let mut rows: Vec<Row> = Vec::new();
        for (s, fit) in train {
            let r = &s.spin.heading;
            let Some(c) = chain_of(*fit, r, plane, &bounce, strike_z) else {
                continue;
            };
            let Some(observed) = s.crossing_t.and_then(|ct| position_at(&s.points, ct)) else {
                continue;
            };
            let d = r * (observed - c.pos);
            rows.push(Row {
                fold: s.fold,
                shot: s.id.clone(),
                x: c.features(r),
                xk: kernel_features(s, &c),
                y: vec![d.x, d.y, d.z],
                pred: r * c.pos,
                observed: r * observed,
            });
        }
        let mut inner: Vec<usize> = rows.iter().map(|r| r.fold).collect();
        inner.sort_unstable();
        inner.dedup();
        let xy = |keep: &dyn Fn(&Row) -> bool| -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
            rows.iter()
                .filter(|r| keep(r))
                .map(|r| (r.x.clone(), r.y.clone()))
                .unzip()
        };
        let mut best = (f64::INFINITY, RIDGE_LAMBDAS[0], BTreeMap::new());
        for &lambda in &RIDGE_LAMBDAS {
            let mut errs = Vec::new();
            let mut oof = BTreeMap::new();
            for &f in &inner {
                let (tx, ty) = xy(&|r| r.fold != f);
                let Ok(model) = Ridge::fit(&tx, &ty, lambda) else {
                    continue;
                };
                for r in rows.iter().filter(|r| r.fold == f) {
                    let d = model.predict(&r.x);
                    let p = r.pred + Vector3::new(d[0], d[1], d[2]);
                    errs.push((p - r.observed).norm());
                    oof.insert(r.shot.clone(), p);
                }
            }
            let med = percentile(&errs, 0.5).unwrap_or(f64::INFINITY);
            if med < best.0 {
                best = (med, lambda, oof);
            }
        }
        let (tx, ty) = xy(&|_| true);
        let ridge =
            Ridge::fit(&tx, &ty, best.1).map_err(|e| CrossingError::Data(format!("ridge: {e}")))?;
        Ok(Self {
            cv_median: best.0,
            bounce,
            bounce_rows,
            ridge,
            ridge_rows: rows.len(),
            lambda: best.1,
            oof: best.2,
            rows,
        })
    }

    /// The kernel correction of this chain's crossings: kernel ridge on the same rows, its length
    /// scale, linear weight and lambda chosen by leave-one-fold-out CV over the training folds
    /// (median corrected crossing error), then refitted on every row.
    fn kernel(&self) -> Result<KernelCorrection, CrossingError> {
        let rows = &self.rows;
        let mut inner: Vec<usize> = rows.iter().map(|r| r.fold).collect();
        inner.sort_unstable();
        inner.dedup();
        let xy = |keep: &dyn Fn(&CorrectionRow) -> bool| -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
            rows.iter()
                .filter(|r| keep(r))
                .map(|r| (r.xk.clone(), r.y.clone()))
                .unzip()
        };
        let fit = |tx: &[Vec<f64>], ty: &[Vec<f64>], p: [f64; 4]| {
            if p[3] > 0.0 {
                KernelRidge::fit_robust(tx, ty, (p[0], p[1], p[2]), p[3], KERNEL_ROBUST_ROUNDS)
            } else {
                KernelRidge::fit(tx, ty, p[0], p[1], p[2])
            }
        };
        let mut grid = Vec::new();
        for &huber in &KERNEL_HUBER {
            for &length in &KERNEL_LENGTHS {
                for &linear in &KERNEL_LINEAR {
                    for &lambda in &KERNEL_LAMBDAS {
                        grid.push([length, linear, lambda, huber]);
                    }
                }
            }
        }
        // Per setting: inner-CV median, the setting, its out-of-fold corrected crossings.
        type Scored = (f64, [f64; 4], BTreeMap<String, Vector3<f64>>);
        let mut scored: Vec<Scored> = Vec::new();
        for p in grid {
            let mut errs = Vec::new();
            let mut oof = BTreeMap::new();
            for &f in &inner {
                let (tx, ty) = xy(&|r| r.fold != f);
                let Ok(model) = fit(&tx, &ty, p) else {
                    continue;
                };
                for r in rows.iter().filter(|r| r.fold == f) {
                    let d = model.predict(&r.xk);
                    let p = r.pred + Vector3::new(d[0], d[1], d[2]);
                    errs.push((p - r.observed).norm());
                    oof.insert(r.shot.clone(), p);
                }
            }
            if let Some(med) = percentile(&errs, 0.5) {
                scored.push((med, p, oof));
            }
        }
        // The mean of the best few settings' corrections: a single best setting of a large grid,
        // picked by a median over ~125 rows, is partly chance.
        scored.sort_by(|a, b| a.0.total_cmp(&b.0));
        scored.truncate(KERNEL_TOP);
        let Some(best) = scored.first().map(|b| b.1) else {
            return Err(CrossingError::Data("kernel correction: no rows".into()));
        };
        let (tx, ty) = xy(&|_| true);
        let models = scored
            .iter()
            .map(|(_, p, _)| fit(&tx, &ty, *p))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| CrossingError::Data(format!("kernel correction: {e}")))?;
        let mut oof = BTreeMap::new();
        let mut errs = Vec::new();
        for r in rows {
            let ps: Vec<&Vector3<f64>> = scored.iter().filter_map(|s| s.2.get(&r.shot)).collect();
            if ps.len() == scored.len() {
                let mean = ps.iter().copied().sum::<Vector3<f64>>() / ps.len() as f64;
                errs.push((mean - r.observed).norm());
                oof.insert(r.shot.clone(), mean);
            }
        }
        Ok(KernelCorrection {
            models,
            cv_median: percentile(&errs, 0.5).unwrap_or(f64::INFINITY),
            best,
            oof,
        })
    }

    /// A test shot's chain and its ridge-corrected crossing (world axes).
    fn corrected(
        &self,
        s: &Shot,
        fit: Option<SpinFit>,
        plane: &TablePlane,
        strike_z: f64,
    ) -> Option<(SpinChain, Vector3<f64>)> {
        let r = &s.spin.heading;
        let c = chain_of(fit?, r, plane, &self.bounce, strike_z)?;
        let d = self.ridge.predict(&c.features(r));
        Some((c, c.pos + r.inverse() * Vector3::new(d[0], d[1], d[2])))
    }

    /// A test shot's outcome without and with the crossing correction.
    fn score(
        &self,
        s: &Shot,
        fit: Option<SpinFit>,
        plane: &TablePlane,
        strike_z: f64,
    ) -> (Option<Outcome>, Option<Outcome>) {
        let r = &s.spin.heading;
        let Some(c) = fit.and_then(|f| chain_of(f, r, plane, &self.bounce, strike_z)) else {
            return (None, None);
        };
        let d = self.ridge.predict(&c.features(r));
        let corrected = c.pos + r.inverse() * Vector3::new(d[0], d[1], d[2]);
        (
            outcome(s, &c.pos, c.t, c.reached, &c.contact),
            outcome(s, &corrected, c.t, c.reached, &c.contact),
        )
    }
}

/// How many `spin_features` there are.
const SPIN_FEATURES: usize = 15;

/// Features of a shot's observed frames that predict its spin and drag: where it was launched
/// (world position at the latest frame), its velocity and free-fit Magnus vector in its own axes,
/// and its heading.
fn spin_features(s: &Shot) -> Option<Vec<f64>> {
    let f = s.spin.free?;
    let r = &s.spin.heading;
    let (v, m) = (r * f.state.vel, r * f.state.magnus);
    let h = r.inverse() * Vector3::y();
    let a = r * bounce_predict::quadratic_acceleration(&s.spin.obs)?;
    Some(vec![
        a.x,
        a.y,
        a.z,
        v.norm(),
        f.state.pos.x,
        f.state.pos.y,
        f.state.pos.z,
        v.x,
        v.y,
        v.z,
        m.x,
        m.y,
        m.z,
        h.x,
        h.y,
    ])
}

/// A prior on each shot's spin (in its own axes) and drag conditioned on its observed frames:
/// ridge regression of the training flights' whole-flight Magnus vector and drag on
/// `spin_features`, lambda by leave-one-fold-out CV over the training folds, and the covariance of
/// the out-of-fold residuals as the prior's.
struct ConditionalSpin {
    model: Ridge,
    precision: Matrix3<f64>,
    drag_var: f64,
}

impl ConditionalSpin {
    fn learn(
        wholes: &[(&Shot, SpinFit)],
        features: &dyn Fn(&Shot) -> Option<Vec<f64>>,
    ) -> Result<Self, CrossingError> {
        let rows: Vec<(usize, Vec<f64>, Vec<f64>)> = wholes
            .iter()
            .filter_map(|(s, w)| {
                let m = s.spin.heading * w.state.magnus;
                Some((s.fold, features(s)?, vec![m.x, m.y, m.z, w.state.drag_k]))
            })
            .collect();
        let mut folds: Vec<usize> = rows.iter().map(|r| r.0).collect();
        folds.sort_unstable();
        folds.dedup();
        let split = |keep: &dyn Fn(usize) -> bool| -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
            rows.iter()
                .filter(|r| keep(r.0))
                .map(|r| (r.1.clone(), r.2.clone()))
                .unzip()
        };
        let mut best: Option<(f64, f64, Vec<Vec<f64>>)> = None;
        for &lambda in &RIDGE_LAMBDAS {
            let mut resid = Vec::new();
            for &f in &folds {
                let (tx, ty) = split(&|g| g != f);
                let Ok(model) = Ridge::fit(&tx, &ty, lambda) else {
                    continue;
                };
                for r in rows.iter().filter(|r| r.0 == f) {
                    let p = model.predict(&r.1);
                    resid.push((0..4).map(|k| r.2[k] - p[k]).collect::<Vec<f64>>());
                }
            }
            let sse: f64 = resid
                .iter()
                .map(|e| e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
                .sum();
            if !resid.is_empty() && best.as_ref().is_none_or(|b| sse < b.0) {
                best = Some((sse, lambda, resid));
            }
        }
        let (_, lambda, resid) =
            best.ok_or_else(|| CrossingError::Data("conditional spin prior: no rows".into()))?;
        let (tx, ty) = split(&|_| true);
        let model = Ridge::fit(&tx, &ty, lambda)
            .map_err(|e| CrossingError::Data(format!("conditional spin prior: {e}")))?;
        let n = resid.len() as f64;
        let mut cov = Matrix3::<f64>::zeros();
        let mut drag_var = 0.0;
        for e in &resid {
            let v = Vector3::new(e[0], e[1], e[2]);
            cov += v * v.transpose() / n;
            drag_var += e[3] * e[3] / n;
        }
        let precision = (cov + Matrix3::identity() * 1e-9)
            .try_inverse()
            .ok_or_else(|| CrossingError::Data("conditional spin prior: singular".into()))?;
        Ok(Self {
            model,
            precision,
            drag_var: drag_var.max(1e-8),
        })
    }

    /// The prior of one shot in world axes: Magnus mean, its precision, drag mean and variance.
    fn prior_of(
        &self,
        s: &Shot,
        features: &dyn Fn(&Shot) -> Option<Vec<f64>>,
    ) -> Option<(Vector3<f64>, Matrix3<f64>, f64, f64)> {
        let p = self.model.predict(&features(s)?);
        let back = s.spin.heading.inverse();
        let r = back.matrix();
        Some((
            back * Vector3::new(p[0], p[1], p[2]),
            r * self.precision * r.transpose(),
            p[3],
            self.drag_var,
        ))
    }
}

/// Weights of the prior chain in the blend tried on the training folds.
const BLEND_WEIGHTS: [f64; 5] = [0.0, 0.25, 0.5, 0.75, 1.0];

/// The weight of chain `a` in the blend `w a + (1 - w) b` whose training shots' out-of-fold
/// crossings have the lowest median error (shots that both chains predicted), and that median (m).
fn blend_weight(
    a: &BTreeMap<String, Vector3<f64>>,
    b: &BTreeMap<String, Vector3<f64>>,
    train: &[&Shot],
) -> (f64, f64) {
    let mut best = (0.5, f64::INFINITY);
    for &w in &BLEND_WEIGHTS {
        let errs: Vec<f64> = train
            .iter()
            .filter_map(|s| {
                let (pa, pb) = (a.get(&s.id)?, b.get(&s.id)?);
                let observed = s.spin.heading * position_at(&s.points, s.crossing_t?)?;
                Some((pa * w + pb * (1.0 - w) - observed).norm())
            })
            .collect();
        let med = percentile(&errs, 0.5).unwrap_or(f64::INFINITY);
        if med < best.1 {
            best = (w, med);
        }
    }
    best
}

/// A blend's crossing: both chains' when both predicted one, else the one that did.
fn blended(
    a: Option<(SpinChain, Vector3<f64>)>,
    b: Option<(SpinChain, Vector3<f64>)>,
    w: f64,
) -> Option<(SpinChain, Vector3<f64>)> {
    match (a, b) {
        (Some((_, pa)), Some((c, pb))) => Some((c, pa * w + pb * (1.0 - w))),
        (one, None) | (None, one) => one,
    }
}

/// Runs the spin chain on one fold: everything learned from `train` only (spin and drag prior,
/// noise, bounce map, ridge and its lambda by inner CV over the training folds).
fn spin_fold(
    train: &[&Shot],
    test: &[&Shot],
    plane: &TablePlane,
    opts: &CrossingOptions,
) -> Result<SpinStages, CrossingError> {
    fn obs(s: &Shot, frames: usize) -> &[Point] {
        let _ = frames;
        &s.spin.obs
    }
    let wholes: Vec<(&Shot, SpinFit)> = train
        .iter()
        .filter_map(|s| Some((*s, s.spin.whole?)))
        .collect();
    let samples: Vec<Vector3<f64>> = wholes
        .iter()
        .map(|(s, f)| s.spin.heading * f.state.magnus)
        .collect();
    let prior = SpinPrior::from_samples(&samples, 0.0, 1.0)
        .map_err(|e| CrossingError::Data(format!("spin prior: {e}")))?;
    let cov = prior.precision.try_inverse().unwrap_or_else(Matrix3::zeros);
    let drags: Vec<f64> = wholes.iter().map(|(_, f)| f.state.drag_k).collect();
    let nd = drags.len().max(2) as f64;
    let drag_mean = drags.iter().sum::<f64>() / nd;
    let drag_var =
        (drags.iter().map(|d| (d - drag_mean).powi(2)).sum::<f64>() / (nd - 1.0)).max(1e-6);
    let mut rms: Vec<f64> = wholes.iter().map(|(_, f)| f.rms).collect();
    rms.sort_by(f64::total_cmp);
    let sigma = rms
        .get(rms.len() / 2)
        .copied()
        .unwrap_or(FIT_SIGMA)
        .max(5e-4);
    let map_fit = |s: &Shot| {
        let p = prior.rotated(&s.spin.heading.inverse());
        fit_spin_flight(
            obs(s, opts.frames),
            drag_mean,
            1.0 / drag_var,
            Some(&p),
            sigma,
        )
        .ok()
    };
    // Diagnostic: the spin and drag of the shot's whole pre-bounce flight (frames past the window).
    let true_fit = |s: &Shot| {
        let w = s.spin.whole?;
        let tight = SpinPrior {
            mean: w.state.magnus,
            precision: Matrix3::identity() * 1e10,
        };
        fit_spin_flight(
            obs(s, opts.frames),
            w.state.drag_k,
            PINNED_DRAG,
            Some(&tight),
            sigma,
        )
        .ok()
    };
    let fits_of = |f: &dyn Fn(&Shot) -> Option<SpinFit>| -> Vec<(&Shot, SpinFit)> {
        train.iter().filter_map(|s| Some((*s, f(s)?))).collect()
    };
    let features = |s: &Shot| -> Option<Vec<f64>> {
        let mut f = spin_features(s)?;
        let m = s.spin.heading * map_fit(s)?.state.magnus;
        let p0 = s.spin.obs.first()?;
        f.extend([m.x, m.y, m.z, p0.x, p0.y, p0.z]);
        Some(f)
    };
    let cond = ConditionalSpin::learn(&wholes, &features)?;
    // Cross-fitting: a training shot's conditional prior comes from the other training folds, so
    // the bounce map and the crossing correction learn from chains as good as a test shot's.
    let mut inner: Vec<usize> = train.iter().map(|s| s.fold).collect();
    inner.sort_unstable();
    inner.dedup();
    let mut cond_without = BTreeMap::new();
    for &f in &inner {
        let rest: Vec<(&Shot, SpinFit)> = wholes
            .iter()
            .filter(|(s, _)| s.fold != f)
            .copied()
            .collect();
        cond_without.insert(f, ConditionalSpin::learn(&rest, &features)?);
    }
    let cond_fit_with = |c: &ConditionalSpin, s: &Shot, width: f64| {
        let (m, p, drag, drag_var) = c.prior_of(s, &features)?;
        let prior = SpinPrior {
            mean: m,
            precision: p / width,
        };
        fit_spin_flight(
            obs(s, opts.frames),
            drag,
            1.0 / (width * drag_var),
            Some(&prior),
            sigma,
        )
        .ok()
    };
    let cond_train_fit =
        |s: &Shot, width: f64| cond_fit_with(cond_without.get(&s.fold).unwrap_or(&cond), s, width);
    // The prior's width: the one whose chain has the lowest inner-CV median crossing error.
    let mut chosen: Option<(f64, LearnedChain)> = None;
    for &width in &PRIOR_WIDTHS {
        let chain = LearnedChain::learn(
            &fits_of(&|s| cond_train_fit(s, width)),
            plane,
            opts.strike_z,
        )?;
        if chosen
            .as_ref()
            .is_none_or(|(_, c)| chain.cv_median < c.cv_median)
        {
            chosen = Some((width, chain));
        }
    }
    let Some((width, conditional)) = chosen else {
        return Err(CrossingError::Data("no prior width".into()));
    };
    let cond_fit = |s: &Shot| cond_fit_with(&cond, s, width);
    let free = LearnedChain::learn(&fits_of(&|s| s.spin.free), plane, opts.strike_z)?;
    let map = LearnedChain::learn(&fits_of(&map_fit), plane, opts.strike_z)?;
    let truth = LearnedChain::learn(&fits_of(&true_fit), plane, opts.strike_z)?;
    let mut st = SpinStages {
        stages: Default::default(),
        fit: SpinFoldFit {
            prior_samples: samples.len(),
            prior_mean: [prior.mean.x, prior.mean.y, prior.mean.z],
            prior_sd: [cov[(0, 0)].sqrt(), cov[(1, 1)].sqrt(), cov[(2, 2)].sqrt()],
            drag_mean,
            drag_sd: drag_var.sqrt(),
            sigma_m: sigma,
            bounce_map_rows: map.bounce_rows,
            ridge_rows: map.ridge_rows,
            ridge_lambda: map.lambda,
            cond_width: width,
            cond_lambda: conditional.lambda,
            cond_inner_cv_mm: conditional.cv_median * 1000.0,
            prior_kernel_length: 0.0,
            prior_kernel_linear: 0.0,
            prior_kernel_lambda: 0.0,
            prior_kernel_inner_cv_mm: 0.0,
            prior_kernel_huber: 0.0,
            cond_kernel_huber: 0.0,
            cond_kernel_length: 0.0,
            cond_kernel_linear: 0.0,
            cond_kernel_lambda: 0.0,
            cond_kernel_inner_cv_mm: 0.0,
            blend_weight: 0.0,
            blend_inner_cv_mm: 0.0,
            blend_kernel_weight: 0.0,
            blend_kernel_inner_cv_mm: 0.0,
            selected: 0,
        },
    };
    let map_kernel = map.kernel()?;
    let cond_kernel = conditional.kernel()?;
    let (blend_w, blend_cv) = blend_weight(&map.oof, &conditional.oof, train);
    let (blend_kw, blend_kcv) = blend_weight(&map_kernel.oof, &cond_kernel.oof, train);
    // The candidates of the selected row, by their inner-CV medians (stage indices).
    let candidates = [
        (SpinStage::Ridge, map.cv_median),
        (SpinStage::ConditionalRidge, conditional.cv_median),
        (SpinStage::PriorKernel, map_kernel.cv_median),
        (SpinStage::ConditionalKernel, cond_kernel.cv_median),
        (SpinStage::Blend, blend_cv),
        (SpinStage::BlendKernel, blend_kcv),
    ];
    let selected = candidates
        .iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(SpinStage::ConditionalRidge, |c| c.0);
    let f = &mut st.fit;

    f.prior_kernel_inner_cv_mm = map_kernel.cv_median * 1000.0;
    f.cond_kernel_inner_cv_mm = cond_kernel.cv_median * 1000.0;
    [
        f.prior_kernel_length,
        f.prior_kernel_linear,
        f.prior_kernel_lambda,
        f.prior_kernel_huber,
    ] = map_kernel.best;
    [
        f.cond_kernel_length,
        f.cond_kernel_linear,
        f.cond_kernel_lambda,
        f.cond_kernel_huber,
    ] = cond_kernel.best;
    f.blend_weight = blend_w;
    f.blend_inner_cv_mm = blend_cv * 1000.0;
    f.blend_kernel_weight = blend_kw;
    f.blend_kernel_inner_cv_mm = blend_kcv * 1000.0;
    f.selected = selected as usize;
    let kernel_of = |s: &Shot, chain: Option<(SpinChain, Vector3<f64>)>, k: &KernelCorrection| {
        let (c, _) = chain?;
        let r = &s.spin.heading;
        Some((c, c.pos + r.inverse() * k.predict(&kernel_features(s, &c))))
    };
    let scored = |s: &Shot, chain: Option<(SpinChain, Vector3<f64>)>| {
        let (c, pos) = chain?;
        outcome(s, &pos, c.t, c.reached, &c.contact)
    };
    for s in test {
        let (f, _) = free.score(s, s.spin.free, plane, opts.strike_z);
        let (m, mr) = map.score(s, map_fit(s), plane, opts.strike_z);
        let (c, cr) = conditional.score(s, cond_fit(s), plane, opts.strike_z);
        let (_, tr) = truth.score(s, true_fit(s), plane, opts.strike_z);
        let map_chain = map.corrected(s, map_fit(s), plane, opts.strike_z);
        let cond_chain = conditional.corrected(s, cond_fit(s), plane, opts.strike_z);
        let mk = kernel_of(s, map_chain, &map_kernel);
        let ck = kernel_of(s, cond_chain, &cond_kernel);
        let mut row = [
            f,
            m,
            mr,
            c,
            cr,
            tr,
            scored(s, mk),
            scored(s, ck),
            scored(s, blended(map_chain, cond_chain, blend_w)),
            scored(s, blended(mk, ck, blend_kw)),
            None,
        ];
        row[SpinStage::Selected as usize] = row[selected as usize];
        for (k, o) in row.into_iter().enumerate() {
            st.stages[k].push(o);
        }
    }
    Ok(st)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use balltraj_predictor::bounce_predict::rising_crossing;
    use balltraj_predictor::physics::{BallState, integrate_flight};
    use std::fmt::Write;

    #[test]
    fn index_and_published_errors_parse_with_unused_shots_and_unscored_rows() {
        let index = parse_shot_index(
            "shot_index.csv",
            "shot_id,n_frames,used_in_evaluation,cv_fold\nshot_0,90,True,3\nshot_1,80,False,\n",
        )
        .expect("valid index");
        assert_eq!(
            index,
            vec![
                ShotIndex {
                    shot_id: "shot_0".into(),
                    used: true,
                    fold: Some(3)
                },
                ShotIndex {
                    shot_id: "shot_1".into(),
                    used: false,
                    fold: None
                },
            ]
        );
        let err = parse_shot_index(
            "i.csv",
            "shot_id,n_frames,used_in_evaluation,cv_fold\ns,1,True,\n",
        )
        .expect_err("a used shot needs a fold");
        assert_eq!(err.to_string(), "i.csv:2: cv_fold `` is not a fold number");
        let errors = parse_crossing_errors(
            "e.csv",
            "shot_id,cv_fold,predictor,status,crossing_t_s,error_mm\n\
             s0,0,Physics-only,ok,12.5,100.25\ns0,0,Hybrid-GP,ok,12.5,80\n\
             s1,0,Physics-only,no_bounce,,\n",
        )
        .expect("valid errors");
        assert_eq!(errors["s0"].crossing_t, Some(12.5));
        assert_eq!(errors["s0"].errors_mm["Hybrid-GP"], 80.0);
        assert_eq!(errors["s1"], PublishedShot::default());
        let missing = parse_crossing_errors("e.csv", "shot_id,predictor\n").expect_err("columns");
        assert!(
            missing.to_string().contains("missing column `status`"),
            "{missing}"
        );
    }

    #[test]
    fn held_out_folds_are_read_from_the_provenance() {
        assert_eq!(
            held_out_folds("real shots (tt), cv folds 0-3; fold 4 held out"),
            Some(vec![4])
        );
        assert_eq!(held_out_folds("folds 2, 3 held out"), Some(vec![2, 3]));
        assert_eq!(held_out_folds("built in code by a test"), None);
    }

    /// Writes a small data set like tt-aarinkhadpe's: 10 simulated shots (catalogue ball, no spin
    /// before the bounce)
    /// bouncing on a level plane at z = 0.03, 125 Hz frames, two shots per fold, crossing times from
    /// the simulated truth.
    fn synthetic_dataset(dir: &Path) {
        synthetic_dataset_of(dir, 10);
    }

    /// [`synthetic_dataset`] with `shots` shots (fold `k % 5`, the same launch pattern repeating;
    /// shots after the tenth with topspin of several rates, so that a bounce map sees spin vary).
    pub(crate) fn synthetic_dataset_of(dir: &Path, shots: usize) {
        let spec = balls::TABLE_TENNIS;
        std::fs::create_dir_all(dir.join("recordings")).expect("temp dir is writable");
        let mut index = String::from("shot_id,n_frames,used_in_evaluation,cv_fold\n");
        let mut errors = String::from("shot_id,cv_fold,predictor,status,crossing_t_s,error_mm\n");
        for k in 0..shots {
            let start = BallState {
                pos: Vector3::new(
                    -0.45 + 0.1 * (k % 10) as f64 + 0.013 * (k / 10) as f64,
                    -1.4,
                    0.32 + 0.005 * (k % 10) as f64,
                ),
                vel: Vector3::new(
                    0.4 - 0.08 * k as f64,
                    3.6 + 0.1 * (k % 4) as f64,
                    1.7 + 0.05 * (k % 3) as f64,
                ),
                spin: if k < 10 {
                    Vector3::zeros()
                } else {
                    Vector3::new(-30.0 - 8.0 * (k % 7) as f64, 0.0, 0.0)
                },
            };
            let flight = integrate_flight(&spec, &start, 0.03, 0.001, 0.9, 2);
            let truth: Vec<Point> = flight
                .states
                .iter()
                .enumerate()
                .map(|(i, s)| Point::new(10.0 + i as f64 * 0.001, s.pos.x, s.pos.y, s.pos.z))
                .collect();
            let contact = flight.contacts[0] + 10.0;
            let cross = rising_crossing(&truth, 0.25, contact).expect("the rebound rises");
            let mut csv = String::from("t,x,y,z\n");
            for p in truth.iter().step_by(8).filter(|p| p.t < cross.t + 0.1) {
                // Writing into a String cannot fail.
                let _ = writeln!(csv, "{:.4},{:.5},{:.5},{:.5}", p.t, p.x, p.y, p.z);
            }
            let id = format!("shot_{k:04}");
            std::fs::write(dir.join("recordings").join(format!("{id}.csv")), csv)
                .expect("temp dir is writable");
            let fold = k % 5;
            let _ = writeln!(index, "{id},0,True,{fold}");
            let _ = writeln!(errors, "{id},{fold},Hybrid-GP,ok,{:.4},50.0", cross.t);
        }
        std::fs::write(dir.join("shot_index.csv"), index).expect("temp dir is writable");
        std::fs::write(dir.join("crossing_errors.csv"), errors).expect("temp dir is writable");
    }

    #[test]
    fn five_fold_comparison_on_simulated_shots_predicts_the_crossings() {
        let dir = tempfile::tempdir().expect("temp dir");
        synthetic_dataset(dir.path());
        let report =
            run(dir.path(), &CrossingOptions::default()).expect("the data set is complete");
        assert_eq!(report.shots_evaluated, 10);
        assert_eq!(report.shots_with_crossing, 10);
        assert_eq!(report.folds.len(), 5);
        for f in &report.folds {
            assert_eq!(
                (f.train_shots, f.test_shots, f.train_bounces),
                (8, 2, 8),
                "{f:?}"
            );
            // The level plane at 3 cm, from 8 observed contacts.
            assert!((f.plane[0] - 0.03).abs() < 0.001, "{f:?}");
            assert!(f.plane[1].abs() < 0.01 && f.plane[2].abs() < 0.01, "{f:?}");
            // The simulation's e = 0.87 and mu = 0.25, seen through 125 Hz quadratic fits.
            assert!((f.restitution - 0.87).abs() < 0.01, "{f:?}");
            assert!((f.friction - 0.25).abs() < 0.03, "{f:?}");
        }
        let row = |name: &str| {
            report
                .methods
                .iter()
                .find(|m| m.method == name)
                .unwrap_or_else(|| panic!("no row {name}"))
        };
        let oracle = row("observed-contact+bounce (diagnostic)");
        assert_eq!((oracle.scored, oracle.missed), (10, 0));
        assert!(oracle.median_mm.is_some_and(|m| m < 5.0), "{oracle:?}");
        let ballistic = row("ballistic-fit+bounce");
        assert_eq!((ballistic.scored, ballistic.missed), (10, 0));
        assert!(
            ballistic.median_mm.is_some_and(|m| m < 40.0),
            "{ballistic:?}"
        );
        let physics = row("physics+bounce");
        assert!(physics.median_mm.is_some_and(|m| m < 10.0), "{physics:?}");
        assert_eq!(physics.missed, 0);
        assert!(!oracle.predictor && ballistic.predictor);
        // The spin chain runs on every fold (8 training shots each) and scores every shot.
        let spin = row("spin-cond-prior+linear-bounce+ridge");
        assert_eq!(spin.scored + spin.missed, 10, "{spin:?}");
        assert!(spin.predictor && !row("true-spin+linear-bounce+ridge (diagnostic)").predictor);
        // Noiseless spin-free shots: the learned bounce map and correction are near exact
        // (measured 0.1 mm).
        assert!(spin.median_mm.is_some_and(|m| m < 5.0), "{spin:?}");
        // The kernel corrections and blends (inner CV over 4 folds of 2 shots) keep that.
        for name in [
            "spin-cond-prior+linear-bounce+kernel",
            "spin-prior+linear-bounce+kernel",
            "blend(spin-prior, spin-cond-prior)+kernel",
            "spin chain selected by inner CV",
        ] {
            let k = row(name);
            assert_eq!((k.scored, k.missed), (10, 0), "{k:?}");
            assert!(k.median_mm.is_some_and(|m| m < 5.0), "{k:?}");
        }
        assert_eq!(report.published.len(), 1);
        assert_eq!(report.published[0].median_mm, Some(50.0));
        assert_eq!(report.shots.len(), 10);
        let table = format_table(&report);
        assert!(table.contains("published: Hybrid-GP"), "{table}");
    }
}

/// A shot whose rebound was fitted: its recording and the drag + Magnus state of its rebound at
/// the observed contact, fitted to its observed post-bounce frames (the offline spin chain's
/// bounce-map targets). Used by `bounce_map` to learn the served bounce.
#[derive(Debug, Clone)]
pub struct FittedRebound {
    pub shot_id: String,
    pub fold: usize,
    pub points: Vec<Point>,
    pub rebound: SpinState,
}

/// Every evaluated shot of the tt-aarinkhadpe data set at `dir` whose rebound could be fitted
/// (`frames`: the observation window, as `balltraj crossing --frames`).
pub fn fitted_rebounds(dir: &Path, frames: usize) -> Result<Vec<FittedRebound>, CrossingError> {
    let opts = CrossingOptions {
        frames,
        ..CrossingOptions::default()
    };
    Ok(load_shots(dir, &opts)?
        .into_iter()
        .filter_map(|s| {
            Some(FittedRebound {
                rebound: s.spin.rebound?,
                shot_id: s.id,
                fold: s.fold,
                points: s.points,
            })
        })
        .collect())
}

/// An evaluated shot of the published comparison: its recording and the published crossing time
/// (`None`: the data set gives none). Used by `rebound_correction` to learn the served correction.
#[derive(Debug, Clone)]
pub struct EvaluatedShot {
    pub shot_id: String,
    pub fold: usize,
    pub points: Vec<Point>,
    pub crossing_t: Option<f64>,
    /// The first bounce as observed in the recording, when it could be.
    pub bounce: Option<ObservedBounce>,
}

/// Every evaluated shot of the tt-aarinkhadpe data set at `dir` (`frames`: the observation window).
pub fn evaluated_shots(dir: &Path, frames: usize) -> Result<Vec<EvaluatedShot>, CrossingError> {
    let opts = CrossingOptions {
        frames,
        ..CrossingOptions::default()
    };
    Ok(load_shots(dir, &opts)?
        .into_iter()
        .map(|s| EvaluatedShot {
            shot_id: s.id,
            fold: s.fold,
            points: s.points,
            crossing_t: s.crossing_t,
            bounce: s.bounce,
        })
        .collect())
}
