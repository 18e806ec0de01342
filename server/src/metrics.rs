//! Prometheus metrics: counters and gauges the per-point path touches with single atomic operations
//! (label children are resolved once, at construction), and a tiny HTTP/1.1 responder for
//! `GET /metrics` on its own listener. The metrics never decide anything the service does.
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use balltraj_proto::v1::ErrorCode;
use prometheus_client::encoding::{EncodeLabelSet, EncodeMetric, MetricEncoder};
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::{MetricType, TypedMetric};
use prometheus_client::registry::Registry;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

/// Why a session was closed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloseReason {
    /// The client sent `end`.
    Ended,
    /// Idle longer than `--session-idle`.
    Expired,
    /// Its stream ended, broke or was shut down.
    StreamClosed,
}

impl CloseReason {
    const ALL: [CloseReason; 3] = [
        CloseReason::Ended,
        CloseReason::Expired,
        CloseReason::StreamClosed,
    ];

    pub const fn as_str(self) -> &'static str {
        match self {
            CloseReason::Ended => "ended",
            CloseReason::Expired => "expired",
            CloseReason::StreamClosed => "stream_closed",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Hash, EncodeLabelSet)]
struct CodeLabel {
    code: &'static str,
}

#[derive(Debug, Clone, PartialEq, Eq, Hash, EncodeLabelSet)]
struct ReasonLabel {
    reason: &'static str,
}

/// Upper bounds of the latency buckets, microseconds (10 us .. 50 ms).
const LATENCY_BOUNDS_US: [u64; 14] = [
    10, 25, 50, 100, 200, 300, 500, 750, 1000, 2000, 5000, 10_000, 20_000, 50_000,
];

/// A histogram of microsecond durations made of atomics only (prometheus-client's own histogram
/// takes a write lock per observation). Clones share the counts.
#[derive(Debug, Default, Clone)]
pub struct LatencyHistogram {
    inner: Arc<HistogramCells>,
}

#[derive(Debug, Default)]
struct HistogramCells {
    /// Per bucket (non-cumulative); the last one is +Inf.
    buckets: [AtomicU64; LATENCY_BOUNDS_US.len() + 1],
    sum_us: AtomicU64,
    count: AtomicU64,
}

impl LatencyHistogram {
    pub fn observe_us(&self, us: u64) {
        let i = LATENCY_BOUNDS_US
            .iter()
            .position(|&b| us <= b)
            .unwrap_or(LATENCY_BOUNDS_US.len());
        let cells = &*self.inner;
        cells.buckets[i].fetch_add(1, Ordering::Relaxed);
        cells.sum_us.fetch_add(us, Ordering::Relaxed);
        cells.count.fetch_add(1, Ordering::Relaxed);
    }

    pub fn count(&self) -> u64 {
        self.inner.count.load(Ordering::Relaxed)
    }
}

impl TypedMetric for LatencyHistogram {
    const TYPE: MetricType = MetricType::Histogram;
}

impl EncodeMetric for LatencyHistogram {
    fn encode(&self, mut encoder: MetricEncoder) -> Result<(), std::fmt::Error> {
        let mut buckets = [(0.0, 0u64); LATENCY_BOUNDS_US.len() + 1];
        for (i, slot) in buckets.iter_mut().enumerate() {
            let bound = LATENCY_BOUNDS_US
                .get(i)
                .map_or(f64::INFINITY, |&us| us as f64 * 1e-6);
            *slot = (bound, self.inner.buckets[i].load(Ordering::Relaxed));
        }
        let sum = self.inner.sum_us.load(Ordering::Relaxed) as f64 * 1e-6;
        encoder.encode_histogram::<prometheus_client::encoding::NoLabelSet>(
            sum,
            self.count(),
            &buckets,
            None,
        )
    }

    fn metric_type(&self) -> MetricType {
        Self::TYPE
    }
}

/// Every metric the server keeps.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    /// Requests that carried a point.
    pub points: Counter,
    point_errors: Vec<Counter>,
    pub active_sessions: Gauge,
    sessions_closed: [Counter; 3],
    pub active_streams: Gauge,
    pub predict_calls: Counter,
    pub reloads: Counter,
    /// Responses that waited for a full stream queue (a slow reader).
    pub backpressure_waits: Counter,
    pub latency: LatencyHistogram,
    /// Unary Predict calls waiting for a slot (`--max-predict-calls`).
    pub predict_waiting: Gauge,
    /// Server-side time of one Predict call from its slot (kept apart from the per-point latency).
    pub predict_latency: LatencyHistogram,
}

impl Metrics {
    pub fn new() -> Self {
        let mut registry = Registry::with_prefix("balltraj");
        let points = Counter::default();
        registry.register(
            "points",
            "Track requests that carried a point",
            points.clone(),
        );

        let errors = Family::<CodeLabel, Counter>::default();
        let point_errors = (0..=ErrorCode::PredictionFailed as i32)
            .map(|c| {
                let name = ErrorCode::try_from(c).map_or("unknown", |c| c.as_str_name());
                errors.get_or_create(&CodeLabel { code: name }).clone()
            })
            .collect();
        registry.register(
            "point_errors",
            "Track requests answered with an inline PointError, by code",
            errors,
        );

        let active_sessions = Gauge::default();
        registry.register(
            "active_sessions",
            "Open trajectories in all streams",
            active_sessions.clone(),
        );

        let closed = Family::<ReasonLabel, Counter>::default();
        let sessions_closed = CloseReason::ALL.map(|r| {
            closed
                .get_or_create(&ReasonLabel { reason: r.as_str() })
                .clone()
        });
        registry.register("sessions_closed", "Trajectories closed, by reason", closed);

        let active_streams = Gauge::default();
        registry.register(
            "active_streams",
            "Open Track streams",
            active_streams.clone(),
        );
        let predict_calls = Counter::default();
        registry.register(
            "predict_calls",
            "One-shot Predict calls",
            predict_calls.clone(),
        );
        let reloads = Counter::default();
        registry.register("reloads", "Successful registry reloads", reloads.clone());

        let backpressure_waits = Counter::default();
        registry.register(
            "backpressure_waits",
            "Track responses that waited because the client read slower than it sent",
            backpressure_waits.clone(),
        );
        let latency = LatencyHistogram::default();
        registry.register(
            "prediction_latency_seconds",
            "Server-side time of one update: validation, prediction and encoding",
            latency.clone(),
        );
        let predict_waiting = Gauge::default();
        registry.register(
            "predict_waiting",
            "One-shot Predict calls waiting for a slot (--max-predict-calls)",
            predict_waiting.clone(),
        );
        let predict_latency = LatencyHistogram::default();
        registry.register(
            "predict_call_latency_seconds",
            "Server-side time of one Predict call once it has a slot: conditioning and prediction",
            predict_latency.clone(),
        );
        Self {
            registry,
            points,
            point_errors,
            active_sessions,
            sessions_closed,
            active_streams,
            predict_calls,
            reloads,
            backpressure_waits,
            latency,
            predict_waiting,
            predict_latency,
        }
    }

    pub fn point_error(&self, code: ErrorCode) {
        if let Some(c) = self.point_errors.get(code as usize) {
            c.inc();
        }
    }

    pub fn session_closed(&self, reason: CloseReason) {
        self.sessions_closed[reason as usize].inc();
    }

    /// The OpenMetrics text of every metric.
    pub fn encode(&self) -> String {
        let mut text = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut text, &self.registry);
        text
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

/// Answers `GET /metrics` on `listener` until the task is dropped; anything else gets 404.
pub async fn serve_metrics(listener: TcpListener, metrics: Arc<Metrics>) {
    loop {
        let Ok((mut socket, _)) = listener.accept().await else {
            continue;
        };
        let metrics = metrics.clone();
        tokio::spawn(async move {
            let mut head = [0u8; 2048];
            let mut len = 0;
            // Read until the end of the request head, or the buffer is full.
            while len < head.len() {
                match socket.read(&mut head[len..]).await {
                    Ok(0) | Err(_) => break,
                    Ok(n) => len += n,
                }
                if head[..len].windows(4).any(|w| w == b"\r\n\r\n") {
                    break;
                }
            }
            let request = &head[..len];
            let reply = if request.starts_with(b"GET /metrics ")
                || request.starts_with(b"GET /metrics?")
            {
                let body = metrics.encode();
                format!(
                    "HTTP/1.1 200 OK\r\ncontent-type: application/openmetrics-text; version=1.0.0; charset=utf-8\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
                    body.len()
                )
            } else {
                "HTTP/1.1 404 Not Found\r\ncontent-length: 0\r\nconnection: close\r\n\r\n"
                    .to_owned()
            };
            let _ = socket.write_all(reply.as_bytes()).await;
            let _ = socket.shutdown().await;
        });
    }
}
