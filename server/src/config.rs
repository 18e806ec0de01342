//! The server's one configuration: every flag has a `--long` name and a `BALLTRAJ_*` environment
//! variable, is parsed once in `main` (or built in code by tests) and validated once by
//! [`Config::validate`]. Nothing deeper in the server reads the environment.
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// Default `--listen`.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:50051";
/// Default `--session-idle`.
pub const DEFAULT_SESSION_IDLE: Duration = Duration::from_secs(10);
/// Default `--max-sessions-per-court`.
pub const DEFAULT_MAX_SESSIONS_PER_COURT: usize = 256;
/// Default `--max-sessions`: an open trajectory holds about 80-180 KiB after its first few hundred
/// points and up to about 0.6 MiB at the default point limit (`cargo bench -p balltraj-server
/// --bench session_memory`), so 8192 of them are about 1.5 GiB in typical use and under 5 GiB at
/// worst. (It was 65,536: up to 36 GiB.)
pub const DEFAULT_MAX_SESSIONS: usize = 8192;
/// Default `--max-points-per-trajectory`: 20 s of flight at 200 points per second.
pub const DEFAULT_MAX_POINTS_PER_TRAJECTORY: usize = 4096;
/// Default `--max-message-bytes`: a TrackRequest is about 100 bytes; a PredictRequest with
/// `--max-points-per-trajectory` points is about 170 KiB.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 1 << 20;
/// Default `--max-streams`.
pub const DEFAULT_MAX_STREAMS: usize = 1024;

/// `--max-predict-calls` by default: half the machine's cores, at least 1.
pub fn default_max_predict_calls() -> usize {
    std::thread::available_parallelism().map_or(1, |n| (n.get() / 2).max(1))
}
/// Default `--shutdown-grace`.
pub const DEFAULT_SHUTDOWN_GRACE: Duration = Duration::from_secs(10);
/// Default `--default-step` (seconds between predicted samples).
pub const DEFAULT_STEP_S: f64 = 0.005;
/// Default `--default-horizon` (seconds predicted past the latest point).
pub const DEFAULT_HORIZON_S: f64 = 2.0;
/// Default `--max-samples`.
pub const DEFAULT_MAX_SAMPLES: usize = 4096;
/// Default `--stream-buffer`, the response queue of one stream (tonic's streaming example uses 128).
pub const DEFAULT_STREAM_BUFFER: usize = 128;

/// The method a trajectory gets when its options name none (METHOD_UNSPECIFIED).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum DefaultMethod {
    /// Each look-ahead's x, y and z from the method that was most accurate there on the model's
    /// training flights (runs the methods it picks: more CPU than any one of them).
    #[default]
    Auto,
    /// The seed paper's method (cheapest per point).
    Seed,
    /// The seed's closed forms with all nine constants fitted.
    #[value(name = "seed_free")]
    SeedFree,
    /// Drag + Magnus fitted by Levenberg-Marquardt.
    Physics,
    /// Constant acceleration: a least-squares parabola per axis (the simplest baseline).
    Parabola,
}

impl DefaultMethod {
    pub fn method(self) -> balltraj_predictor::Method {
        match self {
            DefaultMethod::Auto => balltraj_predictor::Method::Auto,
            DefaultMethod::Seed => balltraj_predictor::Method::SeedMlp,
            DefaultMethod::SeedFree => balltraj_predictor::Method::SeedFit,
            DefaultMethod::Physics => balltraj_predictor::Method::Physics,
            DefaultMethod::Parabola => balltraj_predictor::Method::Parabola,
        }
    }
}

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines, for a terminal.
    #[default]
    Human,
    /// One JSON object per line, for log collectors.
    Json,
}

/// Flags of `balltraj-server` (serve).
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct Config {
    /// Model registry directory, laid out as <registry>/<ball_type>/<version>/{model.toml,
    /// weights.safetensors}. Read at start, on SIGHUP and on the Reload RPC.
    #[arg(long, env = "BALLTRAJ_REGISTRY", default_value = "models")]
    pub registry: PathBuf,

    /// Address of the gRPC listener (balltraj.v1.Predictor, grpc.health.v1, reflection).
    /// Use 0.0.0.0:50051 in a container so that probes and the Service can reach it.
    #[arg(long, env = "BALLTRAJ_LISTEN", default_value = DEFAULT_LISTEN)]
    pub listen: SocketAddr,

    /// Address of the Prometheus listener (GET /metrics). A separate port keeps scrapes off the
    /// gRPC path and out of the public Service. Unset: no metrics listener.
    #[arg(long, env = "BALLTRAJ_METRICS_LISTEN")]
    pub metrics_listen: Option<SocketAddr>,

    /// A trajectory with no request for this long is dropped, so that a vision system that loses a
    /// ball without sending `end` does not leak sessions; a later point for it is answered with
    /// TRAJECTORY_EXPIRED. Seconds, or with a unit (500ms, 10s, 2m); 0 turns expiry off.
    #[arg(long, env = "BALLTRAJ_SESSION_IDLE", default_value = "10s", value_parser = parse_duration)]
    pub session_idle: Duration,

    /// Open trajectories one court may hold at once; bounds what one misbehaving court can take from
    /// the others. Answered inline with LIMIT_EXCEEDED.
    #[arg(long, env = "BALLTRAJ_MAX_SESSIONS_PER_COURT", default_value_t = DEFAULT_MAX_SESSIONS_PER_COURT)]
    pub max_sessions_per_court: usize,

    /// Open trajectories in the whole server; bounds its memory (about 80-180 KiB each, up to 0.6 MiB
    /// at the default --max-points-per-trajectory: size it to the memory you give the server).
    /// Answered inline with LIMIT_EXCEEDED.
    #[arg(long, env = "BALLTRAJ_MAX_SESSIONS", default_value_t = DEFAULT_MAX_SESSIONS)]
    pub max_sessions: usize,

    /// Points one trajectory may receive (and points a Predict request may carry); bounds a session's
    /// buffer and the cost of one update. Further points are answered with LIMIT_EXCEEDED.
    #[arg(long, env = "BALLTRAJ_MAX_POINTS_PER_TRAJECTORY", default_value_t = DEFAULT_MAX_POINTS_PER_TRAJECTORY)]
    pub max_points_per_trajectory: usize,

    /// Largest encoded request message accepted, bytes; a larger one ends its stream (or call) with
    /// OUT_OF_RANGE before it is buffered whole.
    #[arg(long, env = "BALLTRAJ_MAX_MESSAGE_BYTES", default_value_t = DEFAULT_MAX_MESSAGE_BYTES)]
    pub max_message_bytes: usize,

    /// Track streams open at once in the whole server; a further one is refused with
    /// RESOURCE_EXHAUSTED. Each stream is one task with its own session map and response queue.
    #[arg(long, env = "BALLTRAJ_MAX_STREAMS", default_value_t = DEFAULT_MAX_STREAMS)]
    pub max_streams: usize,

    /// Unary Predict calls computed at once; further calls wait their turn. A cold call costs up
    /// to milliseconds and runs beside the Track streams' workers, so this bounds the CPU one-shot
    /// callers can take from the courts. Default: half the machine's cores, at least 1.
    #[arg(long, env = "BALLTRAJ_MAX_PREDICT_CALLS", default_value_t = default_max_predict_calls())]
    pub max_predict_calls: usize,

    /// On SIGTERM or Ctrl-C the server stops accepting, answers what it has read, ends every stream
    /// with UNAVAILABLE and exits; after this long it exits even if clients have not gone.
    /// Keep it below the orchestrator's kill timeout (Kubernetes: terminationGracePeriodSeconds).
    #[arg(long, env = "BALLTRAJ_SHUTDOWN_GRACE", default_value = "10s", value_parser = parse_duration)]
    pub shutdown_grace: Duration,

    /// Log line format: human (default) or json.
    #[arg(long, env = "BALLTRAJ_LOG_FORMAT", value_enum, default_value_t = LogFormat::Human)]
    pub log_format: LogFormat,

    /// Seconds between predicted samples when a trajectory's options do not say.
    #[arg(long, env = "BALLTRAJ_DEFAULT_STEP", default_value_t = DEFAULT_STEP_S)]
    pub default_step: f64,

    /// Seconds predicted past the latest point when a trajectory's options do not say.
    #[arg(long, env = "BALLTRAJ_DEFAULT_HORIZON", default_value_t = DEFAULT_HORIZON_S)]
    pub default_horizon: f64,

    /// Prediction method of trajectories whose options name none. auto is the most accurate; a server
    /// whose CPU is the limit (many courts per core) may trade accuracy for throughput with seed.
    #[arg(long, env = "BALLTRAJ_DEFAULT_METHOD", value_enum, default_value_t = DefaultMethod::Auto)]
    pub default_method: DefaultMethod,

    /// Most predicted samples one prediction may hold (horizon / step + 1); bounds the size of every
    /// response. Options asking for more are answered with INVALID_ARGUMENT.
    #[arg(long, env = "BALLTRAJ_MAX_SAMPLES", default_value_t = DEFAULT_MAX_SAMPLES)]
    pub max_samples: usize,

    /// Responses one stream may queue for a slow reader; when full the server stops reading that
    /// stream's requests (backpressure), so memory stays bounded.
    #[arg(long, env = "BALLTRAJ_STREAM_BUFFER", default_value_t = DEFAULT_STREAM_BUFFER)]
    pub stream_buffer: usize,

    /// TOML file of per-court bounce surfaces: a table or court is rarely level in its camera's
    /// frame, and each court's vision system has its own frame, so the plane the ball bounces on is a
    /// property of the court, not of the ball type. One table per court id:
    /// `[courts.<court_id>]` with `z0`, `slope_x`, `slope_y` (the ball centre's contact plane
    /// z = z0 + slope_x x + slope_y y, metres) and/or `kind` (the kind of surface, a model's
    /// `[surfaces.<name>]`: `clay`; a model that does not name it bounces on its own). A
    /// trajectory's own `surface` (and `options.surface_kind`) overrides its court's, which
    /// overrides the model's default. Read once at start; a bad file stops the server.
    #[arg(long, env = "BALLTRAJ_COURTS")]
    pub courts: Option<PathBuf>,
}

/// A flag value that parsed but makes no sense.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("--{flag} must be at least 1 (got {value})")]
    Zero { flag: &'static str, value: usize },
    #[error("--{flag} must be finite and positive (got {value})")]
    NotPositive { flag: &'static str, value: f64 },
    #[error(
        "--default-horizon / --default-step gives {samples} samples, more than --max-samples {max}"
    )]
    TooManySamples { samples: usize, max: usize },
}

impl Config {
    /// The defaults of every flag with this registry: what `balltraj-server --registry <dir>` runs
    /// with when no environment variable is set. For tests and embedding.
    pub fn with_registry(registry: impl Into<PathBuf>) -> Self {
        Self {
            registry: registry.into(),
            // The literal is a valid socket address (checked by the config tests).
            listen: DEFAULT_LISTEN
                .parse()
                .unwrap_or(SocketAddr::from(([127, 0, 0, 1], 50051))),
            metrics_listen: None,
            session_idle: DEFAULT_SESSION_IDLE,
            max_sessions_per_court: DEFAULT_MAX_SESSIONS_PER_COURT,
            max_sessions: DEFAULT_MAX_SESSIONS,
            max_points_per_trajectory: DEFAULT_MAX_POINTS_PER_TRAJECTORY,
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
            max_streams: DEFAULT_MAX_STREAMS,
            max_predict_calls: default_max_predict_calls(),
            shutdown_grace: DEFAULT_SHUTDOWN_GRACE,
            log_format: LogFormat::Human,
            default_step: DEFAULT_STEP_S,
            default_horizon: DEFAULT_HORIZON_S,
            default_method: DefaultMethod::Auto,
            max_samples: DEFAULT_MAX_SAMPLES,
            stream_buffer: DEFAULT_STREAM_BUFFER,
            courts: None,
        }
    }

    /// Checks what the types cannot: counts at least 1, times finite and positive, default options
    /// within `--max-samples`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (flag, value) in [
            ("max-sessions-per-court", self.max_sessions_per_court),
            ("max-sessions", self.max_sessions),
            ("max-points-per-trajectory", self.max_points_per_trajectory),
            ("max-message-bytes", self.max_message_bytes),
            ("max-streams", self.max_streams),
            ("max-predict-calls", self.max_predict_calls),
            ("max-samples", self.max_samples),
            ("stream-buffer", self.stream_buffer),
        ] {
            if value == 0 {
                return Err(ConfigError::Zero { flag, value });
            }
        }
        for (flag, value) in [
            ("default-step", self.default_step),
            ("default-horizon", self.default_horizon),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError::NotPositive { flag, value });
            }
        }
        let samples = sample_count(self.default_horizon, self.default_step);
        if samples > self.max_samples {
            return Err(ConfigError::TooManySamples {
                samples,
                max: self.max_samples,
            });
        }
        Ok(())
    }
}

/// Samples a prediction of `horizon` seconds every `step` seconds can hold (both ends counted),
/// saturating for absurd ratios. Both are finite and positive.
pub fn sample_count(horizon: f64, step: f64) -> usize {
    let n = (horizon / step).floor() + 2.0;
    if n.is_finite() && n < usize::MAX as f64 {
        n as usize
    } else {
        usize::MAX
    }
}

/// Parses "10", "10s", "500ms", "2m", "1.5s" into a duration.
pub fn parse_duration(text: &str) -> Result<Duration, String> {
    let text = text.trim();
    let split = text
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(text.len());
    let (number, unit) = text.split_at(split);
    let value: f64 = number
        .parse()
        .map_err(|_| format!("`{text}` is not a duration (try 10s, 500ms)"))?;
    let scale = match unit.trim() {
        "" | "s" => 1.0,
        "ms" => 1e-3,
        "m" | "min" => 60.0,
        other => {
            return Err(format!(
                "unknown unit `{other}` in `{text}` (use ms, s or m)"
            ));
        }
    };
    Duration::try_from_secs_f64(value * scale).map_err(|e| format!("`{text}`: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        config: Config,
    }

    #[test]
    fn clap_defaults_equal_with_registry() {
        let cli = Cli::try_parse_from(["balltraj-server", "--registry", "r"]).unwrap();
        // Environment variables of the test process could change the parse; none are set in CI.
        if std::env::vars().all(|(k, _)| !k.starts_with("BALLTRAJ_")) {
            assert_eq!(cli.config, Config::with_registry("r"));
        }
        assert_eq!(
            Config::with_registry("r").listen.to_string(),
            DEFAULT_LISTEN
        );
        assert_eq!(Config::with_registry("r").validate(), Ok(()));
    }

    #[test]
    fn durations_parse_with_units() {
        assert_eq!(parse_duration("10"), Ok(Duration::from_secs(10)));
        assert_eq!(parse_duration("10s"), Ok(Duration::from_secs(10)));
        assert_eq!(parse_duration("250ms"), Ok(Duration::from_millis(250)));
        assert_eq!(parse_duration("2m"), Ok(Duration::from_secs(120)));
        assert_eq!(parse_duration("0"), Ok(Duration::ZERO));
        assert!(parse_duration("ten").is_err());
        assert!(parse_duration("5h").is_err());
        assert!(parse_duration("-1s").is_err());
    }

    #[test]
    fn validation_names_the_flag() {
        let mut c = Config::with_registry("r");
        c.max_streams = 0;
        assert_eq!(
            c.validate(),
            Err(ConfigError::Zero {
                flag: "max-streams",
                value: 0
            })
        );
        let mut c = Config::with_registry("r");
        c.max_predict_calls = 0;
        assert_eq!(
            c.validate(),
            Err(ConfigError::Zero {
                flag: "max-predict-calls",
                value: 0
            })
        );
        assert!(default_max_predict_calls() >= 1);
        let mut c = Config::with_registry("r");
        c.default_step = f64::NAN;
        assert!(matches!(
            c.validate(),
            Err(ConfigError::NotPositive {
                flag: "default-step",
                ..
            })
        ));
        let mut c = Config::with_registry("r");
        c.default_step = 1e-6;
        assert!(matches!(
            c.validate(),
            Err(ConfigError::TooManySamples { samples, max: DEFAULT_MAX_SAMPLES }) if samples > 1_999_000
        ));
    }
}
