//! `balltraj-server train`: flags, data loading and hold-out selection, progress bar, the model files,
//! and the held-out evaluation table.
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use balltraj_predictor::Method;
use balltraj_predictor::model::Provenance;
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::eval::{self, MethodAccuracy};
use super::pipeline::{Flight, Progress, TrainOptions, TrainReport, train};
use super::{TrainError, data};

/// Train a seed model (MLP + calibrated constants) for one ball type from recorded or simulated flights.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Ball type the model is for: the registry key clients name (table_tennis, badminton, ...).
    #[arg(long = "ball", env = "BALLTRAJ_TRAIN_BALL")]
    pub ball: String,
    /// A data set folder (dataset.toml, recordings/*.csv, optional surface.csv and shot_index.csv);
    /// repeat the flag to train on several.
    #[arg(
        long = "data",
        required = true,
        env = "BALLTRAJ_TRAIN_DATA",
        value_delimiter = ','
    )]
    pub data: Vec<PathBuf>,
    /// Output folder, `models/<ball_type>/<version>`; created if missing, its two files overwritten.
    #[arg(long, env = "BALLTRAJ_TRAIN_OUT")]
    pub out: PathBuf,
    /// Seed of the split, augmentation, initialisation and shuffling: same data and seed, same weights.
    #[arg(long, default_value_t = 0, env = "BALLTRAJ_TRAIN_SEED")]
    pub seed: u64,
    /// Model version written into model.toml (default: the last component of --out).
    #[arg(long, env = "BALLTRAJ_TRAIN_VERSION")]
    pub version: Option<String>,
    /// Hold out the recordings of this cross-validation fold (shot_index.csv) and evaluate on them.
    #[arg(long, env = "BALLTRAJ_TRAIN_HOLD_OUT_FOLD")]
    pub hold_out_fold: Option<u32>,
    /// Hold out the recordings of this session (file name up to its first `_`) and evaluate on them;
    /// repeatable.
    #[arg(long, env = "BALLTRAJ_TRAIN_HOLD_OUT_SESSION", value_delimiter = ',')]
    pub hold_out_session: Vec<String>,
    /// A data set used only for the held-out evaluation (never trained on); repeatable.
    #[arg(long, env = "BALLTRAJ_TRAIN_EVAL_DATA", value_delimiter = ',')]
    pub eval_data: Vec<PathBuf>,
    /// Train on at most this many flights (a deterministic draw by --seed): the learning curve.
    #[arg(long, env = "BALLTRAJ_TRAIN_MAX_FLIGHTS")]
    pub max_flights: Option<usize>,
    /// Fewer usable training flights than this is an error.
    #[arg(long, default_value_t = 5, env = "BALLTRAJ_TRAIN_MIN_FLIGHTS")]
    pub min_flights: usize,
    /// Share of the training flights (whole flights) kept for early stopping and validation figures.
    #[arg(long, default_value_t = 0.2, env = "BALLTRAJ_TRAIN_VAL_FRACTION")]
    pub val_fraction: f64,
    /// Upper bound on epochs (early stopping usually ends sooner).
    #[arg(long, default_value_t = 300, env = "BALLTRAJ_TRAIN_EPOCHS")]
    pub epochs: usize,
    /// Early stopping patience, epochs.
    #[arg(long, default_value_t = 30, env = "BALLTRAJ_TRAIN_PATIENCE")]
    pub patience: usize,
    /// Hidden layer widths.
    #[arg(
        long,
        default_value = "64,64",
        value_delimiter = ',',
        env = "BALLTRAJ_TRAIN_HIDDEN"
    )]
    pub hidden: Vec<usize>,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3, env = "BALLTRAJ_TRAIN_LR")]
    pub learning_rate: f64,
    /// Augmented copies per training flight (rotation, translation, time shift, late start).
    #[arg(long, default_value_t = 3, env = "BALLTRAJ_TRAIN_COPIES")]
    pub copies: usize,
    /// Take a state every this many points (1: every prefix; raise it for 300 Hz data).
    #[arg(long, default_value_t = 1, env = "BALLTRAJ_TRAIN_STRIDE")]
    pub stride: usize,
    /// Tracking noise added to augmented copies, millimetres (0: none).
    #[arg(long, default_value_t = 0.0, env = "BALLTRAJ_TRAIN_NOISE_MM")]
    pub noise_mm: f64,
    /// Use this c_y2 (1/s) instead of calibrating it from the data.
    #[arg(long, env = "BALLTRAJ_TRAIN_C_Y2", allow_hyphen_values = true)]
    pub c_y2: Option<f64>,
    /// Use this c_z3 (m/s) instead of calibrating it from the data.
    #[arg(long, env = "BALLTRAJ_TRAIN_C_Z3", allow_hyphen_values = true)]
    pub c_z3: Option<f64>,
    /// Drop training states whose target is further than this many robust deviations from the median.
    #[arg(long, default_value_t = 8.0, env = "BALLTRAJ_TRAIN_OUTLIER_MADS")]
    pub outlier_mads: f64,
    /// Words for provenance.trained_on (default: names the data sets).
    #[arg(long, env = "BALLTRAJ_TRAIN_TRAINED_ON")]
    pub trained_on: Option<String>,
    /// ISO date recorded as provenance.created (default: today, UTC).
    #[arg(long, env = "BALLTRAJ_TRAIN_CREATED")]
    pub created: Option<String>,
    /// Write the held-out evaluation (all three methods) as JSON here.
    #[arg(long, env = "BALLTRAJ_TRAIN_EVAL_JSON")]
    pub eval_json: Option<PathBuf>,
    /// No progress bar.
    #[arg(long, env = "BALLTRAJ_TRAIN_QUIET")]
    pub quiet: bool,
}

/// Runs the subcommand; errors are printed, the exit code says whether it worked.
pub fn run(args: TrainArgs) -> ExitCode {
    match run_train(&args) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("balltraj-server train: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Today's date (UTC) as YYYY-MM-DD, from the system clock (civil-from-days, H. Hinnant's algorithm).
pub(crate) fn today() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let z = (secs / 86_400) as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

/// Held-out recordings, for the evaluation after training.
struct HeldOut {
    recordings: Vec<(Vec<balltraj_predictor::Point>, f64)>,
    names: Vec<String>,
}

/// Loads the data sets and splits them into training flights and held-out recordings. Returns the
/// warnings (recordings skipped, and why) as well.
/// What [`load`] read: training flights, held-out recordings, warnings, data set descriptions.
struct Loaded {
    flights: Vec<Flight>,
    held: HeldOut,
    warnings: Vec<String>,
    datasets: Vec<String>,
}

fn load(args: &TrainArgs) -> Result<Loaded, TrainError> {
    let mut flights = Vec::new();
    let mut held = HeldOut {
        recordings: Vec::new(),
        names: Vec::new(),
    };
    let mut warnings = Vec::new();
    let mut datasets = Vec::new();
    for dir in &args.data {
        let (info, recs) = data::load_dataset(dir)?;
        if let Some(bt) = &info.ball_type
            && bt != &args.ball
        {
            return Err(TrainError::Args(format!(
                "{} is a {bt} data set, not {}",
                dir.display(),
                args.ball
            )));
        }
        datasets.push(format!("{} ({} recordings)", info.name, recs.len()));
        for rec in recs {
            let held_out = args.hold_out_fold.is_some_and(|k| rec.fold == Some(k))
                || args.hold_out_session.iter().any(|s| s == rec.session());
            if held_out {
                held.names.push(format!("{}/{}", rec.dataset, rec.name));
                held.recordings.push((rec.points, rec.surface_z));
                continue;
            }
            match data::pre_bounce(&rec, balltraj_predictor::seed::MIN_POINTS + 4) {
                Ok(points) => flights.push(Flight {
                    id: format!("{}/{}", rec.dataset, rec.name),
                    points,
                    recording: rec.points,
                    surface_z: rec.surface_z,
                }),
                Err(e) => warnings.push(format!("skipped: {e}")),
            }
        }
    }
    for dir in &args.eval_data {
        let (info, recs) = data::load_dataset(dir)?;
        if let Some(bt) = &info.ball_type
            && bt != &args.ball
        {
            return Err(TrainError::Args(format!(
                "{} is a {bt} data set, not {}",
                dir.display(),
                args.ball
            )));
        }
        for rec in recs {
            held.names.push(format!("{}/{}", rec.dataset, rec.name));
            held.recordings.push((rec.points, rec.surface_z));
        }
    }
    if let Some(n) = args.max_flights
        && n < flights.len()
    {
        let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ 0x6d61_785f_666c_6967);
        let mut idx: Vec<usize> = (0..flights.len()).collect();
        idx.shuffle(&mut rng);
        let mut keep = idx[..n].to_vec();
        keep.sort_unstable();
        flights = keep.into_iter().map(|i| flights[i].clone()).collect();
    }
    Ok(Loaded {
        flights,
        held,
        warnings,
        datasets,
    })
}

fn bar(quiet: bool, len: u64, template: &str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template(template) {
        pb.set_style(style);
    }
    pb
}

/// The whole subcommand; returns the report (tests call this directly).
pub fn run_train(args: &TrainArgs) -> Result<TrainReport, TrainError> {
    if args.data.is_empty() {
        return Err(TrainError::Args("give at least one --data folder".into()));
    }
    let version = match &args.version {
        Some(v) => v.clone(),
        None => args
            .out
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .ok_or_else(|| {
                TrainError::Args(format!(
                    "cannot take a version from --out {}",
                    args.out.display()
                ))
            })?,
    };
    let Loaded {
        flights,
        held,
        warnings,
        datasets,
    } = load(args)?;
    for w in &warnings {
        eprintln!("balltraj-server train: {w}");
    }
    if flights.len() < args.min_flights {
        return Err(TrainError::TooFewFlights {
            usable: flights.len(),
            needed: args.min_flights,
            detail: if warnings.is_empty() {
                format!("{} held out", held.names.len())
            } else {
                format!(
                    "{} skipped (first: {}), {} held out",
                    warnings.len(),
                    warnings[0],
                    held.names.len()
                )
            },
        });
    }
    let mut opts = TrainOptions::new(&args.ball, &version, args.seed);
    opts.min_flights = args.min_flights;
    opts.val_fraction = args.val_fraction;
    opts.augment.copies = args.copies;
    opts.augment.stride = args.stride;
    opts.augment.noise_m = args.noise_mm * 1e-3;
    opts.mlp.max_epochs = args.epochs;
    opts.mlp.patience = args.patience;
    opts.mlp.hidden = args.hidden.clone();
    opts.mlp.learning_rate = args.learning_rate;
    opts.fixed_c_y2 = args.c_y2;
    opts.fixed_c_z3 = args.c_z3;
    opts.outlier_mads = args.outlier_mads;
    let mut held_parts = Vec::new();
    if let Some(k) = args.hold_out_fold {
        held_parts.push(format!("cv fold {k}"));
    }
    if !args.hold_out_session.is_empty() {
        held_parts.push(format!("sessions {}", args.hold_out_session.join(", ")));
    }
    if !args.eval_data.is_empty() {
        let dirs: Vec<String> = args
            .eval_data
            .iter()
            .map(|d| d.display().to_string())
            .collect();
        held_parts.push(format!("data sets {}", dirs.join(", ")));
    }
    let held_desc = if held.names.is_empty() {
        "none".to_string()
    } else {
        format!(
            "{} ({} recordings)",
            held_parts.join(" + "),
            held.names.len()
        )
    };
    opts.provenance = Provenance {
        trained_on: args
            .trained_on
            .clone()
            .unwrap_or_else(|| format!("recordings of {}", datasets.join(", "))),
        datasets: datasets.clone(),
        created: args.created.clone().unwrap_or_else(today),
        ..Provenance::default()
    };

    let samples_bar = bar(
        args.quiet,
        flights.len() as u64,
        "states  {bar:40} {pos}/{len} flights {msg}",
    );
    let mut epoch_bar: Option<ProgressBar> = None;
    let mut calibrated = String::new();
    let report = train(&flights, &opts, &mut |p| match p {
        Progress::Calibrated { c_y2, c_z3, drag_k } => {
            calibrated =
                format!("c_y2 = {c_y2:.4} 1/s, c_z3 = {c_z3:.3} m/s, drag_k = {drag_k:.5} 1/m");
            samples_bar.set_message(calibrated.clone());
        }
        Progress::Samples { done, .. } => samples_bar.set_position(done as u64),
        Progress::Epoch {
            epoch,
            max,
            train_mse,
            val_mse,
        } => {
            let pb = epoch_bar.get_or_insert_with(|| {
                samples_bar.finish();
                bar(args.quiet, max as u64, "epochs  {bar:40} {pos}/{len} {msg}")
            });
            pb.set_position(epoch as u64);
            pb.set_message(format!("train {train_mse:.4} val {val_mse:.4}"));
        }
        Progress::Evaluating => {
            if let Some(pb) = &epoch_bar {
                pb.finish();
            }
        }
    })?;
    let mut model = report.model.clone();
    model.provenance.notes = format!(
        "{} training flights + {} validation flights (whole flights, seed {}); held out for evaluation: \
         {held_desc}; {} training states ({} augmented copies per flight: rotation about the vertical, \
         translation, time shift, late start; noise {} mm), {} validation states ({} + {} states dropped as target outliers beyond {} MADs); MLP {:?} ReLU, Adam lr {}, \
         best epoch {} of {}; calibrated (pooled over the training flights): {calibrated}; {} skipped recordings.",
        report.train_flights.len(),
        report.val_flights.len(),
        args.seed,
        report.train_samples,
        args.copies,
        args.noise_mm,
        report.val_samples,
        report.outlier_states.0,
        report.outlier_states.1,
        args.outlier_mads,
        args.hidden,
        args.learning_rate,
        report.best_epoch,
        report.epochs_run,
        warnings.len(),
    );
    write_model(&args.out, &model)?;

    println!(
        "wrote {} ({} {})",
        args.out.display(),
        model.ball_type,
        model.version
    );
    println!("calibrated: {calibrated}");
    println!(
        "flights: {} train, {} validation; states: {} train, {} validation ({} states skipped, {:?} outliers dropped)",
        report.train_flights.len(),
        report.val_flights.len(),
        report.train_samples,
        report.val_samples,
        report.skipped_states,
        report.outlier_states
    );
    println!(
        "epochs: best {} of {}; target RMSE (c_x3, c_y4, c_z4) m: {:.4?}",
        report.best_epoch, report.epochs_run, report.target_rmse
    );
    println!(
        "validation flights (seed Sec. 5.2 horizontal error):\n{}",
        eval::markdown_table(&report.val_accuracy)
    );
    if !held.recordings.is_empty() {
        let recs: Vec<(&[balltraj_predictor::Point], f64)> = held
            .recordings
            .iter()
            .map(|(p, z)| (p.as_slice(), *z))
            .collect();
        let results: Vec<MethodAccuracy> = [Method::SeedMlp, Method::SeedFit, Method::Physics]
            .iter()
            .map(|&m| eval::evaluate(&model, &recs, m))
            .collect();
        println!(
            "held out ({held_desc}, never trained on):\n{}",
            eval::markdown_table(&results)
        );
        if let Some(path) = &args.eval_json {
            let json = serde_json::json!({
                "ball_type": model.ball_type,
                "version": model.version,
                "held_out": held_desc,
                "train_flights": report.train_flights.len(),
                "evaluation": "in-process, balltraj_client::accuracy (seed Sec. 5.2)",
                "methods": results.iter().map(|r| serde_json::json!({
                    "method": r.method.as_str(),
                    "flights": r.accuracy.flights,
                    "no_bounce": r.accuracy.no_bounce,
                    "accuracy": r.rows,
                    // Raw horizontal errors per remaining time, metres (to pool folds).
                    "horizontal_errors_m": r.accuracy.buckets.iter().zip(balltraj_client::accuracy::REMAINING_MS)
                        .map(|(b, ms)| serde_json::json!({"remaining_ms": ms, "errors": b.horizontal}))
                        .collect::<Vec<_>>(),
                })).collect::<Vec<_>>(),
            });
            let text = serde_json::to_string_pretty(&json).map_err(|e| TrainError::Io {
                path: path.clone(),
                reason: e.to_string(),
            })?;
            std::fs::write(path, text).map_err(|e| TrainError::Io {
                path: path.clone(),
                reason: e.to_string(),
            })?;
        }
    }
    Ok(report)
}

/// Writes `model.toml` and `weights.safetensors` into `out` (the registry's layout).
pub fn write_model(
    out: &Path,
    model: &balltraj_predictor::model::SeedModel,
) -> Result<(), TrainError> {
    let (toml, weights) = model
        .to_parts()
        .map_err(|e| TrainError::Model(e.to_string()))?;
    let io = |path: PathBuf| {
        move |e: std::io::Error| TrainError::Io {
            path,
            reason: e.to_string(),
        }
    };
    std::fs::create_dir_all(out).map_err(io(out.to_path_buf()))?;
    std::fs::write(out.join("model.toml"), toml).map_err(io(out.join("model.toml")))?;
    std::fs::write(out.join("weights.safetensors"), weights)
        .map_err(io(out.join("weights.safetensors")))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn today_is_an_iso_date() {
        let d = today();
        assert_eq!(d.len(), 10, "{d}");
        assert!(d.starts_with("20"), "{d}");
        assert_eq!(&d[4..5], "-");
    }
}
