//! `balltraj`: replay recorded camera data against a server, simulate recordings, check a server's
//! health and list its models. Exit codes for scripts: 0 success, 1 the server answered but not as
//! hoped (not serving, no models, stream failures), 2 could not run (bad arguments, unreachable server,
//! unreadable data).
#![forbid(unsafe_code)]

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use balltraj_client::rebound_correction::StageKey;
use balltraj_client::recording::{self, LengthUnit, TimeUnit, Units};
use balltraj_client::replay::{self, ReplayOptions, Speed};
use balltraj_client::simulate::{self, SimulateOptions};
use balltraj_client::{BalltrajClient, ConnectOptions, plot};
use balltraj_proto::v1;
use clap::{Args, Parser, Subcommand, ValueEnum};

#[derive(Debug, Parser)]
#[command(
    name = "balltraj",
    version,
    about = "Replay recorded ball flights against a balltraj server, and simulate flights"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Args, Clone)]
struct ServerArgs {
    /// The server's gRPC endpoint.
    #[arg(
        long,
        env = "BALLTRAJ_SERVER",
        default_value = "http://127.0.0.1:50051"
    )]
    server: String,
    /// Limit of one connection attempt, seconds (a dead host should fail fast in scripts).
    #[arg(long, env = "BALLTRAJ_CONNECT_TIMEOUT_S", default_value_t = 5.0)]
    connect_timeout_s: f64,
    /// Extra connection attempts with exponential backoff (a server that is still starting).
    #[arg(long, env = "BALLTRAJ_CONNECT_RETRIES", default_value_t = 3)]
    retries: u32,
}

impl ServerArgs {
    fn connect_options(&self) -> Result<ConnectOptions, String> {
        if !(self.connect_timeout_s.is_finite()
            && self.connect_timeout_s > 0.0
            && self.connect_timeout_s < 3600.0)
        {
            return Err(format!(
                "--connect-timeout-s {} must be within (0, 3600)",
                self.connect_timeout_s
            ));
        }
        Ok(ConnectOptions {
            connect_timeout: Duration::from_secs_f64(self.connect_timeout_s),
            retries: self.retries,
            ..ConnectOptions::default()
        })
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum StageByArg {
    /// By the trajectory's number of points.
    Points,
    /// By the observed duration (latest point's time minus the first's).
    Duration,
}

impl From<StageByArg> for StageKey {
    fn from(a: StageByArg) -> Self {
        match a {
            StageByArg::Points => StageKey::Points,
            StageByArg::Duration => StageKey::Duration,
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum MethodArg {
    /// Each look-ahead from the method most accurate there on the model's training flights (the
    /// server default).
    Auto,
    /// The seed paper's method (MLP constants, error correction).
    #[value(alias = "seed-mlp")]
    Seed,
    /// The seed's closed forms with all nine constants fitted, no MLP.
    #[value(name = "seed_free", alias = "seed-fit")]
    SeedFree,
    /// Drag + Magnus fitted by Levenberg-Marquardt.
    Physics,
    /// Constant acceleration: a least-squares parabola per axis over the latest points.
    Parabola,
}

/// The method a request asks for (Unspecified: the server's default).
fn wire_method(m: Option<MethodArg>) -> v1::Method {
    match m {
        None => v1::Method::Unspecified,
        Some(MethodArg::Auto) => v1::Method::Auto,
        Some(MethodArg::Seed) => v1::Method::SeedMlp,
        Some(MethodArg::SeedFree) => v1::Method::SeedFit,
        Some(MethodArg::Physics) => v1::Method::Physics,
        Some(MethodArg::Parabola) => v1::Method::Parabola,
    }
}

impl From<MethodArg> for balltraj_predictor::Method {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Auto => Self::Auto,
            MethodArg::Seed => Self::SeedMlp,
            MethodArg::SeedFree => Self::SeedFit,
            MethodArg::Physics => Self::Physics,
            MethodArg::Parabola => Self::Parabola,
        }
    }
}

#[derive(Debug, Args)]
struct PredictArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// The recording: a CSV with columns t, x, y, z (any order, other columns ignored), as replay
    /// reads them.
    #[arg(long)]
    file: PathBuf,
    /// Ball type (registry key).
    #[arg(long)]
    ball: String,
    /// Send only the first N points (what the vision system had seen by then); all when unset.
    #[arg(long)]
    observe: Option<usize>,
    /// Prediction method; the server's default when unset.
    #[arg(long, value_enum)]
    method: Option<MethodArg>,
    /// Unit of the recording's t column.
    #[arg(long, default_value = "s")]
    time_unit: TimeUnit,
    /// Unit of the recording's x, y, z columns.
    #[arg(long, default_value = "m")]
    length_unit: LengthUnit,
    /// A plane whose crossing by the predicted flight to report (repeatable, at most 8):
    /// `X,Y,Z,NX,NY,NZ[,before|after|any][,either]`, a point on the plane and its normal (world
    /// frame, metres), the part of the flight (default any: the first crossing wherever it is) and
    /// whether a crossing against the normal counts too. `0,0,0.25,0,0,1,after`: the rise through
    /// 0.25 m after the bounce.
    #[arg(long = "intercept", value_parser = balltraj_client::one_shot::parse_intercept, allow_hyphen_values = true)]
    intercepts: Vec<v1::InterceptPlane>,
    /// Print one JSON object instead of the human lines.
    #[arg(long)]
    json: bool,
    /// The kind of surface the ball bounces on (`PredictionOptions.surface_kind`, one the model
    /// names: `balltraj models` lists them); unset: the model's own.
    #[arg(long)]
    surface_kind: Option<String>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Streams every recording of a data set as one trajectory and reports latency and accuracy.
    Replay(ReplayArgs),
    /// Writes synthetic recordings from the flight physics (a data set replay and the trainer read).
    Simulate(SimulateArgs),
    /// The gRPC health check: exit 0 when serving, 1 when not, 2 when unreachable.
    Health {
        #[command(flatten)]
        server: ServerArgs,
        /// Service name to check; empty is the server as a whole.
        #[arg(long, default_value = "")]
        service: String,
    },
    /// The published table-tennis comparison (tt-aarinkhadpe): 5-fold error at the post-bounce
    /// crossing of z = 0.25 m from each shot's first 20 frames. In process, no server needed.
    Crossing(CrossingArgs),
    /// Writes a model's `[auto]` priors from its training flights: streams every flight through
    /// seed, seed_free, physics and parabola in process (as a server session does), takes the median
    /// errors per look-ahead, and chooses physics_margin by leave-one-group-out cross-validation.
    CalibrateAuto(CalibrateAutoArgs),
    /// Learns the served bounce's linear bounce map ([bounce.map]) from training shots of
    /// tt-aarinkhadpe: the served chain's contact states (the model's method on each shot's first
    /// --observe points, in process) against the rebounds fitted to the observed post-bounce frames.
    /// Prints the map; --write puts it into the model's model.toml.
    BounceMap(BounceMapArgs),
    /// Learns the served bounce's correction of the rebound velocity ([rebound_correction]) from
    /// training shots of tt-aarinkhadpe: kernel ridge from the served chain's bounce (the model's
    /// method on each shot's first --observe points, in process) to the rebound-velocity change
    /// that puts its crossing of --crossing-z on the published one; settings by leave-one-fold-out
    /// CV. Prints the table; --write puts it into the model's model.toml.
    ReboundCorrection(ReboundCorrectionArgs),
    /// Learns the stated spread after the bounce ([bounce] rebound_fit_scale and
    /// rebound_velocity_std) of a model without correction stages from recordings that bounce (the
    /// simulated balls' training flights): each recording's first --observe points served in
    /// process, the horizontal error of its rising crossing of --crossing-z against the recorded
    /// one, in the spread the physics fit states there. Prints the fit; --write puts it into the
    /// model's model.toml.
    ReboundSpread(ReboundSpreadArgs),
    /// Fits a kind of surface's restitution and friction ([surfaces.<kind>] of model.toml) to the
    /// first bounces of recordings made on it (a clay court, a floor): each bounce observed from
    /// the frames either side of its lowest point, the plane through the contacts, the model's
    /// ball's physical impulse (no spin in) fitted to the velocities in and out. Prints the fit;
    /// --write puts the table into the model's model.toml. Served by
    /// PredictionOptions.surface_kind or a court's `kind`.
    BounceSurface(BounceSurfaceArgs),
    /// The served chain on the published table-tennis comparison (tt-aarinkhadpe) by
    /// cross-validation over its folds: for each fold, the model's table plane, physics priors,
    /// bounce map and rebound correction refitted on the other folds, then that fold's shots served
    /// in process (first --observe points) and scored at their rising crossing of --crossing-z.
    ServedCrossingCv(ServedCrossingCvArgs),
    /// One-shot prediction (the unary Predict) from one recording file: the landing and the time to
    /// it, the second landing after the bounce, and how many points the server left out as false
    /// detections. Exit 0 with a landing, 1 without one, 2 on an error (refused, unreachable).
    Predict(PredictArgs),
    /// Lists the loaded models: exit 0 when at least one is loaded, 1 when none, 2 when unreachable.
    Models {
        #[command(flatten)]
        server: ServerArgs,
        /// Print the models as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Makes the server re-read its registry now (as SIGHUP does: a new model directory, say one
    /// written by `balltraj-server physics-model`, serves new trajectories): prints the models
    /// loaded and each directory refused. Exit 0, 1 when some directory was refused (the others
    /// serve), 2 when the reload failed (the models loaded before serve on) or the server is
    /// unreachable.
    Reload {
        #[command(flatten)]
        server: ServerArgs,
        /// Print the models and the refusals as JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Debug, Args)]
struct ReplayArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// Data set directory (with recordings/ or CSVs directly; optional dataset.toml, surface.csv).
    #[arg(long, env = "BALLTRAJ_DATA")]
    data: PathBuf,
    /// Ball type (registry key); overrides the data set's ball_type.
    #[arg(long)]
    ball: Option<String>,
    /// Concurrent courts, one Track stream each, sharing the recordings out.
    #[arg(long, default_value_t = 1)]
    courts: usize,
    /// real (recorded timing), max (next point when the previous is answered) or a speed-up factor.
    #[arg(long, default_value = "real")]
    speed: Speed,
    /// Print one JSON object instead of the human report (no progress bar).
    #[arg(long)]
    json: bool,
    /// Write SVG plots (error vs remaining time, a few flights in side and top view, with each
    /// landing's stated 90 % ellipse in the top view where it states one) into this folder.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Prediction method: auto (the server default), seed (the paper), seed_free (all nine constants
    /// fitted) or physics (drag + Magnus fit).
    #[arg(long, value_enum)]
    method: Option<MethodArg>,
    /// accuracy: the remaining times scored, milliseconds before the last pre-bounce point, comma
    /// separated (each 1 to 60000; long flights: e.g. 2000,1500,1000,800,600,400,300,200,100,50).
    #[arg(long, value_delimiter = ',', default_values_t = balltraj_client::accuracy::REMAINING_MS)]
    remaining_ms: Vec<u32>,
    /// accuracy: std of each coordinate of the recorded points, mm (the recording's noise; e.g. 2
    /// for `balltraj simulate` output), for the coverage of the stated landing uncertainty; 0 takes
    /// the recorded last pre-bounce point as the exact truth.
    #[arg(long, default_value_t = 0.0)]
    truth_noise_mm: f64,
    /// Unit of the recordings' t column.
    #[arg(long, default_value = "s")]
    time_unit: TimeUnit,
    /// Unit of the recordings' x, y, z columns.
    #[arg(long, default_value = "m")]
    length_unit: LengthUnit,
    /// What to measure: accuracy (every point streamed, seed Sec. 5.2 landing metric and latency) or
    /// bounce-crossing (only the first --observe points of each recording; the prediction after the
    /// last is followed through its bounce to where it rises through --crossing-z and compared in 3D
    /// with the recording: `bounce_crossing {n, median_m, p90_m, missing}` in the JSON).
    #[arg(long, value_enum, default_value_t = ProtocolArg::Accuracy)]
    protocol: ProtocolArg,
    /// bounce-crossing: points sent of each recording.
    #[arg(long, default_value_t = 20)]
    observe: usize,
    /// bounce-crossing: the height (world z, metres) whose rising crossing after the bounce is scored.
    #[arg(long, default_value_t = 0.25)]
    crossing_z: f64,
    /// bounce-crossing: the surface each trajectory names: "z0,slope_x,slope_y" (the ball centre's
    /// contact plane, metres, for every recording), "dataset" (the level plane at each recording's
    /// surface height), or unset: the server's (the court's, else the model's default surface).
    #[arg(long)]
    surface: Option<String>,
    /// accuracy: a plane every trajectory asks the server to intercept, scored at each remaining
    /// time before the recorded ball crosses it (3D error of the crossing, its time, the stated
    /// spread's coverage; `intercepts` in the JSON). Repeatable, at most 8; the syntax of `balltraj
    /// predict --intercept`: `X,Y,Z,NX,NY,NZ[,before|after|any][,either]`. Remaining times whose
    /// point is at or after the recorded first bounce are not asked.
    #[arg(long = "intercept", value_parser = balltraj_client::one_shot::parse_intercept, allow_hyphen_values = true)]
    intercepts: Vec<v1::InterceptPlane>,
    /// The kind of surface every trajectory bounces on (`PredictionOptions.surface_kind`, one the
    /// model names: `balltraj models` lists them); unset: the court's or the model's own.
    #[arg(long)]
    surface_kind: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ProtocolArg {
    Accuracy,
    #[value(name = "bounce-crossing")]
    BounceCrossing,
    /// Every point streamed as for accuracy, but the trajectories bounce on the real surface (no
    /// landing height sent; `--surface`, else the server's) and only the `--intercept` planes are
    /// scored.
    Intercept,
}

/// `--surface` of the bounce-crossing and intercept protocols.
fn surface_choice(
    text: Option<&str>,
) -> Result<balltraj_client::bounce_crossing::SurfaceChoice, String> {
    use balltraj_client::bounce_crossing::SurfaceChoice;
    match text {
        None => Ok(SurfaceChoice::Server),
        Some("dataset") => Ok(SurfaceChoice::Dataset),
        Some(text) => parse_surface(text).map(SurfaceChoice::Plane),
    }
}

fn parse_surface(text: &str) -> Result<v1::Surface, String> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let numbers: Result<Vec<f64>, _> = parts.iter().map(|p| p.parse::<f64>()).collect();
    match numbers.as_deref() {
        Ok([z0, slope_x, slope_y]) => Ok(v1::Surface {
            z0: *z0,
            slope_x: *slope_x,
            slope_y: *slope_y,
        }),
        _ => Err(format!(
            "--surface `{text}` is not three numbers z0,slope_x,slope_y"
        )),
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ObjectiveArg {
    Crossing,
    Rebound,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum AeroObjectiveArg {
    Crossing,
    Landing,
}

#[derive(Debug, Args)]
struct CrossingArgs {
    /// The tt-aarinkhadpe data set directory (shot_index.csv, crossing_errors.csv, recordings/).
    #[arg(long, env = "BALLTRAJ_DATA")]
    data: PathBuf,
    /// A trained table-tennis model directory (model.toml + weights.safetensors) to score seed-mlp;
    /// default: the newest version under models/table_tennis/ when there is one.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Observation window, frames from each shot's start (the published comparison uses 20).
    #[arg(long, default_value_t = 20)]
    frames: usize,
    /// Use the catalogue's restitution and friction instead of fitting them on the training folds.
    #[arg(long)]
    catalogue_bounce: bool,
    /// What each method's restitution and friction are fitted to: its own training contacts'
    /// crossing error (crossing), or the observed rebound velocities shared by all (rebound).
    #[arg(long, value_enum, default_value = "crossing")]
    bounce_objective: ObjectiveArg,
    /// What ballistic-fit's drag and extra acceleration are fitted to: the training crossing error
    /// (crossing) or the landing distance (landing).
    #[arg(long, value_enum, default_value = "crossing")]
    aero_objective: AeroObjectiveArg,
    /// Print one JSON object (with every shot's errors) instead of the table.
    #[arg(long)]
    json: bool,
    /// Run only the spin chain's rows (skip the earlier chains and their slow grid fits).
    #[arg(long)]
    spin_only: bool,
}

#[derive(Debug, Args)]
struct CalibrateAutoArgs {
    /// Model directory (model.toml, weights.safetensors), e.g. models/table_tennis/1.
    #[arg(long)]
    model: PathBuf,
    /// Data set directory of the model's training flights (never its held-out test flights).
    #[arg(long)]
    data: PathBuf,
    /// CSV naming each recording's cross-validation group: a shot_id (or recording, or name) column
    /// and --fold-column (tt-aarinkhadpe's shot_index.csv). Recordings it does not name are an error.
    #[arg(long, conflicts_with = "group_by")]
    folds: Option<PathBuf>,
    /// Column of --folds holding the group.
    #[arg(long, default_value = "cv_fold")]
    fold_column: String,
    /// Group recordings by this file-name prefix and the digits after it (`session`: session3_b0.csv
    /// is in group session3).
    #[arg(long)]
    group_by: Option<String>,
    /// Candidate physics margins for the cross-validation, comma separated, each in (0, 1].
    #[arg(long, value_delimiter = ',', default_values_t = balltraj_client::calibrate_auto::DEFAULT_MARGINS)]
    margins: Vec<f64>,
    /// Write the `[auto]` table into the model's model.toml (the rest of the file is kept as is);
    /// with --physics-priors, the priors into its [constants] instead.
    #[arg(long, conflicts_with = "physics_grid")]
    write: bool,
    /// Instead of `[auto]`: score the physics method on the flights for every combination of these
    /// `[constants]` values (KEY=V1,V2,...; keys drag_k, drag_prior_std, magnus_prior_std,
    /// position_std, physics_window, launch_frames, launch_frame_weight; repeatable) against the model's own, with a leave-one-group-out check (needs
    /// --folds or --group-by). Report only.
    #[arg(long, value_name = "KEY=V1,V2,...")]
    physics_grid: Vec<String>,
    /// Instead of `[auto]`: the physics priors of `[constants]` (Magnus mean and spread, drag mean
    /// and spread) from fits of each flight's whole pre-bounce part, in the frame's gravity. With
    /// --write they replace those four keys of <model>/model.toml's [constants] (the rest of the
    /// file is kept); otherwise report only.
    #[arg(long, conflicts_with_all = ["physics_grid"])]
    physics_priors: bool,
    /// Instead of `[auto]`: how often the physics method's stated landing uncertainty covers its
    /// errors on the flights, and the `uncertainty_scale` of `[constants]` that puts half of them
    /// inside the stated 50 % ellipse (with --folds or --group-by, each group checked with the scale
    /// of the others). With --write the scale replaces that key of <model>/model.toml; otherwise
    /// report only.
    #[arg(long, conflicts_with_all = ["physics_grid", "physics_priors", "seed_models"])]
    uncertainty: bool,
    /// With --uncertainty: the coverage to calibrate, the fraction of landings inside the stated
    /// ellipse of that level (0.9: the 90 % ellipse holds 90 % of them).
    #[arg(long, default_value_t = 0.9, requires = "uncertainty")]
    coverage: f64,
    /// With --uncertainty: std of each coordinate of the recorded points, mm (the recordings'
    /// noise: 2 for `balltraj simulate` output), which the recorded truth is off the ball by.
    #[arg(long, default_value_t = 0.0, requires = "uncertainty")]
    truth_noise_mm: f64,
    /// With --uncertainty: also score each flight's crossings, on the way down, of the planes these
    /// fractions of the way from its landing up to its apex (each in (0, 1); comma-separated), so
    /// that the spread is calibrated where a catch or a strike may be asked, not at the landing only.
    #[arg(long, value_delimiter = ',', requires = "uncertainty")]
    plane_fractions: Vec<f64>,
    /// With --uncertainty: fit `model_error_accel` too (the model error term of the stated
    /// spreads: an unmodelled constant acceleration), the value of a grid whose coverage is nearest
    /// the asked one at every remaining time and plane; with --write it is written beside the scale.
    #[arg(long, requires = "uncertainty")]
    model_error: bool,
    /// With --uncertainty: also score each flight's crossings after its first bounce, on the way
    /// up, of the planes these fractions of the way from the bounce up to the highest point after
    /// it (comma-separated, each in (0, 1)), and where a recording holds a second bounce, its
    /// landing and --plane-fractions planes down to it; they calibrate
    /// `uncertainty_scale_after_bounce`, the scale of the fits of the flight after a bounce.
    #[arg(long, value_delimiter = ',', requires = "uncertainty")]
    after_bounce_fractions: Vec<f64>,
    /// With --uncertainty: fit the stated crossing time's spread too, on the crossings before
    /// the bounce (`time_uncertainty_scale`, a factor on the fit's time std, and
    /// `time_model_error`, a part proportional to the time ahead, the value of a grid whose time
    /// coverage is nearest the asked one at every remaining time and plane); with --write both are
    /// written beside the scale. Without it the model's are kept.
    #[arg(long, requires = "uncertainty")]
    time_spread: bool,
    /// Cross-fitting: a folder holding, per group (a subfolder named as the group: `0`, `session3`),
    /// a model directory whose seed MLP was trained without that group's flights (`balltraj-server
    /// train` on the other groups). The seed's priors and the cross-validation then score each
    /// flight with an MLP that did not see it.
    #[arg(long)]
    seed_models: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
    /// Unit of the recordings' t column.
    #[arg(long, default_value = "s")]
    time_unit: TimeUnit,
    /// Unit of the recordings' x, y, z columns.
    #[arg(long, default_value = "m")]
    length_unit: LengthUnit,
}

#[derive(Debug, Args)]
struct BounceMapArgs {
    /// The tt-aarinkhadpe data set directory (shot_index.csv, crossing_errors.csv, recordings/).
    #[arg(long, env = "BALLTRAJ_DATA")]
    data: PathBuf,
    /// The table-tennis model directory whose [bounce] is served (its physical bounce gives the
    /// contact states; its surface and method are used as served).
    #[arg(long, default_value = "models/table_tennis/1")]
    model: PathBuf,
    /// The folds to learn from, comma-separated: the model's training folds only.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,3")]
    folds: Vec<usize>,
    /// Points of each shot the prediction sees (the served protocol's --observe).
    #[arg(long, default_value_t = 20)]
    observe: usize,
    /// Ridge penalty on the standardised inputs.
    #[arg(long, default_value_t = 1e-3)]
    lambda: f64,
    /// The method whose prediction gives the contact state.
    #[arg(long, value_enum, default_value = "physics")]
    method: MethodArg,
    /// Write the map into <model>/model.toml (replacing its [bounce.map]); otherwise only print it.
    #[arg(long)]
    write: bool,
    /// Print the report as JSON instead of the TOML table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct ReboundCorrectionArgs {
    /// The tt-aarinkhadpe data set directory (shot_index.csv, crossing_errors.csv, recordings/).
    #[arg(long, env = "BALLTRAJ_DATA")]
    data: PathBuf,
    /// The table-tennis model directory whose [bounce] (with its map and surface) is served; its
    /// own [rebound_correction], if any, is ignored while learning.
    #[arg(long, default_value = "models/table_tennis/1")]
    model: PathBuf,
    /// The folds to learn from, comma-separated: the model's training folds only.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,3")]
    folds: Vec<usize>,
    /// Points of each shot the prediction sees (the served protocol's --observe).
    #[arg(long, default_value_t = 20)]
    observe: usize,
    /// More numbers of points (comma-separated), each learned as a correction of its own for the
    /// updates with about as many points: a session predicts at every point, and a correction
    /// learned at 20 points alone is wrong at 40. Written as [[rebound_correction]]
    /// tables with the updates each serves (--stage-by).
    #[arg(long, value_delimiter = ',')]
    stages: Vec<usize>,
    /// How the stages divide a session's updates: by its number of points (bounds halfway between
    /// the stages' counts; what the pre-bounce fit's error depends on) or by observed duration
    /// (bounds at the geometric means of the stages' median durations; a 20-point update across
    /// dropped frames then takes a later stage).
    #[arg(long, value_enum, default_value = "points")]
    stage_by: StageByArg,
    /// Also learn each correction from the training shots' updates this many points either side
    /// of its count (the cross-validation still scores the count's own updates): a stage serves a
    /// range of counts, and more looks at each shot average over the fit's noise.
    #[arg(long, default_value_t = 0)]
    neighbours: usize,
    /// Height whose rising crossing after the bounce is corrected (the protocol's --crossing-z).
    #[arg(long, default_value_t = 0.25)]
    crossing_z: f64,
    /// The method whose served prediction is corrected.
    #[arg(long, value_enum, default_value = "physics")]
    method: MethodArg,
    /// Learn only the rebound velocity's horizontal correction, not the crossing time's (the
    /// tables before the twenty-fourth stop).
    #[arg(long)]
    no_time: bool,
    /// Relearn only the stated spread after the bounce (fit_scale, residual_std) of the model's own
    /// correction stages, keeping their kernels (and so the served predictions): one setting per
    /// stage (--observe and --stages, in order of points), each the one its table's comment names,
    /// as length:linear:lambda:robust|plain:clip (e.g. 0.5:1:0.1:robust:inf). For when the spread
    /// the physics fit states going into the bounce has changed (uncertainty_scale,
    /// model_error_accel). --write replaces only those lines.
    #[arg(long, value_delimiter = ',')]
    spreads_only: Vec<balltraj_client::rebound_correction::Setting>,
    /// Write the table into <model>/model.toml (replacing its [rebound_correction]); otherwise only
    /// print it. Nothing is written when no setting beats the uncorrected chain in the CV.
    #[arg(long)]
    write: bool,
    /// Print the report (every setting's CV score) as JSON instead of the TOML table.
    #[arg(long)]
    json: bool,
}

/// The units of a data set's recordings.
#[derive(Debug, Args)]
struct UnitArgs {
    /// Time unit of the recordings' t column.
    #[arg(long, value_enum, default_value = "s")]
    time_unit: recording::TimeUnit,
    /// Length unit of the recordings' x, y, z columns.
    #[arg(long, value_enum, default_value = "m")]
    length_unit: recording::LengthUnit,
}

impl UnitArgs {
    fn units(&self) -> Units {
        Units {
            time: self.time_unit,
            length: self.length_unit,
        }
    }
}

#[derive(Debug, Args)]
struct BounceSurfaceArgs {
    /// A folder of recordings whose first bounce is on that kind of surface.
    #[arg(long, env = "BALLTRAJ_DATA")]
    data: PathBuf,
    /// The model directory of the ball (it needs a [bounce]).
    #[arg(long)]
    model: PathBuf,
    /// The kind's name: 1 to 64 characters of a-z, 0-9, _ and -.
    #[arg(long)]
    kind: String,
    /// Frames fitted on each side of a bounce's lowest point.
    #[arg(long, default_value_t = 10)]
    window: usize,
    #[command(flatten)]
    units: UnitArgs,
    /// Write [surfaces.<kind>] into <model>/model.toml.
    #[arg(long)]
    write: bool,
    /// Print the fit as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct ReboundSpreadArgs {
    /// A folder of recordings that bounce (dataset.toml and recordings/): the model's training
    /// flights, never its held-out ones.
    #[arg(long, env = "BALLTRAJ_DATA")]
    data: PathBuf,
    /// The model directory whose [bounce] is served (it must have no [[rebound_correction]]).
    #[arg(long)]
    model: PathBuf,
    /// Numbers of points each recording is observed with, comma-separated; the updates of every
    /// count are pooled into one spread.
    #[arg(long, value_delimiter = ',', default_value = "40,60,80,100")]
    observe: Vec<usize>,
    /// Height whose rising crossing after the bounce is scored.
    #[arg(long, default_value_t = 0.25)]
    crossing_z: f64,
    /// The method served.
    #[arg(long, value_enum, default_value = "auto")]
    method: MethodArg,
    /// The recordings' own position noise per axis, mm (the simulator's: 2), added to each
    /// error's covariance.
    #[arg(long, default_value_t = 2.0)]
    truth_noise_mm: f64,
    #[command(flatten)]
    units: UnitArgs,
    /// Write rebound_fit_scale, rebound_velocity_std and rebound_time_spread_scale into <model>/model.toml's [bounce].
    #[arg(long)]
    write: bool,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct ServedCrossingCvArgs {
    /// The tt-aarinkhadpe data set directory (shot_index.csv, crossing_errors.csv, recordings/,
    /// dataset.toml for surface_z).
    #[arg(long, env = "BALLTRAJ_DATA")]
    data: PathBuf,
    /// The base model directory (its [bounce] and constants; what is learned is refitted per fold).
    #[arg(long, default_value = "models/table_tennis/1")]
    model: PathBuf,
    /// Points of each shot the prediction sees (the learned parts are learned from these too).
    #[arg(long, default_value_t = 20)]
    observe: usize,
    /// Score the test shots after this many points instead (the parts still learned at --observe):
    /// a session predicts at every point, so this checks later updates. Test shots that bounce
    /// within these points are left out and counted.
    #[arg(long)]
    score_observe: Option<usize>,
    /// Height whose rising crossing after the bounce is scored.
    #[arg(long, default_value_t = 0.25)]
    crossing_z: f64,
    /// The method scored (and that the map and the correction are learned on).
    #[arg(long, value_enum, default_value = "physics")]
    method: MethodArg,
    /// Leave the rebound correction out (the chain before it).
    #[arg(long)]
    no_correction: bool,
    /// Learn the rebound correction without its crossing time part (`balltraj rebound-correction
    /// --no-time`).
    #[arg(long)]
    no_time_correction: bool,
    /// Learn the bounce map and the correction on this method's chain (default: --method's): how
    /// a model learned on physics serves auto.
    #[arg(long, value_enum)]
    learn_method: Option<MethodArg>,
    /// More numbers of points the correction is learned at, each its own correction
    /// (comma-separated; `balltraj rebound-correction --stages`).
    #[arg(long, value_delimiter = ',')]
    correction_stages: Vec<usize>,
    /// How the stages divide the updates (`balltraj rebound-correction --stage-by`).
    #[arg(long, value_enum, default_value = "points")]
    correction_stage_by: StageByArg,
    /// Learn the correction also from updates this many points either side of each count
    /// (`balltraj rebound-correction --neighbours`).
    #[arg(long, default_value_t = 0)]
    correction_neighbours: usize,
    /// Print the report (with every shot's error) as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct SimulateArgs {
    /// badminton, table_tennis, tennis, pickleball, volleyball or throw.
    #[arg(long)]
    ball: String,
    /// Number of recordings.
    #[arg(long)]
    count: usize,
    /// Output data set directory (recordings/, dataset.toml, shots.csv).
    #[arg(long)]
    out: PathBuf,
    /// Random seed: the same seed gives the same files.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera frame rate, Hz.
    #[arg(long, default_value_t = 200.0)]
    rate: f64,
    /// Camera noise, standard deviation per coordinate, millimetres.
    #[arg(long, default_value_t = 2.0)]
    noise_mm: f64,
    /// Probability that a frame is dropped.
    #[arg(long, default_value_t = 0.01)]
    drop_prob: f64,
    /// Seconds each recording goes on after the first contact, ending at the second contact at
    /// the latest (default: the sport's own 0.15-0.3 s of the rise after the bounce). Longer runs
    /// give the second landing a truth (`replay --protocol bounce-crossing` scores it).
    #[arg(long)]
    after_contact_s: Option<f64>,
    /// Bounce on another kind of surface of the catalogue's (tennis: clay, grass) instead of the
    /// ball's own.
    #[arg(long)]
    surface_kind: Option<String>,
}

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Replay(args) => run_replay(args).await,
        Command::Simulate(args) => run_simulate(args),
        Command::Crossing(args) => run_crossing(args),
        Command::CalibrateAuto(args) => run_calibrate_auto(args),
        Command::BounceMap(args) => run_bounce_map(args),
        Command::ReboundCorrection(args) => run_rebound_correction(args),
        Command::ReboundSpread(args) => run_rebound_spread(args),
        Command::BounceSurface(args) => run_bounce_surface(args),
        Command::ServedCrossingCv(args) => run_served_crossing_cv(args),
        Command::Health { server, service } => run_health(server, service).await,
        Command::Predict(args) => run_predict(args).await,
        Command::Models { server, json } => run_models(server, json).await,
        Command::Reload { server, json } => run_reload(server, json).await,
    }
}

/// `--truth-noise-mm`, checked (finite, 0 to 1000 mm).
fn checked_truth_noise_mm(mm: f64) -> Result<f64, String> {
    if mm.is_finite() && (0.0..=1000.0).contains(&mm) {
        Ok(mm)
    } else {
        Err(format!(
            "--truth-noise-mm {mm} must be finite, from 0 to 1000 mm"
        ))
    }
}

/// Loads the data set at `dir` whole: a learner refuses to `what` on part of the data, and says
/// which recordings did not load.
fn load_whole_dataset(
    dir: &std::path::Path,
    units: Units,
    what: &str,
) -> Result<recording::Dataset, String> {
    let dataset = recording::load_dataset(dir, units).map_err(|e| e.to_string())?;
    if dataset.files_failed() > 0 {
        for e in dataset.failures() {
            eprintln!("balltraj: {e}");
        }
        return Err(format!(
            "{} recordings of {} did not load: not {what} on part of the data",
            dataset.files_failed(),
            dir.display()
        ));
    }
    Ok(dataset)
}

fn fail(msg: impl std::fmt::Display) -> ExitCode {
    eprintln!("balltraj: {msg}");
    ExitCode::from(2)
}

async fn run_replay(args: ReplayArgs) -> ExitCode {
    let connect = match args.server.connect_options() {
        Ok(c) => c,
        Err(e) => return fail(e),
    };
    if args.courts == 0 {
        return fail("--courts must be at least 1");
    }
    let remaining_ms = match balltraj_client::accuracy::remaining_times(&args.remaining_ms) {
        Ok(r) => r,
        Err(e) => return fail(format!("--remaining-ms: {e}")),
    };
    if let Err(e) = checked_truth_noise_mm(args.truth_noise_mm) {
        return fail(e);
    }
    let units = Units {
        time: args.time_unit,
        length: args.length_unit,
    };
    let dataset = match recording::load_dataset(&args.data, units) {
        Ok(d) => d,
        Err(e) => return fail(e),
    };
    for e in dataset.failures() {
        eprintln!("balltraj: skipped {e}");
    }
    let method = wire_method(args.method);
    let opts = ReplayOptions {
        server: args.server.server.clone(),
        connect,
        ball: args.ball.clone(),
        courts: args.courts,
        speed: args.speed,
        method,
        progress: !args.json && std::io::stderr().is_terminal(),
        keep_for_plots: if args.plot.is_some() { 4 } else { 0 },
        remaining_ms,
        truth_noise_m: args.truth_noise_mm * 1e-3,
        intercepts: args.intercepts.clone(),
        surface: None,
        surface_kind: args.surface_kind.clone(),
    };
    let opts = if args.protocol == ProtocolArg::Intercept {
        if args.intercepts.is_empty() {
            return fail("--protocol intercept needs at least one --intercept plane");
        }
        let surface = match surface_choice(args.surface.as_deref()) {
            Ok(s) => s,
            Err(e) => return fail(e),
        };
        ReplayOptions {
            surface: Some(surface),
            ..opts
        }
    } else if !args.intercepts.is_empty() {
        return fail(
            "--intercept is scored by --protocol intercept (the accuracy protocol lands each trajectory at its recorded last point's height, not on the surface)",
        );
    } else {
        opts
    };
    if args.protocol == ProtocolArg::BounceCrossing {
        return run_bounce_crossing(&args, &dataset, &opts).await;
    }
    let (mut report, replayed) = match replay::replay(&dataset, &opts).await {
        Ok(r) => r,
        Err(e) => return fail(e),
    };
    if args.protocol == ProtocolArg::Intercept {
        // Landed on the surface, not at each recording's last point's height: not the landing
        // metric.
        report.accuracy.clear();
    }
    if let Some(dir) = &args.plot {
        let title = format!("{} ({})", report.ball_type, report.method);
        match plot::write_plots(dir, &report.accuracy, &replayed, 4, &title) {
            Ok(paths) if !args.json => {
                for p in paths {
                    println!("wrote {}", p.display());
                }
            }
            Ok(_) => {}
            Err(e) => eprintln!("balltraj: plot failed: {e}"),
        }
    }
    if args.json {
        match serde_json::to_string_pretty(&report) {
            Ok(s) => println!("{s}"),
            Err(e) => return fail(e),
        }
    } else {
        print_report(&report);
    }
    if report.stream_errors.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}

fn mm(v: Option<f64>) -> String {
    v.map_or_else(|| "-".to_string(), |m| format!("{:.1}", m * 1000.0))
}

async fn run_bounce_crossing(
    args: &ReplayArgs,
    dataset: &recording::Dataset,
    opts: &ReplayOptions,
) -> ExitCode {
    use balltraj_client::bounce_crossing::{BounceCrossingOptions, replay_bounce_crossing};
    if args.observe == 0 {
        return fail("--observe must be at least 1");
    }
    if !args.crossing_z.is_finite() {
        return fail(format!("--crossing-z {} is not finite", args.crossing_z));
    }
    let surface = match surface_choice(args.surface.as_deref()) {
        Ok(s) => s,
        Err(e) => return fail(e),
    };
    let bc = BounceCrossingOptions {
        observe: args.observe,
        crossing_z: args.crossing_z,
        surface,
    };
    let report = match replay_bounce_crossing(dataset, opts, &bc).await {
        Ok(r) => r,
        Err(e) => return fail(e),
    };
    if args.json {
        match serde_json::to_string_pretty(&report) {
            Ok(s) => println!("{s}"),
            Err(e) => return fail(e),
        }
    } else if let Some(b) = &report.bounce_crossing {
        println!(
            "ball type {}  method {}  recordings {}  points sent {}  point errors {}",
            report.ball_type,
            report.method,
            report.recordings,
            report.points_sent,
            report.point_errors
        );
        println!(
            "bounce crossing (first {} points, rising through z = {} m; truth: {}): n {}  median {} mm  p90 {} mm  missing {}  without truth {}",
            b.observe,
            b.crossing_z,
            b.truth,
            b.n,
            mm(b.median_m),
            mm(b.p90_m),
            b.missing,
            b.no_truth
        );
        let ms = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.1}"));
        println!(
            "crossing time: median {} ms  p90 {} ms  median signed (truth - predicted) {} ms",
            ms(b.time_median_ms),
            ms(b.time_p90_ms),
            ms(b.time_bias_ms)
        );
        let pct =
            |f: Option<f64>| f.map_or_else(|| "-".to_owned(), |f| format!("{:.1}", 100.0 * f));
        if let Some(s) = &b.second_landing {
            println!(
                "second landing (horizontal, at the height of the last point before the second bounce): n {}  median {} mm  p90 {} mm  missing {}; stated spread {} of {}, {} % inside the 50 % ellipse, {} % inside the 90 %",
                s.n,
                mm(s.median_m),
                mm(s.p90_m),
                s.missing,
                s.uncertainty_n,
                s.n,
                pct(s.within_50),
                pct(s.within_90)
            );
        }
        if b.uncertainty_n > 0 {
            println!(
                "stated rebound spread: {} of {} crossings, {} % inside the 50 % ellipse, {} % inside the 90 %; inside the model's ellipses at 50/75/90/95/99 %: {} %",
                b.uncertainty_n,
                b.n,
                pct(b.within_50),
                pct(b.within_90),
                levels_text(b.within_model.as_ref())
            );
        }
        if let Some(i) = &b.intercept {
            println!(
                "server's intercept of the plane: {} of {} crossings, {:.2e} m from them at most ({} scored without it, {} with it unscored); stated spread {} of {}, {} % inside the 50 % ellipse, {} % inside the 90 %",
                i.n,
                b.n,
                i.max_offset_m,
                i.scored_without,
                i.unscored_with,
                i.uncertainty_n,
                i.n,
                pct(i.within_50),
                pct(i.within_90)
            );
            if i.time_n > 0 {
                println!(
                    "stated crossing time spread: {} of {} crossings, {} % within its central 50 %, {} % within its central 90 %",
                    i.time_n,
                    i.n,
                    pct(i.time_within_50),
                    pct(i.time_within_90)
                );
            }
        }
        for e in &report.stream_errors {
            println!("stream error: {e}");
        }
    }
    if report.stream_errors.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}

fn print_report(r: &replay::ReplayReport) {
    println!(
        "ball type {}  method {}  courts {}",
        r.ball_type, r.method, r.courts
    );
    println!(
        "recordings {} ({} scored, {} without bounce, {} files failed)",
        r.recordings, r.recordings_scored, r.recordings_without_bounce, r.files_failed
    );
    println!(
        "points sent {}  responses {}  point errors {}  (ok {}, warming up {}, not converged {})",
        r.points_sent,
        r.responses,
        r.point_errors,
        r.predictions_ok,
        r.predictions_warming_up,
        r.predictions_not_converged
    );
    for (code, n) in &r.point_error_codes {
        println!("  {code}: {n}");
    }
    println!(
        "latency us: p50 {}  p90 {}  p99 {}  max {}   server compute us p50 {}  p99 {}",
        r.latency_us.p50,
        r.latency_us.p90,
        r.latency_us.p99,
        r.latency_us.max,
        r.server_compute_us.p50,
        r.server_compute_us.p99
    );
    println!(
        "throughput {:.0} points/s over {:.2} s",
        r.throughput_per_s, r.wall_s
    );
    if !r.accuracy.is_empty() {
        print_accuracy(r);
    }
    print_intercepts(r);
    for e in &r.stream_errors {
        println!("stream error: {e}");
    }
}

fn pct(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |v| format!("{:.0}%", 100.0 * v))
}

fn print_accuracy(r: &replay::ReplayReport) {
    println!("accuracy (seed Sec. 5.2; mm)");
    println!(
        "  remaining_ms      n  horiz_med  horiz_p90   3d_med   3d_p90  missing  in50%  in90%  in_model_50/75/90/95/99%"
    );
    for a in &r.accuracy {
        println!(
            "  {:>12} {:>6} {:>10} {:>10} {:>8} {:>8} {:>8} {:>6} {:>6}  {}",
            a.remaining_ms,
            a.n,
            mm(a.horizontal_median_m),
            mm(a.horizontal_p90_m),
            mm(a.error3d_median_m),
            mm(a.error3d_p90_m),
            a.missing,
            pct(a.within_50),
            pct(a.within_90),
            levels_text(a.within_model.as_ref())
        );
    }
}

/// The shares inside the model's ellipses at its levels, in percent (`52/77/90/95/99`), or `-`.
fn levels_text(within: Option<&[f64; balltraj_predictor::model::ELLIPSE_LEVELS.len()]>) -> String {
    within.map_or_else(
        || "-".to_owned(),
        |w| {
            w.iter()
                .map(|f| format!("{:.0}", 100.0 * f))
                .collect::<Vec<_>>()
                .join("/")
        },
    )
}

fn print_intercepts(r: &replay::ReplayReport) {
    for i in &r.intercepts {
        println!(
            "intercept {} ({} recordings cross it; mm, ms)",
            i.plane, i.crossed
        );
        println!(
            "  remaining_ms      n   3d_med   3d_p90  t_med  t_p90  missing  asked_after_bounce  carried  in50%  in90%  t_in50%  t_in90%  in_model_50/75/90/95/99%  t_in_model_50/75/90/95/99%"
        );
        for a in &i.rows {
            let ms = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.1}"));
            println!(
                "  {:>12} {:>6} {:>8} {:>8} {:>6} {:>6} {:>8} {:>19} {:>8} {:>6} {:>6} {:>8} {:>8}  {:<24}  {}",
                a.remaining_ms,
                a.n,
                mm(a.median_m),
                mm(a.p90_m),
                ms(a.time_median_ms),
                ms(a.time_p90_ms),
                a.missing,
                a.after_bounce,
                a.carried,
                pct(a.within_50),
                pct(a.within_90),
                pct(a.time_within_50),
                pct(a.time_within_90),
                levels_text(a.within_model.as_ref()),
                levels_text(a.time_within_model.as_ref())
            );
        }
    }
}

/// The newest version directory under `models/table_tennis/` holding a model.toml, if any.
fn default_tt_model() -> Option<PathBuf> {
    let mut versions: Vec<PathBuf> = std::fs::read_dir("models/table_tennis")
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("model.toml").is_file())
        .collect();
    versions.sort();
    versions.pop()
}

fn run_crossing(args: CrossingArgs) -> ExitCode {
    use balltraj_client::crossing;
    let model_dir = args.model.clone().or_else(default_tt_model);
    let mlp_model = match &model_dir {
        None => None,
        Some(dir) => {
            let toml = std::fs::read_to_string(dir.join("model.toml"));
            let weights = balltraj_client::calibrate_auto::read_weights(dir);
            match (toml, weights) {
                (Ok(t), Ok(w)) => match balltraj_predictor::model::SeedModel::from_parts(&t, &w) {
                    Ok(m) => Some(m),
                    Err(e) => return fail(format!("{}: {e}", dir.display())),
                },
                (Err(e), _) | (_, Err(e)) => return fail(format!("{}: {e}", dir.display())),
            }
        }
    };
    // Score seed-mlp only where the model did not train: the folds its provenance holds out.
    let mlp_test_folds = mlp_model
        .as_ref()
        .and_then(|m| crossing::held_out_folds(&m.provenance.trained_on));
    if mlp_model.is_some() && mlp_test_folds.is_none() {
        eprintln!(
            "balltraj: the model names no held-out fold; seed-mlp is scored on every fold (it may have trained on them)"
        );
    }
    let opts = crossing::CrossingOptions {
        frames: args.frames,
        mlp_model,
        mlp_test_folds,
        fit_bounce: !args.catalogue_bounce,
        // The catalogue's constants are used as they are: no per-method fit either.
        bounce_objective: match (args.catalogue_bounce, args.bounce_objective) {
            (false, ObjectiveArg::Crossing) => crossing::BounceObjective::Crossing,
            _ => crossing::BounceObjective::Rebound,
        },
        aero_objective: match args.aero_objective {
            AeroObjectiveArg::Crossing => crossing::AeroObjective::Crossing,
            AeroObjectiveArg::Landing => crossing::AeroObjective::Landing,
        },
        legacy: !args.spin_only,
        ..crossing::CrossingOptions::default()
    };
    let report = match crossing::run(&args.data, &opts) {
        Ok(r) => r,
        Err(e) => return fail(e),
    };
    if args.json {
        return match serde_json::to_string_pretty(&report) {
            Ok(s) => {
                println!("{s}");
                ExitCode::SUCCESS
            }
            Err(e) => fail(e),
        };
    }
    if let Some(dir) = &model_dir {
        println!("seed-mlp model: {}", dir.display());
    }
    print!("{}", crossing::format_table(&report));
    ExitCode::SUCCESS
}

/// Prints `result` as pretty JSON or as `text` renders it. Written, not print!ed: a closed pipe
/// (`| head`) is not a panic.
fn emit_report<T: serde::Serialize>(
    result: &T,
    json: bool,
    text: impl FnOnce(&T) -> String,
) -> Result<(), String> {
    use std::io::Write as _;
    let report = if json {
        serde_json::to_string_pretty(result).map_err(|e| e.to_string())? + "\n"
    } else {
        text(result)
    };
    let mut out = std::io::stdout().lock();
    match out.write_all(report.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(format!("writing the report: {e}"))
        }
        _ => Ok(()),
    }
}

fn run_calibrate_auto(args: CalibrateAutoArgs) -> ExitCode {
    use balltraj_client::calibrate_auto::{self as cal, Grouping};
    let model = match cal::load_model(&args.model) {
        Ok(m) => m,
        Err(e) => return fail(e),
    };
    let units = Units {
        time: args.time_unit,
        length: args.length_unit,
    };
    let dataset = match load_whole_dataset(&args.data, units, "calibrating") {
        Ok(d) => d,
        Err(e) => return fail(e),
    };
    let grouping = match (&args.folds, &args.group_by) {
        (Some(f), _) => match Grouping::from_csv(f, &args.fold_column) {
            Ok(g) => Some(g),
            Err(e) => return fail(e),
        },
        (None, Some(p)) => Some(Grouping::Prefix(p.clone())),
        (None, None) => None,
    };
    let recordings: Vec<&recording::Recording> = dataset.recordings().collect();
    if args.physics_priors {
        return match cal::physics_priors(&model, &recordings) {
            Ok(p) => {
                println!(
                    "physics priors from {} whole pre-bounce flights (frame gravity {:?}):\nmagnus_prior_mean = [{:.4}, {:.4}, {:.4}]\nmagnus_prior_std = {:.4}  # the largest of the per-axis spreads [{:.4}, {:.4}, {:.4}]\ndrag_k = {:.4}\ndrag_prior_std = {:.4}",
                    p.flights,
                    model.frame_gravity(),
                    p.magnus_prior_mean[0],
                    p.magnus_prior_mean[1],
                    p.magnus_prior_mean[2],
                    p.magnus_prior_std,
                    p.magnus_axis_std[0],
                    p.magnus_axis_std[1],
                    p.magnus_axis_std[2],
                    p.drag_k,
                    p.drag_prior_std
                );
                if args.write {
                    let command = format!(
                        "balltraj calibrate-auto --model {} --data {} --physics-priors --write",
                        args.model.display(),
                        args.data.display()
                    );
                    match cal::write_priors_model(&args.model, &model, &p, &command) {
                        Ok(path) => {
                            eprintln!("balltraj: wrote the physics priors into {}", path.display())
                        }
                        Err(e) => return fail(e),
                    }
                }
                ExitCode::SUCCESS
            }
            Err(e) => fail(e),
        };
    }
    if args.uncertainty {
        let settings = cal::UncertaintySettings {
            coverage: args.coverage,
            truth_noise_m: args.truth_noise_mm * 1e-3,
            plane_fractions: args.plane_fractions.clone(),
            model_error: args.model_error,
            after_bounce_fractions: args.after_bounce_fractions.clone(),
            time_spread: args.time_spread,
        };
        let u =
            match cal::uncertainty_calibration(&model, &recordings, grouping.as_ref(), &settings) {
                Ok(u) => u,
                Err(e) => return fail(e),
            };
        if let Err(e) = emit_report(&u, args.json, cal::uncertainty_text) {
            return fail(e);
        }
        if args.write {
            // ` --flag a,b,c`, or nothing for an empty list.
            let list_flag = |flag: &str, values: &[f64]| {
                if values.is_empty() {
                    return String::new();
                }
                let v: Vec<String> = values.iter().map(f64::to_string).collect();
                format!(" --{flag} {}", v.join(","))
            };
            let planes = list_flag("plane-fractions", &args.plane_fractions);
            let after = list_flag("after-bounce-fractions", &args.after_bounce_fractions);
            let groups = match (&args.folds, &args.group_by) {
                (Some(f), _) => format!(
                    " --folds {} --fold-column {}",
                    f.display(),
                    args.fold_column
                ),
                (None, Some(g)) => format!(" --group-by {g}"),
                (None, None) => String::new(),
            };
            let command = format!(
                "balltraj calibrate-auto --model {} --data {}{groups} --uncertainty --coverage {} --truth-noise-mm {}{planes}{}{after}{} --write",
                args.model.display(),
                args.data.display(),
                args.coverage,
                args.truth_noise_mm,
                if args.model_error {
                    " --model-error"
                } else {
                    ""
                },
                if args.time_spread {
                    " --time-spread"
                } else {
                    ""
                },
            );
            match cal::write_uncertainty_model(&args.model, &model, &u, &command) {
                Ok(path) => eprintln!(
                    "balltraj: wrote uncertainty_scale {} (model_error_accel {}, time_uncertainty_scale {}, time_model_error {}{}) into {}",
                    u.scale,
                    u.model_error_accel,
                    u.time_scale,
                    u.time_model_error,
                    u.scale_after_bounce.map_or_else(String::new, |k| format!(
                        ", uncertainty_scale_after_bounce {k}"
                    )),
                    path.display()
                ),
                Err(e) => return fail(e),
            }
        }
        return ExitCode::SUCCESS;
    }
    if !args.physics_grid.is_empty() {
        let Some(grouping) = grouping.as_ref() else {
            return fail(
                "--physics-grid needs --folds or --group-by (its leave-one-group-out check)",
            );
        };
        let mut grid = Vec::new();
        for spec in &args.physics_grid {
            let Some((key, values)) = spec.split_once('=') else {
                return fail(format!("--physics-grid {spec}: expected KEY=V1,V2,..."));
            };
            let mut parsed = Vec::new();
            for v in values.split(',') {
                match v.trim().parse::<f64>() {
                    Ok(x) if x.is_finite() => parsed.push(x),
                    _ => {
                        return fail(format!(
                            "--physics-grid {spec}: `{v}` is not a finite number"
                        ));
                    }
                }
            }
            grid.push((key.trim().to_string(), parsed));
        }
        let result = match cal::physics_grid(&model, &recordings, grouping, &grid) {
            Ok(r) => r,
            Err(e) => return fail(e),
        };
        return match emit_report(&result, args.json, cal::physics_grid_text) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => fail(e),
        };
    }
    let seed_models = match &args.seed_models {
        None => None,
        Some(dir) => {
            let entries = match std::fs::read_dir(dir) {
                Ok(e) => e,
                Err(e) => return fail(format!("--seed-models {}: {e}", dir.display())),
            };
            let mut models = std::collections::BTreeMap::new();
            for entry in entries.flatten() {
                let path = entry.path();
                if path.join("model.toml").is_file() {
                    match cal::load_model(&path) {
                        Ok(m) => {
                            models.insert(entry.file_name().to_string_lossy().into_owned(), m);
                        }
                        Err(e) => return fail(e),
                    }
                }
            }
            Some(models)
        }
    };
    let result = match cal::calibrate(
        &model,
        &recordings,
        grouping.as_ref(),
        &args.margins,
        seed_models.as_ref(),
    ) {
        Ok(r) => r,
        Err(e) => return fail(e),
    };
    if let Err(e) = emit_report(&result, args.json, cal::report_text) {
        return fail(e);
    }
    if args.write {
        let mut command = format!(
            "balltraj calibrate-auto --model {} --data {}",
            args.model.display(),
            args.data.display()
        );
        if let Some(f) = &args.folds {
            command += &format!(
                " --folds {} --fold-column {}",
                f.display(),
                args.fold_column
            );
        }
        if let Some(p) = &args.group_by {
            command += &format!(" --group-by {p}");
        }
        if grouping.is_some() {
            let m: Vec<String> = args.margins.iter().map(f64::to_string).collect();
            command += &format!(" --margins {}", m.join(","));
        }
        if let Some(d) = &args.seed_models {
            command += &format!(" --seed-models {}", d.display());
        }
        command += " --write";
        match cal::write_model(&args.model, &model, &result, &command) {
            Ok(p) => eprintln!("balltraj: wrote [auto] into {}", p.display()),
            Err(e) => return fail(e),
        }
    }
    ExitCode::SUCCESS
}

/// Reads a model directory: its model.toml text, its weights and the validated model.
fn load_model_dir(
    dir: &std::path::Path,
) -> Result<(String, Vec<u8>, balltraj_predictor::model::SeedModel), String> {
    let path = dir.join("model.toml");
    let toml = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let weights = balltraj_client::calibrate_auto::read_weights(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?;
    let model = balltraj_predictor::model::SeedModel::from_parts(&toml, &weights)
        .map_err(|e| format!("{}: {e}", dir.display()))?;
    Ok((toml, weights, model))
}

/// Writes `text` to the model.toml at `path`, only if the model it makes with `weights` loads.
fn write_model_toml(path: &std::path::Path, text: &str, weights: &[u8]) -> Result<(), String> {
    balltraj_predictor::model::SeedModel::from_parts(text, weights)
        .map_err(|e| format!("{}: the written model would not load: {e}", path.display()))?;
    std::fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()))
}

fn run_bounce_map(args: BounceMapArgs) -> ExitCode {
    use balltraj_client::bounce_map::{BounceMapOptions, learn_bounce_map, render_map, write_map};
    let path = args.model.join("model.toml");
    let (toml, weights, model) = match load_model_dir(&args.model) {
        Ok(loaded) => loaded,
        Err(e) => return fail(e),
    };
    let opts = BounceMapOptions {
        folds: args.folds.clone(),
        observe: args.observe,
        lambda: args.lambda,
        method: args.method.into(),
        ..BounceMapOptions::default()
    };
    let report = match learn_bounce_map(&args.data, &model, &opts) {
        Ok(r) => r,
        Err(e) => return fail(e),
    };
    let folds: Vec<String> = opts.folds.iter().map(|f| f.to_string()).collect();
    let command = format!(
        "balltraj bounce-map --data <tt-aarinkhadpe> --model {} --folds {} --observe {} --lambda {} --method {} --write",
        args.model.display(),
        folds.join(","),
        opts.observe,
        opts.lambda,
        opts.method.as_str()
    );
    let table = render_map(&report, &command);
    if args.json {
        match serde_json::to_string_pretty(&report) {
            Ok(s) => println!("{s}"),
            Err(e) => return fail(e),
        }
    } else {
        print!("{table}");
    }
    if args.write {
        let written = match write_map(&toml, &table) {
            Ok(t) => t,
            Err(e) => return fail(format!("{}: {e}", path.display())),
        };
        if let Err(e) = write_model_toml(&path, &written, &weights) {
            return fail(e);
        }
        eprintln!("balltraj: wrote [bounce.map] into {}", path.display());
    }
    ExitCode::SUCCESS
}

fn run_bounce_surface(args: BounceSurfaceArgs) -> ExitCode {
    use balltraj_client::bounce_surface::{
        SurfaceFitOptions, fit_surface_kind, write_surface_kind_model,
    };
    let (_, _, model) = match load_model_dir(&args.model) {
        Ok(loaded) => loaded,
        Err(e) => return fail(e),
    };
    let units = args.units.units();
    let dataset = match load_whole_dataset(&args.data, units, "fitting") {
        Ok(d) => d,
        Err(e) => return fail(e),
    };
    let opts = SurfaceFitOptions {
        window: args.window,
        ..SurfaceFitOptions::new(&args.kind)
    };
    let fit = match fit_surface_kind(&dataset, &model, &opts) {
        Ok(f) => f,
        Err(e) => return fail(e),
    };
    let text = |fit: &balltraj_client::bounce_surface::SurfaceFit| {
        format!(
            "surface kind {}: {} bounces observed in {} recordings ({} with their spin), plane z = {:.4} + {:.4} x + {:.4} y; restitution {} -> {}, friction {} -> {}; rebound velocity rms {:.3} -> {:.3} m/s\n",
            fit.kind,
            fit.bounces,
            fit.recordings,
            fit.with_spin,
            fit.plane[0],
            fit.plane[1],
            fit.plane[2],
            fit.start[0],
            fit.restitution,
            fit.start[1],
            fit.friction,
            fit.rms_start_mps,
            fit.rms_fitted_mps
        )
    };
    if let Err(e) = emit_report(&fit, args.json, text) {
        return fail(e);
    }
    if args.write {
        let command = format!(
            "balltraj bounce-surface --data {} --model {} --kind {} --window {} --write",
            args.data.display(),
            args.model.display(),
            args.kind,
            args.window
        );
        match write_surface_kind_model(&args.model, &model, &fit, &command) {
            Ok(path) => eprintln!(
                "balltraj: wrote [surfaces.{}] into {}",
                fit.kind,
                path.display()
            ),
            Err(e) => return fail(e),
        }
    }
    ExitCode::SUCCESS
}

fn run_rebound_spread(args: ReboundSpreadArgs) -> ExitCode {
    use balltraj_client::rebound_spread::{
        ReboundSpreadOptions, learn_rebound_spread, write_rebound_spread_model,
    };
    let (_, _, model) = match load_model_dir(&args.model) {
        Ok(loaded) => loaded,
        Err(e) => return fail(e),
    };
    if let Err(e) = checked_truth_noise_mm(args.truth_noise_mm) {
        return fail(e);
    }
    let units = args.units.units();
    let dataset = match load_whole_dataset(&args.data, units, "learning") {
        Ok(d) => d,
        Err(e) => return fail(e),
    };
    let opts = ReboundSpreadOptions {
        observe: args.observe.clone(),
        crossing_z: args.crossing_z,
        method: args.method.into(),
        truth_noise_m: args.truth_noise_mm * 1e-3,
        ..ReboundSpreadOptions::default()
    };
    let report = match learn_rebound_spread(&dataset, &model, &opts) {
        Ok(r) => r,
        Err(e) => return fail(e),
    };
    if args.json {
        match serde_json::to_string_pretty(&report) {
            Ok(s) => println!("{s}"),
            Err(e) => return fail(e),
        }
    } else {
        let s = &report.spread;
        println!(
            "{} recordings, {} with a rising crossing of {} m after their bounce; method {}, truth noise {} mm",
            report.recordings,
            report.with_truth,
            report.crossing_z,
            report.method,
            args.truth_noise_mm
        );
        println!(
            "{} crossings with a stated spread: maximum likelihood fit_scale {:.4}, residual std (side, forward, up) {:.4} {:.4} {:.4} m/s; factor {:.4} for 90 %: rebound_fit_scale {:.4}, rebound_velocity_std {:.4} {:.4} {:.4} m/s",
            s.n,
            s.ml_fit_scale,
            s.ml_std[0],
            s.ml_std[1],
            s.ml_std[2],
            s.factor,
            s.fit_scale,
            s.residual_std[0],
            s.residual_std[1],
            s.residual_std[2]
        );
        println!(
            "inside the stated 50 % / 90 % ellipses: fit alone {:.1} / {:.1} %, maximum likelihood {:.1} / {:.1} %, learned {:.1} / {:.1} %",
            100.0 * s.fit_only[0],
            100.0 * s.fit_only[1],
            100.0 * s.ml[0],
            100.0 * s.ml[1],
            100.0 * s.stored[0],
            100.0 * s.stored[1]
        );
        if let Some(t) = &s.time {
            println!(
                "crossing times: {} with a stated spread, rebound_time_spread_scale {:.4}; within the stated central 50 % / 90 %: unscaled {:.1} / {:.1} %, learned {:.1} / {:.1} %",
                t.n,
                t.scale,
                100.0 * t.unscaled[0],
                100.0 * t.unscaled[1],
                100.0 * t.stored[0],
                100.0 * t.stored[1]
            );
        }
        for o in &report.per_observe {
            println!(
                "  after {} points: {} crossings ({} bounced before), median {} mm; fit alone {:.1} / {:.1} %, learned {:.1} / {:.1} %",
                o.observe,
                o.n,
                o.bounced_before,
                o.median_m
                    .map_or("-".to_string(), |m| format!("{:.1}", m * 1e3)),
                100.0 * o.fit_only[0],
                100.0 * o.fit_only[1],
                100.0 * o.learned[0],
                100.0 * o.learned[1]
            );
        }
    }
    if args.write {
        let observe: Vec<String> = opts.observe.iter().map(|o| o.to_string()).collect();
        let command = format!(
            "balltraj rebound-spread --data {} --model {} --observe {} --crossing-z {} --method {} --truth-noise-mm {} --write",
            args.data.display(),
            args.model.display(),
            observe.join(","),
            opts.crossing_z,
            opts.method.as_str(),
            args.truth_noise_mm
        );
        match write_rebound_spread_model(&args.model, &model, &report.spread, &command) {
            Ok(path) => eprintln!(
                "balltraj: wrote rebound_fit_scale, rebound_velocity_std and rebound_time_spread_scale into {}",
                path.display()
            ),
            Err(e) => return fail(e),
        }
    }
    ExitCode::SUCCESS
}

fn run_rebound_correction(args: ReboundCorrectionArgs) -> ExitCode {
    use balltraj_client::rebound_correction::{
        ReboundCorrectionOptions, learn_staged, render_tables, write_table,
    };
    let path = args.model.join("model.toml");
    let (toml, weights, model) = match load_model_dir(&args.model) {
        Ok(loaded) => loaded,
        Err(e) => return fail(e),
    };
    if !args.crossing_z.is_finite() {
        return fail(format!("--crossing-z {} must be finite", args.crossing_z));
    }
    let opts = ReboundCorrectionOptions {
        folds: args.folds.clone(),
        observe: args.observe,
        stages: args.stages.clone(),
        stage_key: args.stage_by.into(),
        neighbours: args.neighbours,
        crossing_z: args.crossing_z,
        method: args.method.into(),
        time: !args.no_time,
        ..ReboundCorrectionOptions::default()
    };
    let folds: Vec<String> = opts.folds.iter().map(|f| f.to_string()).collect();
    let stages: Vec<String> = opts.stages.iter().map(|f| f.to_string()).collect();
    let command = format!(
        "balltraj rebound-correction --data <tt-aarinkhadpe> --model {} --folds {} --observe {}{}{} --crossing-z {} --method {}{}{} --write",
        args.model.display(),
        folds.join(","),
        opts.observe,
        if opts.neighbours > 0 {
            format!(" --neighbours {}", opts.neighbours)
        } else {
            String::new()
        },
        if stages.is_empty() {
            String::new()
        } else if opts.stage_key == StageKey::Duration {
            format!(" --stages {} --stage-by duration", stages.join(","))
        } else {
            format!(" --stages {}", stages.join(","))
        },
        opts.crossing_z,
        opts.method.as_str(),
        if opts.time { "" } else { " --no-time" },
        if args.spreads_only.is_empty() {
            String::new()
        } else {
            let s: Vec<String> = args
                .spreads_only
                .iter()
                .map(|s| {
                    format!(
                        "{}:{}:{}:{}:{}",
                        s.length,
                        s.linear,
                        s.lambda,
                        if s.robust { "robust" } else { "plain" },
                        s.clip
                    )
                })
                .collect();
            format!(" --spreads-only {}", s.join(","))
        }
    );
    if !args.spreads_only.is_empty() {
        return relearn_spreads(&args, &opts, &model, &toml, &weights, &command);
    }
    let reports = match learn_staged(&args.data, &model, &opts) {
        Ok(r) => r,
        Err(e) => return fail(e),
    };
    let table = render_tables(&reports, &command);
    if args.json {
        let json = if reports.len() == 1 {
            serde_json::to_string_pretty(&reports[0])
        } else {
            serde_json::to_string_pretty(&reports)
        };
        match json {
            Ok(s) => println!("{s}"),
            Err(e) => return fail(e),
        }
    } else {
        for report in &reports {
            eprintln!(
                "balltraj: {} points: {} of {} training shots crossed (median observed {:.3} s); uncorrected crossing median {:.1} mm, p90 {:.1} mm",
                report.observe,
                report.rows,
                report.shots,
                report.median_observed_s,
                report.uncorrected_median_m * 1e3,
                report.uncorrected_p90_m * 1e3
            );
            for s in report.scored.iter().take(10) {
                eprintln!(
                    "  length {} linear {} lambda {} robust {} clip {}: CV median {:.1} mm, p90 {:.1} mm",
                    s.setting.length,
                    s.setting.linear,
                    s.setting.lambda,
                    s.setting.robust,
                    s.setting.clip,
                    s.median_m * 1e3,
                    s.p90_m * 1e3
                );
            }
            if report.correction.is_none() {
                eprintln!(
                    "balltraj: {} points: no setting beats the uncorrected chain: no correction",
                    report.observe
                );
            }
        }
        if let Some(t) = &table {
            print!("{t}");
        }
    }
    if args.write {
        let Some(table) = table else {
            return fail("no correction to write (no setting beat the uncorrected chain)");
        };
        let written = write_table(&toml, &table);
        if let Err(e) = write_model_toml(&path, &written, &weights) {
            return fail(e);
        }
        eprintln!(
            "balltraj: wrote [rebound_correction] into {}",
            path.display()
        );
    }
    ExitCode::SUCCESS
}

/// `rebound-correction --spreads-only`: the stages' stated spreads relearned for their kept kernels.
fn relearn_spreads(
    args: &ReboundCorrectionArgs,
    opts: &balltraj_client::rebound_correction::ReboundCorrectionOptions,
    model: &balltraj_predictor::model::SeedModel,
    toml: &str,
    weights: &[u8],
    command: &str,
) -> ExitCode {
    use balltraj_client::rebound_correction::{relearn_stage_spreads, write_stage_spreads};
    let spreads = match relearn_stage_spreads(&args.data, model, opts, &args.spreads_only) {
        Ok(s) => s,
        Err(e) => return fail(e),
    };
    let text = |spreads: &Vec<balltraj_client::rebound_correction::StageSpread>| {
        let mut out = String::new();
        for s in spreads {
            let before = match (s.before_fit_scale, s.before_residual_std) {
                (Some(f), Some(r)) => format!("{f:.4}; {:.4} {:.4} {:.4} m/s", r[0], r[1], r[2]),
                _ => "none".to_string(),
            };
            let p = &s.spread;
            out.push_str(&format!(
                "{} points: {} training shots crossed, {} with a stated spread: fit_scale, residual_std (side, forward, up) {before} -> {:.4}; {:.4} {:.4} {:.4} m/s (factor {:.3} on the maximum likelihood); inside 50 % / 90 %: fit alone {:.2} / {:.2}, stored {:.2} / {:.2}\n",
                s.observe,
                s.rows,
                p.n,
                p.fit_scale,
                p.residual_std[0],
                p.residual_std[1],
                p.residual_std[2],
                p.factor,
                p.fit_only[0],
                p.fit_only[1],
                p.stored[0],
                p.stored[1]
            ));
            if let Some(t) = &p.time {
                out.push_str(&format!(
                    "  crossing time: {} with a stated spread, time_spread_scale {:.4}; within 50 % / 90 %: unscaled {:.2} / {:.2}, stored {:.2} / {:.2}\n",
                    t.n, t.scale, t.unscaled[0], t.unscaled[1], t.stored[0], t.stored[1]
                ));
            }
        }
        out
    };
    if let Err(e) = emit_report(&spreads, args.json, text) {
        return fail(e);
    }
    let ellipses = balltraj_client::rebound_correction::stage_ellipses(&spreads);
    let rows: usize = spreads.iter().map(|s| s.spread.n).sum();
    if !args.json {
        match &ellipses {
            Some(t) => println!(
                "the stated spread's ellipses at 50 / 75 / 90 / 95 / 99 %, measured on {rows} crossings: {t:?} (the Gaussian's: {:?})",
                balltraj_predictor::model::gaussian_ellipse_mahalanobis2()
                    .map(|v| (v * 1e3).round() / 1e3)
            ),
            None => println!("the stated spread's ellipses: none measured (no rising table)"),
        }
    }
    if args.write {
        let path = args.model.join("model.toml");
        let written = match write_stage_spreads(toml, &spreads, command) {
            Ok(w) => w,
            Err(e) => return fail(e),
        };
        let written = match ellipses {
            Some(t) => match balltraj_client::rebound_correction::write_rebound_ellipses(
                &written, &t, rows, command,
            ) {
                Ok(w) => w,
                Err(e) => return fail(e),
            },
            None => written,
        };
        if let Err(e) = write_model_toml(&path, &written, weights) {
            return fail(e);
        }
        eprintln!(
            "balltraj: wrote the correction stages' fit_scale and residual_std (and [bounce] rebound_ellipse_mahalanobis2) into {}",
            path.display()
        );
    }
    ExitCode::SUCCESS
}

fn run_served_crossing_cv(args: ServedCrossingCvArgs) -> ExitCode {
    use balltraj_client::served_cv::{ServedCvOptions, served_cv};
    let (_, _, model) = match load_model_dir(&args.model) {
        Ok(loaded) => loaded,
        Err(e) => return fail(e),
    };
    if !args.crossing_z.is_finite() {
        return fail(format!("--crossing-z {} must be finite", args.crossing_z));
    }
    let meta = args.data.join("dataset.toml");
    let surface_z = match std::fs::read_to_string(&meta) {
        Ok(text) => {
            match balltraj_client::recording::parse_dataset_toml(&meta.display().to_string(), &text)
            {
                Ok(m) => m.surface_z.unwrap_or(0.0),
                Err(e) => return fail(e),
            }
        }
        Err(_) => 0.0,
    };
    let opts = ServedCvOptions {
        observe: args.observe,
        score_observe: args.score_observe,
        crossing_z: args.crossing_z,
        method: args.method.into(),
        correction: !args.no_correction,
        correction_stages: args.correction_stages.clone(),
        correction_stage_key: args.correction_stage_by.into(),
        correction_neighbours: args.correction_neighbours,
        time_correction: !args.no_time_correction,
        learn_method: args.learn_method.map(Into::into),
        surface_z,
        ..ServedCvOptions::default()
    };
    let report = match served_cv(&args.data, &model, &opts) {
        Ok(r) => r,
        Err(e) => return fail(e),
    };
    if args.json {
        return match serde_json::to_string_pretty(&report) {
            Ok(s) => {
                println!("{s}");
                ExitCode::SUCCESS
            }
            Err(e) => fail(e),
        };
    }
    let mm = |m: Option<f64>| m.map_or("-".to_string(), |v| format!("{:.1}", v * 1e3));
    println!(
        "served {} chain, {} folds, learned from the first {} points, scored after {}, crossing of z = {} m, rebound correction {}",
        report.method,
        report.folds.len(),
        report.observe,
        report.score_observe,
        report.crossing_z,
        if report.correction { "on" } else { "off" }
    );
    for f in &report.folds {
        println!(
            "fold {}: {} training / {} test shots, scored {}, missing {}, bounced before {}, median {} mm; plane z0 {:.5} slopes {:.5} {:.5}; Magnus prior ({:.4}, {:.4}, {:.4}) +- {:.4}; drag {:.4} +- {:.4}; correction rows {}",
            f.fold,
            f.train_shots,
            f.test_shots,
            f.scored,
            f.missing,
            f.bounced_before,
            mm(f.median_m),
            f.plane[0],
            f.plane[1],
            f.plane[2],
            f.magnus_prior_mean[0],
            f.magnus_prior_mean[1],
            f.magnus_prior_mean[2],
            f.magnus_prior_std,
            f.drag_k,
            f.drag_prior_std,
            f.correction_rows
        );
    }
    println!(
        "all folds: scored {}, missing {}, bounced before {}, median {} mm, p90 {} mm",
        report.scored,
        report.missing,
        report.bounced_before,
        mm(report.median_m),
        mm(report.p90_m)
    );
    let ms = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.1}"));
    println!(
        "crossing time: median {} ms, p90 {} ms, median signed (truth - predicted) {} ms",
        ms(report.time_median_ms),
        ms(report.time_p90_ms),
        ms(report.time_bias_ms)
    );
    if report.uncertainty_n > 0 {
        let pct =
            |f: Option<f64>| f.map_or_else(|| "-".to_owned(), |f| format!("{:.1}", 100.0 * f));
        println!(
            "stated rebound spread: {} of {} crossings, {} % inside the 50 % ellipse, {} % inside the 90 %",
            report.uncertainty_n,
            report.scored,
            pct(report.within_50),
            pct(report.within_90)
        );
        if report.time_uncertainty_n > 0 {
            println!(
                "stated rebound time spread: {} crossings, {} % within its central 50 %, {} % within its 90 %",
                report.time_uncertainty_n,
                pct(report.time_within_50),
                pct(report.time_within_90)
            );
        }
    }
    ExitCode::SUCCESS
}

fn run_simulate(args: SimulateArgs) -> ExitCode {
    let opts = SimulateOptions {
        ball_type: args.ball,
        count: args.count,
        seed: args.seed,
        rate_hz: args.rate,
        noise_mm: args.noise_mm,
        drop_prob: args.drop_prob,
        after_contact_s: args.after_contact_s,
    };
    match simulate::simulate_dataset_on(&opts, args.surface_kind.as_deref(), &args.out) {
        Ok(s) => {
            let shots: Vec<String> = s.shots.iter().map(|(n, c)| format!("{n} {c}")).collect();
            println!(
                "wrote {} recordings ({} points) to {}: {}",
                s.recordings,
                s.points,
                s.dir.display(),
                shots.join(", ")
            );
            ExitCode::SUCCESS
        }
        Err(e) => fail(e),
    }
}

async fn connect(server: &ServerArgs) -> Result<BalltrajClient, ExitCode> {
    let opts = server.connect_options().map_err(fail)?;
    BalltrajClient::connect(&server.server, opts)
        .await
        .map_err(fail)
}

async fn run_predict(args: PredictArgs) -> ExitCode {
    let units = Units {
        time: args.time_unit,
        length: args.length_unit,
    };
    let recording = match recording::load_recording(&args.file, units, 0.0) {
        Ok(r) => r,
        Err(e) => return fail(e),
    };
    if args.observe == Some(0) {
        return fail(balltraj_client::one_shot::OneShotError::NothingToSend);
    }
    let mut client = match connect(&args.server).await {
        Ok(c) => c,
        Err(code) => return code,
    };
    let answer = match balltraj_client::one_shot::predict_recording(
        &mut client,
        &recording,
        &args.ball,
        args.observe,
        wire_method(args.method),
        &args.intercepts,
        args.surface_kind.as_deref(),
    )
    .await
    {
        Ok(a) => a,
        Err(e) => return fail(e),
    };
    let (n, last_t, response) = (answer.points_sent, answer.last_t, answer.response);
    let Some(p) = response.prediction else {
        return fail(balltraj_client::one_shot::OneShotError::NoPrediction);
    };
    let landing = |l: &Option<v1::Landing>| {
        l.as_ref().and_then(|l| {
            l.point
                .as_ref()
                .map(|q| (q.x, q.y, q.z, q.t, l.time_to_landing_s))
        })
    };
    let first = landing(&p.landing);
    let second = landing(&p.second_landing);
    let spread = |l: &Option<v1::Landing>| l.as_ref().and_then(|l| l.uncertainty);
    if args.json {
        let point = |l: Option<(f64, f64, f64, f64, f64)>, u: Option<v1::LandingUncertainty>| {
            l.map(|(x, y, z, t, dt)| {
                serde_json::json!({
                    "x": x, "y": y, "z": z, "t": t, "time_to_landing_s": dt,
                    "uncertainty": u.map(|u| serde_json::json!({
                        "cov_xx_m2": u.cov_xx_m2, "cov_xy_m2": u.cov_xy_m2,
                        "cov_yy_m2": u.cov_yy_m2, "time_std_s": u.time_std_s,
                    })),
                })
            })
        };
        println!(
            "{}",
            serde_json::json!({
                "file": args.file.display().to_string(),
                "ball_type": p.ball_type,
                "model_version": p.model_version,
                "method": p.method,
                "points_sent": n,
                "points_used": p.points_used,
                "segment_points": p.segment_points,
                "points_waiting": p.points_waiting,
                "points_rejected": response.points_rejected,
                "last_t": last_t,
                "landing": point(first, spread(&p.landing)),
                "second_landing": point(second, spread(&p.second_landing)),
                "carried_through_bounce": p.carried_through_bounce,
                "intercepts": p.intercepts.iter().map(intercept_json).collect::<Vec<_>>(),
                "samples": p.samples.len(),
                "bounce_samples": p.bounce_samples.len(),
                "clock_period_s": p.clock_period_s,
                "compute_us": p.compute_us,
            })
        );
    } else {
        println!(
            "{}: {n} points sent, {} used, {} left out as false detections; {} {}, method {}, {} us",
            args.file.display(),
            p.points_used,
            response.points_rejected,
            p.ball_type,
            p.model_version,
            p.method,
            p.compute_us
        );
        if p.segment_points + p.points_waiting < p.points_used || p.points_waiting > 0 {
            println!(
                "fitted to the latest flight's {} points{}{}",
                p.segment_points,
                if p.points_waiting > 0 {
                    format!(
                        " ({} more next to the contact wait out of the fit)",
                        p.points_waiting
                    )
                } else {
                    String::new()
                },
                if p.segment_points + p.points_waiting < p.points_used {
                    " (after a flight change: a bounce or a hit)"
                } else {
                    ""
                }
            );
        }
        match first {
            Some((x, y, z, t, dt)) => println!(
                "landing: x {x:.3} y {y:.3} z {z:.3} m at t {t:.3} s, {:.0} ms after the last point sent{}",
                dt * 1e3,
                landing_spread_text(spread(&p.landing))
            ),
            None => println!("landing: none within the horizon"),
        }
        if let Some((x, y, z, t, _)) = second {
            println!(
                "second landing: x {x:.3} y {y:.3} z {z:.3} m at t {t:.3} s{}",
                landing_spread_text(spread(&p.second_landing))
            );
        }
        if p.carried_through_bounce {
            println!(
                "after the bounce: the flight the prediction before it carried through the contact (the fit of the points after it does not yet know better)"
            );
        }
        for (k, i) in p.intercepts.iter().enumerate() {
            println!("intercept {k}: {}", intercept_line(i));
        }
    }
    if first.is_some() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}

/// `, +- X mm (largest std), +- Y ms` of a landing's stated spread, or nothing without one.
fn landing_spread_text(u: Option<v1::LandingUncertainty>) -> String {
    u.map_or_else(String::new, |u| {
        let m = nalgebra::Matrix2::new(u.cov_xx_m2, u.cov_xy_m2, u.cov_xy_m2, u.cov_yy_m2);
        let largest = m.symmetric_eigenvalues().max().max(0.0).sqrt();
        format!(
            ", +- {:.1} mm (largest std), +- {:.1} ms",
            largest * 1e3,
            u.time_std_s * 1e3
        )
    })
}

/// One intercept as `balltraj predict --json` prints it (`null` where the plane is not crossed).
fn intercept_json(i: &v1::Intercept) -> serde_json::Value {
    let Some(p) = &i.point else {
        return serde_json::Value::Null;
    };
    let v = i.velocity.unwrap_or_default();
    serde_json::json!({
        "t": p.t, "x": p.x, "y": p.y, "z": p.z,
        "time_to_intercept_s": i.time_to_intercept_s,
        "velocity": [v.x, v.y, v.z],
        "after_bounce": i.after_bounce,
        "cov_m2": i.uncertainty.as_ref().map(|u| u.cov.clone()),
        "time_std_s": i.uncertainty.as_ref().map(|u| u.time_std_s),
    })
}

/// One intercept in words: where, when, how fast, and the spread's largest axis in the plane.
fn intercept_line(i: &v1::Intercept) -> String {
    let Some(p) = &i.point else {
        return "not crossed within the prediction".to_owned();
    };
    let v = i.velocity.unwrap_or_default();
    let spread = i.uncertainty.as_ref().map_or_else(String::new, |u| {
        // The largest standard deviation in the plane: the covariance's largest eigenvalue.
        let [xx, xy, xz, yy, yz, zz] =
            [0, 1, 2, 3, 4, 5].map(|k| u.cov.get(k).copied().unwrap_or(0.0));
        let m = nalgebra::Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, zz);
        let largest = m.symmetric_eigenvalues().max().max(0.0).sqrt();
        format!(
            ", +- {:.1} mm (largest std in the plane), +- {:.1} ms",
            largest * 1e3,
            u.time_std_s * 1e3
        )
    });
    format!(
        "x {:.3} y {:.3} z {:.3} m at t {:.3} s, {:.0} ms after the last point sent{}, velocity ({:.2}, {:.2}, {:.2}) m/s{spread}",
        p.x,
        p.y,
        p.z,
        p.t,
        i.time_to_intercept_s * 1e3,
        if i.after_bounce {
            ", after the bounce"
        } else {
            ""
        },
        v.x,
        v.y,
        v.z
    )
}

async fn run_health(server: ServerArgs, service: String) -> ExitCode {
    let mut client = match connect(&server).await {
        Ok(c) => c,
        Err(code) => return code,
    };
    match client.health(&service).await {
        Ok(status) => {
            println!("{}", status.as_str_name());
            if status == tonic_health::pb::health_check_response::ServingStatus::Serving {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(1)
            }
        }
        Err(e) => fail(e),
    }
}

async fn run_models(server: ServerArgs, json: bool) -> ExitCode {
    let mut client = match connect(&server).await {
        Ok(c) => c,
        Err(code) => return code,
    };
    let models = match client.list_models().await {
        Ok(m) => m,
        Err(e) => return fail(e),
    };
    if json {
        println!("{}", models_json(&models));
    } else {
        print_models(&models);
    }
    if models.is_empty() {
        eprintln!("balltraj: the server has no models loaded");
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    }
}

/// The models as `balltraj models --json` prints them.
fn models_json(models: &[balltraj_proto::v1::ModelInfo]) -> serde_json::Value {
    models
        .iter()
        .map(|m| {
            serde_json::json!({
                "ball_type": m.ball_type, "version": m.version, "is_default": m.is_default,
                "c_y2": m.c_y2, "c_z3": m.c_z3, "default_landing_z": m.default_landing_z,
                "layers": m.layers, "trained_on": m.trained_on, "created": m.created,
                "notes": m.notes, "path": m.path, "has_bounce": m.has_bounce,
                "has_mlp": m.has_mlp, "surface_kinds": m.surface_kinds,
                "ellipse_levels": m.ellipse_levels.iter().map(|e| serde_json::json!({
                    "level": e.level, "mahalanobis2": e.mahalanobis2,
                    "mahalanobis2_after_bounce": e.mahalanobis2_after_bounce,
                    "measured": e.measured, "measured_after_bounce": e.measured_after_bounce,
                    "mahalanobis2_carried": e.mahalanobis2_carried,
                    "measured_carried": e.measured_carried,
                    "time_half_width": e.time_half_width,
                    "time_half_width_after_bounce": e.time_half_width_after_bounce,
                    "time_measured": e.time_measured,
                    "time_measured_after_bounce": e.time_measured_after_bounce,
                })).collect::<Vec<_>>(),
            })
        })
        .collect()
}

/// One line per model: ball type, version, constants, what it has, provenance.
fn print_models(models: &[balltraj_proto::v1::ModelInfo]) {
    for m in models {
        println!(
            "{}\t{}{}\tc_y2={} c_z3={}{}{}{}{}\t{}",
            m.ball_type,
            m.version,
            if m.is_default { " (default)" } else { "" },
            m.c_y2,
            m.c_z3,
            if m.has_mlp { "" } else { " no-mlp" },
            if m.has_bounce { " bounce" } else { "" },
            if m.surface_kinds.is_empty() {
                String::new()
            } else {
                format!(" surfaces={}", m.surface_kinds.join(","))
            },
            ellipse_text(&m.ellipse_levels),
            m.trained_on
        );
    }
}

/// ` ellipses=50:1.2,...` (level in percent: squared Mahalanobis distance before the bounce) where
/// the model measured its ellipses, and ` time=50:0.66,...` (the time's half widths in std) where
/// it measured those; empty where they are the Gaussian's.
fn ellipse_text(levels: &[balltraj_proto::v1::EllipseLevel]) -> String {
    let table =
        |name: &str, measured: bool, value: fn(&balltraj_proto::v1::EllipseLevel) -> f64| {
            if !measured {
                return String::new();
            }
            let list: Vec<String> = levels
                .iter()
                .map(|e| format!("{}:{:.3}", (100.0 * e.level).round(), value(e)))
                .collect();
            format!(" {name}={}", list.join(","))
        };
    table("ellipses", levels.iter().any(|e| e.measured), |e| {
        e.mahalanobis2
    }) + &table("time", levels.iter().any(|e| e.time_measured), |e| {
        e.time_half_width
    })
}

/// `balltraj reload`: the server re-reads its registry (as on SIGHUP); prints what is loaded now and
/// every model directory it refused.
async fn run_reload(server: ServerArgs, json: bool) -> ExitCode {
    let mut client = match connect(&server).await {
        Ok(c) => c,
        Err(code) => return code,
    };
    let reloaded = match client.reload().await {
        Ok(r) => r,
        Err(e) => {
            return fail(format!(
                "the reload was refused, the models loaded before serve on: {e}"
            ));
        }
    };
    if json {
        println!(
            "{}",
            serde_json::json!({"models": models_json(&reloaded.models), "refused": reloaded.refused})
        );
    } else {
        print_models(&reloaded.models);
        for r in &reloaded.refused {
            eprintln!("balltraj: refused: {r}");
        }
    }
    if reloaded.refused.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}
