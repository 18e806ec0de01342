//! balltraj-server: the gRPC service that predicts ball flight per streamed point.
//!
//! [`serve`] runs the whole server on listeners the caller bound (so tests run it in-process on
//! `127.0.0.1:0`): the `balltraj.v1.Predictor` service, gRPC health and reflection, Prometheus
//! metrics, reload on SIGHUP, and a graceful shutdown bounded by `--shutdown-grace`.
#![forbid(unsafe_code)]

pub mod config;
pub mod courts;
pub mod error;
pub mod metrics;
pub mod registry;
pub mod service;
pub mod session;
pub mod train;
pub mod wire;

use std::future::Future;
use std::sync::Arc;

use tokio::net::TcpListener;
use tokio::sync::watch;
use tonic::transport::server::TcpIncoming;
use tonic_health::ServingStatus;

pub use config::{Config, ConfigError, LogFormat};
pub use registry::{Registry, RegistryError, RegistryHandle};
pub use service::{PredictorRoutes, PredictorService};

/// The gRPC service name reported by health and reflection.
pub const SERVICE_NAME: &str = "balltraj.v1.Predictor";

/// Sockets the server answers on, bound by the caller.
#[derive(Debug)]
pub struct Listeners {
    pub grpc: TcpListener,
    /// `GET /metrics`; None runs no metrics endpoint.
    pub metrics: Option<TcpListener>,
}

impl Listeners {
    /// Binds `--listen` and `--metrics-listen`.
    pub async fn bind(config: &Config) -> Result<Self, ServeError> {
        let grpc = TcpListener::bind(config.listen)
            .await
            .map_err(|e| ServeError::Bind(config.listen, e))?;
        let metrics = match config.metrics_listen {
            Some(addr) => Some(
                TcpListener::bind(addr)
                    .await
                    .map_err(|e| ServeError::Bind(addr, e))?,
            ),
            None => None,
        };
        Ok(Self { grpc, metrics })
    }
}

/// Why the server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("invalid configuration: {0}")]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Registry(#[from] RegistryError),
    #[error(transparent)]
    Courts(#[from] courts::CourtsError),
    #[error("cannot bind {0}: {1}")]
    Bind(std::net::SocketAddr, std::io::Error),
    #[error("gRPC transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("reflection service: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error("start-up task failed: {0}")]
    Join(#[from] tokio::task::JoinError),
}

/// Runs the server until `shutdown` completes, then drains: health turns NOT_SERVING, no new
/// connections or streams are accepted, each stream answers what it has read and ends with
/// UNAVAILABLE "server shutting down", and the call returns once all are done or after
/// `--shutdown-grace`. Fails at start-up if the config is invalid or no model loads.
pub async fn serve(
    config: Config,
    listeners: Listeners,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServeError> {
    config.validate()?;
    let courts = Arc::new(match &config.courts {
        Some(path) => courts::Courts::load(path)?,
        None => courts::Courts::default(),
    });
    let root = config.registry.clone();
    let scan = tokio::task::spawn_blocking(move || Registry::load(&root)).await??;
    for (court, kind) in courts.kinds_no_model_names(&scan.registry) {
        tracing::warn!(
            court,
            kind,
            "the courts file names a surface kind no loaded model names: its balls bounce on their models' own surfaces"
        );
    }
    let registry = Arc::new(RegistryHandle::new(config.registry.clone(), scan.registry));
    let metrics = Arc::new(metrics::Metrics::new());
    let (drain_tx, drain_rx) = watch::channel(false);

    let predictor = PredictorService::new(
        &config,
        courts,
        registry.clone(),
        metrics.clone(),
        drain_rx.clone(),
    );
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_service_status(SERVICE_NAME, ServingStatus::Serving)
        .await;
    health.set_service_status("", ServingStatus::Serving).await;
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(balltraj_proto::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(balltraj_proto::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;

    let grpc_addr = listeners.grpc.local_addr().ok();
    let metrics_task = listeners.metrics.map(|l| {
        tracing::info!(addr = ?l.local_addr().ok(), "metrics listening");
        tokio::spawn(metrics::serve_metrics(l, metrics.clone()))
    });
    // Registered before the first connection is served: once a client has an answer, SIGHUP
    // reloads instead of taking the default action (terminate).
    let sighup_task = tokio::spawn(reload_on_sighup(
        hangup_signal(),
        registry.clone(),
        metrics.clone(),
    ));
    tracing::info!(addr = ?grpc_addr, registry = %config.registry.display(), "serving");

    let incoming = TcpIncoming::from(listeners.grpc).with_nodelay(Some(true));
    let mut stop_accepting = drain_rx.clone();
    let server = tonic::transport::Server::builder()
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(PredictorRoutes::new(predictor, config.max_message_bytes))
        .serve_with_incoming_shutdown(incoming, async move {
            let _ = stop_accepting.wait_for(|d| *d).await;
        });
    tokio::pin!(server);

    let result = tokio::select! {
        ended = &mut server => ended.map_err(ServeError::from),
        () = shutdown => {
            tracing::info!(grace = ?config.shutdown_grace, "shutting down: draining streams");
            health.set_service_status(SERVICE_NAME, ServingStatus::NotServing).await;
            health.set_service_status("", ServingStatus::NotServing).await;
            drain_tx.send_replace(true);
            match tokio::time::timeout(config.shutdown_grace, &mut server).await {
                Ok(ended) => ended.map_err(ServeError::from),
                Err(_) => {
                    tracing::warn!("shutdown grace elapsed with connections still open; exiting");
                    Ok(())
                }
            }
        }
    };
    if let Some(task) = metrics_task {
        task.abort();
    }
    sighup_task.abort();
    tracing::info!("stopped");
    result
}

#[cfg(unix)]
type Hangups = Option<tokio::signal::unix::Signal>;
#[cfg(not(unix))]
type Hangups = Option<()>;

#[cfg(unix)]
fn hangup_signal() -> Hangups {
    use tokio::signal::unix::{SignalKind, signal};
    match signal(SignalKind::hangup()) {
        Ok(s) => Some(s),
        Err(e) => {
            tracing::warn!(error = %e, "cannot listen for SIGHUP; reload only through the Reload RPC");
            None
        }
    }
}

#[cfg(not(unix))]
fn hangup_signal() -> Hangups {
    None
}

#[cfg(unix)]
async fn reload_on_sighup(
    hangups: Hangups,
    registry: Arc<RegistryHandle>,
    metrics: Arc<metrics::Metrics>,
) {
    let Some(mut hangups) = hangups else { return };
    while hangups.recv().await.is_some() {
        tracing::info!("SIGHUP: reloading the registry");
        let _ = service::reload_registry(registry.clone(), &metrics).await;
    }
}

#[cfg(not(unix))]
async fn reload_on_sighup(_: Hangups, _: Arc<RegistryHandle>, _: Arc<metrics::Metrics>) {}

/// Installs the tracing subscriber: `RUST_LOG` filter (default info), human or JSON lines.
pub fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    // try_init: a second call (tests, embedding) keeps the first subscriber.
    let _ = match format {
        LogFormat::Human => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}

/// Resolves on SIGTERM or Ctrl-C.
pub async fn termination_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => tracing::info!("Ctrl-C received"),
        () = term => tracing::info!("SIGTERM received"),
    }
}
