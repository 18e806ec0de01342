//! Shared helpers of the end-to-end tests: a registry of models built in code and written into a
//! temporary directory, the real server started in-process on `127.0.0.1:0` and stopped with a
//! oneshot, simulated flights, and small request builders. No fixed ports, no sleeps.
#![forbid(unsafe_code)]

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use balltraj_client::{BalltrajClient, ConnectOptions};
use balltraj_predictor::model::{BallConstants, SeedModel};
use balltraj_predictor::physics::{Aero, BallState, rk4_step};
use balltraj_proto::v1;
use balltraj_server::{Config, Listeners, ServeError};
use nalgebra::Vector3;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// The ball type every test registry holds.
pub const BALL: &str = "test_ball";

/// A model of `ball_type`/`version` built in code (constant MLP output `targets`), not trained.
pub fn test_model(ball_type: &str, version: &str, targets: [f64; 3]) -> SeedModel {
    let constants = BallConstants {
        c_y2: -1.87,
        c_z3: -12.0,
    };
    let mut model = SeedModel::with_constant_targets(ball_type, constants, targets);
    model.version = version.to_owned();
    model
}

/// Writes `model` as `<root>/<ball_type>/<version>/{model.toml,weights.safetensors}` (no weights
/// file for a model without the seed network).
pub fn write_model(root: &Path, model: &SeedModel) -> PathBuf {
    let dir = root.join(&model.ball_type).join(&model.version);
    std::fs::create_dir_all(&dir).expect("create model dir");
    let (toml, weights) = model.to_parts().expect("encode test model");
    std::fs::write(dir.join("model.toml"), toml).expect("write model.toml");
    if model.net.is_some() {
        std::fs::write(dir.join("weights.safetensors"), weights).expect("write weights");
    }
    dir
}

/// Writes a model directory whose `model.toml` is not a model.
pub fn write_broken_model(root: &Path, ball_type: &str, version: &str) -> PathBuf {
    let dir = root.join(ball_type).join(version);
    std::fs::create_dir_all(&dir).expect("create model dir");
    std::fs::write(dir.join("model.toml"), "this is = not [ a model").expect("write model.toml");
    std::fs::write(dir.join("weights.safetensors"), b"garbage").expect("write weights");
    dir
}

/// A temporary registry holding `BALL` version "1".
/// Replay options that stream every recording through `server` with `method` on `courts` courts,
/// as fast as it answers, scoring the replay metric's remaining times (the tests change what
/// they need with `..`).
pub fn replay_options(
    server: &TestServer,
    method: v1::Method,
    courts: usize,
) -> balltraj_client::replay::ReplayOptions {
    balltraj_client::replay::ReplayOptions {
        server: server.endpoint(),
        connect: ConnectOptions::default(),
        ball: None,
        courts,
        speed: balltraj_client::replay::Speed::Max,
        method,
        progress: false,
        keep_for_plots: 0,
        remaining_ms: balltraj_client::accuracy::REMAINING_MS.to_vec(),
        truth_noise_m: 0.0,
        intercepts: Vec::new(),
        surface: None,
        surface_kind: None,
    }
}

pub fn registry_with_one_model() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    write_model(dir.path(), &test_model(BALL, "1", [0.0, 0.0, 0.0]));
    dir
}

/// A server running in this process.
pub struct TestServer {
    pub addr: SocketAddr,
    pub metrics_addr: SocketAddr,
    shutdown: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<Result<(), ServeError>>>,
}

impl TestServer {
    /// Starts the server on `127.0.0.1:0` (and metrics on another port 0) with `config`.
    pub async fn start(config: Config) -> TestServer {
        let grpc = TcpListener::bind("127.0.0.1:0").await.expect("bind grpc");
        let metrics = TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind metrics");
        let addr = grpc.local_addr().expect("grpc addr");
        let metrics_addr = metrics.local_addr().expect("metrics addr");
        let (tx, rx) = oneshot::channel::<()>();
        let listeners = Listeners {
            grpc,
            metrics: Some(metrics),
        };
        let task = tokio::spawn(balltraj_server::serve(config, listeners, async {
            let _ = rx.await;
        }));
        TestServer {
            addr,
            metrics_addr,
            shutdown: Some(tx),
            task: Some(task),
        }
    }

    /// Starts the server with default flags on `registry`, changed by `adjust`.
    pub async fn start_with(registry: &Path, adjust: impl FnOnce(&mut Config)) -> TestServer {
        let mut config = Config::with_registry(registry);
        adjust(&mut config);
        Self::start(config).await
    }

    pub fn endpoint(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// A connected client (the real client crate).
    pub async fn client(&self) -> BalltrajClient {
        BalltrajClient::connect(&self.endpoint(), ConnectOptions::default())
            .await
            .expect("connect to test server")
    }

    /// Signals shutdown and waits for `serve` to return.
    pub async fn stop(mut self) -> Result<(), ServeError> {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        match self.task.take() {
            Some(task) => task.await.expect("server task panicked"),
            None => Ok(()),
        }
    }

    /// Sends the shutdown signal without waiting.
    pub fn begin_shutdown(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
    }

    /// Waits for `serve` to return (after [`TestServer::begin_shutdown`]).
    pub async fn join(mut self) -> Result<(), ServeError> {
        match self.task.take() {
            Some(task) => task.await.expect("server task panicked"),
            None => Ok(()),
        }
    }

    /// The Prometheus text of `GET /metrics`.
    pub async fn metrics_text(&self) -> String {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let mut socket = tokio::net::TcpStream::connect(self.metrics_addr)
            .await
            .expect("connect metrics");
        socket
            .write_all(b"GET /metrics HTTP/1.1\r\nhost: test\r\n\r\n")
            .await
            .expect("write");
        let mut reply = String::new();
        socket
            .read_to_string(&mut reply)
            .await
            .expect("read metrics");
        reply
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
    }
}

/// A simulated flight: `n` points `dt` apart from `start_t`, gravity and drag, launched from
/// `origin` with `velocity` (metres, m/s).
pub fn flight(
    n: usize,
    dt: f64,
    start_t: f64,
    origin: [f64; 3],
    velocity: [f64; 3],
) -> Vec<balltraj_predictor::Point> {
    let aero = Aero {
        drag_k: 0.12,
        magnus_k: 0.0,
        spin_decay: 0.0,
    };
    let mut state = BallState {
        pos: Vector3::from(origin),
        vel: Vector3::from(velocity),
        spin: Vector3::zeros(),
    };
    let mut points = Vec::with_capacity(n);
    for i in 0..n {
        points.push(balltraj_predictor::Point::new(
            start_t + i as f64 * dt,
            state.pos.x,
            state.pos.y,
            state.pos.z,
        ));
        state = rk4_step(&aero, &state, dt);
    }
    points
}

/// A typical flight of `n` points at 220 points per second, varied by `k`.
pub fn typical_flight(n: usize, k: u32) -> Vec<balltraj_predictor::Point> {
    let k = f64::from(k);
    flight(
        n,
        1.0 / 220.0,
        1000.0 + k,
        [0.0, 0.1 * k, 1.0],
        [7.0 + 0.3 * k, 0.5 - 0.1 * k, 3.0 + 0.2 * k],
    )
}

pub fn wire(p: &balltraj_predictor::Point) -> v1::Point {
    v1::Point {
        t: p.t,
        x: p.x,
        y: p.y,
        z: p.z,
    }
}

/// A request of `trajectory` on `court` with `point`, ball type set (as on a first point).
pub fn point_request(
    court: &str,
    trajectory: &str,
    seq: u64,
    point: v1::Point,
) -> v1::TrackRequest {
    v1::TrackRequest {
        court_id: court.to_owned(),
        trajectory_id: trajectory.to_owned(),
        ball_type: BALL.to_owned(),
        point: Some(point),
        seq,
        ..Default::default()
    }
}

/// The prediction of a response, or a panic naming what came instead (test helper).
pub fn prediction(r: &v1::TrackResponse) -> &v1::Prediction {
    match &r.result {
        Some(v1::track_response::Result::Prediction(p)) => p,
        other => panic!("expected a prediction for seq {}, got {other:?}", r.seq),
    }
}

/// The inline error of a response, or a panic naming what came instead (test helper).
pub fn point_error(r: &v1::TrackResponse) -> (v1::ErrorCode, &str) {
    match &r.result {
        Some(v1::track_response::Result::Error(e)) => (
            v1::ErrorCode::try_from(e.code).unwrap_or(v1::ErrorCode::Unspecified),
            e.message.as_str(),
        ),
        other => panic!("expected an error for seq {}, got {other:?}", r.seq),
    }
}

/// A prediction with its server-side timing cleared, for comparing runs.
pub fn without_timing(p: &v1::Prediction) -> v1::Prediction {
    v1::Prediction {
        compute_us: 0,
        ..p.clone()
    }
}

/// Sends `requests` on one fresh stream and collects one response per request.
pub async fn exchange(
    server: &TestServer,
    requests: Vec<v1::TrackRequest>,
) -> Vec<v1::TrackResponse> {
    let mut client = server.client().await;
    let (sender, mut stream) = client.track().await.expect("open track");
    let n = requests.len();
    let send = async move {
        for r in requests {
            sender.send(r).await.expect("send");
        }
    };
    let receive = async {
        let mut out = Vec::with_capacity(n);
        while out.len() < n {
            out.push(
                stream
                    .next()
                    .await
                    .expect("stream ended early")
                    .expect("stream status"),
            );
        }
        out
    };
    let ((), responses) = tokio::join!(send, receive);
    responses
}

/// The prediction after the last of `points`, streamed as a session does: every prefix, one warm
/// start carried along. Errors on early prefixes (too few points) are answered inline by the server;
/// here only the last answer counts.
pub fn streamed(
    model: &SeedModel,
    points: &[balltraj_predictor::Point],
    options: &balltraj_predictor::PredictOptions,
) -> balltraj_predictor::Prediction {
    let mut warm = balltraj_predictor::WarmStart::default();
    let mut out = balltraj_predictor::Prediction::default();
    for n in 1..=points.len() {
        let _ = balltraj_predictor::predict(model, &points[..n], options, &mut warm, &mut out);
    }
    out
}

/// Cases a property test of this crate runs: `BALLTRAJ_FUZZ_CASES`, else 64 (what CI runs).
pub fn fuzz_cases() -> u32 {
    std::env::var("BALLTRAJ_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64)
}

/// The shipped registry, `models/` at the workspace root.
pub fn shipped_registry_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("models")
}

/// The shipped registry, loaded once per test binary (for tests that drive the sessions directly).
pub fn shipped_registry() -> &'static balltraj_server::RegistryHandle {
    static REGISTRY: std::sync::OnceLock<balltraj_server::RegistryHandle> =
        std::sync::OnceLock::new();
    REGISTRY.get_or_init(|| {
        let scan = balltraj_server::Registry::load(&shipped_registry_dir())
            .expect("the shipped registry loads");
        balltraj_server::RegistryHandle::new(shipped_registry_dir(), scan.registry)
    })
}

/// The ball type of the physics-only model in [`shipped_and_physics_only_registry`].
pub const PHYSICS_ONLY_BALL: &str = "physics_only_tennis";

/// The shipped registry plus [`PHYSICS_ONLY_BALL`], a model of the catalogue tennis ball's physics
/// alone (no seed network, no weights file), copied into a temporary directory once per test binary.
pub fn shipped_and_physics_only_registry() -> &'static balltraj_server::RegistryHandle {
    static REGISTRY: std::sync::OnceLock<(tempfile::TempDir, balltraj_server::RegistryHandle)> =
        std::sync::OnceLock::new();
    &REGISTRY
        .get_or_init(|| {
            let dir = tempfile::tempdir().expect("tempdir");
            for ball in std::fs::read_dir(shipped_registry_dir()).expect("models/") {
                let ball = ball.expect("entry").path();
                let Ok(versions) = std::fs::read_dir(&ball) else {
                    continue;
                };
                for version in versions {
                    let src = version.expect("entry").path();
                    let name = |p: &Path| p.file_name().expect("a name").to_owned();
                    let dst = dir.path().join(name(&ball)).join(name(&src));
                    std::fs::create_dir_all(&dst).expect("create");
                    for f in ["model.toml", "weights.safetensors"] {
                        // A model of a ball's physics alone has no weights file.
                        if src.join(f).exists() {
                            std::fs::copy(src.join(f), dst.join(f)).expect("copy a model file");
                        }
                    }
                }
            }
            let mut ball = balltraj_predictor::physics_model::BallPhysics::from_catalogue(
                &balltraj_predictor::physics::balls::TENNIS,
            );
            ball.ball_type = PHYSICS_ONLY_BALL.to_owned();
            let model = balltraj_predictor::physics_model::physics_model(&ball)
                .expect("the catalogue makes a model");
            write_model(dir.path(), &model);
            let scan = balltraj_server::Registry::load(dir.path()).expect("the registry loads");
            assert!(scan.refused.is_empty(), "{:?}", scan.refused);
            let handle = balltraj_server::RegistryHandle::new(dir.path().to_owned(), scan.registry);
            (dir, handle)
        })
        .1
}

/// Whether a value's `{:?}` text holds a NaN or an infinity anywhere (fields, arrays, nested
/// messages): every token between separators is compared, so `[inf, 1.0]` and `x: NaN` both count.
pub fn non_finite_in(debug: &str) -> bool {
    debug
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '-' || c == '.' || c == '_'))
        .any(|token| matches!(token, "NaN" | "-NaN" | "inf" | "-inf"))
}

#[cfg(test)]
mod tests {
    use super::non_finite_in;

    #[test]
    fn non_finite_numbers_are_found_wherever_they_are() {
        for bad in [
            format!("{:?}", [1.0, f64::INFINITY]),
            format!("{:?}", vec![f64::NEG_INFINITY]),
            format!("{:?}", (1, f64::NAN)),
            format!("{:?}", Some(-f64::NAN)),
        ] {
            assert!(non_finite_in(&bad), "{bad}");
        }
        for good in [
            format!("{:?}", [1.0, -2.5e-300, 1e300]),
            "Info { inflight: 1.0, nan_count: 0, info: \"inf_x\" }".to_owned(),
        ] {
            assert!(!non_finite_in(&good), "{good}");
        }
    }
}
