//! The `balltraj.v1.Predictor` service: a thin adapter between the wire and the sessions/predictor.
//! Each Track stream is one task that owns its sessions, reads a request, answers it inline and
//! queues the answer on a bounded channel; when the channel is full it stops reading (backpressure).
//!
//! [`PredictorRoutes`] is the service as mounted: Track goes through [`TrackCodec`], whose answers
//! are predictions the session already encoded (no `v1::Prediction` built per point, no samples
//! `Vec`, no `String` clones), every other method through the generated server.
use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::{Context, Poll};

use balltraj_proto::v1::predictor_server::{Predictor, PredictorServer};
use balltraj_proto::v1::{self, track_response};
use futures::{FutureExt, StreamExt};
use prost::Message;
use prost::bytes::{BufMut, Bytes, BytesMut};
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;
use tokio_stream::wrappers::ReceiverStream;
use tonic::body::Body;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::codegen::{BoxFuture, Service, http};
use tonic::server::{NamedService, StreamingService};
use tonic::{Request, Response, Status, Streaming};

use crate::config::Config;
use crate::courts::Courts;
use crate::error::ServiceError;
use crate::metrics::Metrics;
use crate::registry::{Refusal, RegistryError, RegistryHandle};
use crate::session::{Reply, SessionCounter, SessionSettings, StreamSessions, answer_predict};
use crate::wire::model_info;

/// What every stream task and call shares: read-mostly handles and atomic counters only.
#[derive(Debug)]
struct Shared {
    registry: Arc<RegistryHandle>,
    metrics: Arc<Metrics>,
    settings: Arc<SessionSettings>,
    sessions: Arc<SessionCounter>,
    open_streams: AtomicUsize,
    max_streams: usize,
    stream_buffer: usize,
    /// One permit per unary Predict computed at once (`--max-predict-calls`).
    predict_slots: Arc<tokio::sync::Semaphore>,
    draining: watch::Receiver<bool>,
}

/// The gRPC service. Cheap to clone.
#[derive(Debug, Clone)]
pub struct PredictorService {
    shared: Arc<Shared>,
}

impl PredictorService {
    /// `draining` turns true when the server starts its graceful shutdown.
    pub fn new(
        config: &Config,
        courts: Arc<Courts>,
        registry: Arc<RegistryHandle>,
        metrics: Arc<Metrics>,
        draining: watch::Receiver<bool>,
    ) -> Self {
        Self {
            shared: Arc::new(Shared {
                registry,
                metrics,
                settings: Arc::new(SessionSettings::new(config, courts)),
                sessions: Arc::new(SessionCounter::new(config.max_sessions)),
                open_streams: AtomicUsize::new(0),
                max_streams: config.max_streams,
                stream_buffer: config.stream_buffer,
                predict_slots: Arc::new(tokio::sync::Semaphore::new(config.max_predict_calls)),
                draining,
            }),
        }
    }

    /// Open sessions in all streams.
    pub fn open_sessions(&self) -> usize {
        self.shared.sessions.open()
    }
}

/// One slot of `--max-streams`, freed when its stream task ends.
struct StreamPermit {
    shared: Arc<Shared>,
}

impl StreamPermit {
    fn try_acquire(shared: &Arc<Shared>) -> Option<Self> {
        shared
            .open_streams
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < shared.max_streams).then_some(n + 1)
            })
            .ok()?;
        shared.metrics.active_streams.inc();
        Some(Self {
            shared: shared.clone(),
        })
    }
}

impl Drop for StreamPermit {
    fn drop(&mut self) {
        self.shared.open_streams.fetch_sub(1, Ordering::AcqRel);
        self.shared.metrics.active_streams.dec();
    }
}

/// One answer on a Track stream: a prediction the session encoded already (the per-point path), or
/// a message (an inline error, `Closed`: not the per-point path, so boxed) for the codec to encode
/// with prost.
#[derive(Debug, Clone, PartialEq)]
pub enum Answer {
    Encoded(Bytes),
    Message(Box<v1::TrackResponse>),
}

impl Answer {
    /// The answer as a message (decoding an encoded one): for the generated `Predictor::track`.
    pub fn into_message(self) -> Result<v1::TrackResponse, Status> {
        match self {
            Answer::Message(m) => Ok(*m),
            Answer::Encoded(bytes) => v1::TrackResponse::decode(bytes)
                .map_err(|e| Status::internal(format!("re-decoding a response: {e}"))),
        }
    }
}

type TrackItem = Result<Answer, Status>;

/// Capacity of a stream's encoding buffer: encoded responses are split off it and share its
/// allocation, so it is replaced about once per this many bytes of responses, not per response.
const ENCODE_BUFFER_BYTES: usize = 64 * 1024;

/// Requests one stream answers back to back from what has already arrived, before it looks at the
/// shutdown signal and its timers again.
const BATCH: usize = 64;

/// Longest a stream computes in one go before it yields to the other streams of its worker: a court
/// with a backlog (a burst, a cold re-check of ~1 ms) must not hold up every other court on that
/// thread. Cheap updates still batch; a long one yields right after it is answered.
const SLICE: std::time::Duration = std::time::Duration::from_micros(300);

/// One unit of a gauge for as long as it lives.
struct Waiting<'a>(&'a prometheus_client::metrics::gauge::Gauge);

impl<'a> Waiting<'a> {
    fn new(gauge: &'a prometheus_client::metrics::gauge::Gauge) -> Self {
        gauge.inc();
        Self(gauge)
    }
}

impl Drop for Waiting<'_> {
    fn drop(&mut self) {
        self.0.dec();
    }
}

/// Answers one request: exactly one response, echoing its ids and seq.
fn respond(
    sessions: &mut StreamSessions,
    req: v1::TrackRequest,
    shared: &Shared,
    buffer: &mut BytesMut,
) -> Answer {
    let now = Instant::now();
    if req.point.is_some() {
        shared.metrics.points.inc();
    }
    let result = match sessions.handle(&req, &shared.registry, now, buffer) {
        Ok(Reply::Prediction { compute_us }) => {
            shared.metrics.latency.observe_us(u64::from(compute_us));
            return Answer::Encoded(buffer.split().freeze());
        }
        Ok(Reply::Closed { points }) => track_response::Result::Closed(v1::Closed { points }),
        Err(e) => {
            shared.metrics.point_error(e.code());
            tracing::debug!(court_id = req.court_id, trajectory_id = req.trajectory_id, seq = req.seq, error = %e, "point refused");
            track_response::Result::Error((&e).into())
        }
    };
    Answer::Message(Box::new(v1::TrackResponse {
        court_id: req.court_id,
        trajectory_id: req.trajectory_id,
        seq: req.seq,
        result: Some(result),
    }))
}

/// The task of one Track stream. Ends when the client closes its side, the client goes away (a send
/// fails), the stream breaks, or the server drains; its sessions are freed when it ends.
async fn run_stream(
    mut inbound: Streaming<v1::TrackRequest>,
    tx: mpsc::Sender<TrackItem>,
    shared: Arc<Shared>,
    permit: StreamPermit,
) {
    let _permit = permit;
    let mut draining = shared.draining.clone();
    let mut sessions = StreamSessions::new(
        shared.settings.clone(),
        shared.sessions.clone(),
        shared.metrics.clone(),
    );
    let mut buffer = BytesMut::with_capacity(ENCODE_BUFFER_BYTES);
    // Both futures live across iterations: nothing per point registers a timer or takes a lock.
    let drained = async move {
        let _ = draining.wait_for(|d| *d).await;
    };
    tokio::pin!(drained);
    let sweep_timer = tokio::time::sleep_until(Instant::now());
    tokio::pin!(sweep_timer);
    let mut armed: Option<Instant> = None;
    loop {
        let due = sessions.next_sweep();
        if due != armed {
            if let Some(deadline) = due {
                sweep_timer.as_mut().reset(deadline);
            }
            armed = due;
        }
        tokio::select! {
            biased;
            () = &mut drained => {
                // Answer what has already arrived, then end the stream with a final status.
                while let Some(Ok(Some(req))) = inbound.message().now_or_never() {
                    let answer = respond(&mut sessions, req, &shared, &mut buffer);
                    if !send(&tx, Ok(answer), &shared.metrics).await {
                        return;
                    }
                }
                let _ = tx.send(Err(ServiceError::ShuttingDown.into())).await;
                return;
            }
            message = inbound.message() => {
                let mut message = message;
                let woke = Instant::now();
                // Then whatever else has already arrived, without going back to the select.
                for answered in 1..=BATCH {
                    match message {
                        Ok(Some(req)) => {
                            let answer = respond(&mut sessions, req, &shared, &mut buffer);
                            // A full channel blocks here, so no more requests are read: backpressure.
                            if !send(&tx, Ok(answer), &shared.metrics).await {
                                return;
                            }
                        }
                        Ok(None) => return,
                        Err(status) => {
                            tracing::debug!(%status, "track stream broke");
                            let _ = tx.send(Err(status)).await;
                            return;
                        }
                    }
                    if answered == BATCH || woke.elapsed() >= SLICE {
                        break;
                    }
                    match inbound.message().now_or_never() {
                        Some(next) => message = next,
                        None => break,
                    }
                }
                if woke.elapsed() >= SLICE {
                    tokio::task::yield_now().await;
                }
            }
            () = &mut sweep_timer, if armed.is_some() => {
                sessions.sweep(Instant::now());
                // The timer has fired; the next deadline (if any) re-arms it.
                armed = None;
            }
        }
    }
}

/// Queues one response; waits (counting the wait) while the queue is full. False: the client left.
async fn send(tx: &mpsc::Sender<TrackItem>, item: TrackItem, metrics: &Metrics) -> bool {
    match tx.try_send(item) {
        Ok(()) => true,
        Err(mpsc::error::TrySendError::Closed(_)) => false,
        Err(mpsc::error::TrySendError::Full(item)) => {
            metrics.backpressure_waits.inc();
            tx.send(item).await.is_ok()
        }
    }
}

/// Re-reads the registry on a blocking thread and swaps it in; logs the outcome.
pub async fn reload_registry(
    registry: Arc<RegistryHandle>,
    metrics: &Metrics,
) -> Result<Vec<Refusal>, RegistryError> {
    let joined = tokio::task::spawn_blocking(move || registry.reload()).await;
    let result = joined.unwrap_or_else(|e| {
        Err(RegistryError::Unreadable {
            path: Default::default(),
            reason: format!("reload task failed: {e}"),
        })
    });
    match &result {
        Ok(refused) => {
            metrics.reloads.inc();
            tracing::info!(refused = refused.len(), "registry reloaded");
        }
        Err(e) => {
            tracing::error!(error = %e, "registry reload failed; the previous models keep serving")
        }
    }
    result
}

fn list(registry: &RegistryHandle) -> Vec<v1::ModelInfo> {
    registry
        .current()
        .models()
        .map(|(is_default, m)| model_info(m, is_default))
        .collect()
}

impl PredictorService {
    /// Opens one Track stream: its task and the receiving end of its response queue.
    fn open_track(
        &self,
        request: Request<Streaming<v1::TrackRequest>>,
    ) -> Result<ReceiverStream<TrackItem>, Status> {
        if *self.shared.draining.borrow() {
            return Err(ServiceError::ShuttingDown.into());
        }
        let permit =
            StreamPermit::try_acquire(&self.shared).ok_or(ServiceError::TooManyStreams {
                limit: self.shared.max_streams,
            })?;
        let (tx, rx) = mpsc::channel(self.shared.stream_buffer);
        tokio::spawn(run_stream(
            request.into_inner(),
            tx,
            self.shared.clone(),
            permit,
        ));
        Ok(ReceiverStream::new(rx))
    }
}

fn as_message(item: TrackItem) -> Result<v1::TrackResponse, Status> {
    item.and_then(Answer::into_message)
}

/// The Track stream of the generated trait: the same stream, answers turned back into messages.
/// [`PredictorRoutes`] (what [`crate::serve`] mounts) does not go through it.
type MessageStream = futures::stream::Map<
    ReceiverStream<TrackItem>,
    fn(TrackItem) -> Result<v1::TrackResponse, Status>,
>;

#[tonic::async_trait]
impl Predictor for PredictorService {
    type TrackStream = MessageStream;

    async fn track(
        &self,
        request: Request<Streaming<v1::TrackRequest>>,
    ) -> Result<Response<Self::TrackStream>, Status> {
        let rx = self.open_track(request)?;
        Ok(Response::new(rx.map(as_message as fn(_) -> _)))
    }

    async fn predict(
        &self,
        request: Request<v1::PredictRequest>,
    ) -> Result<Response<v1::PredictResponse>, Status> {
        let shared = &self.shared;
        shared.metrics.predict_calls.inc();
        let req = request.into_inner();
        // On the blocking pool, not on a worker: a cold call costs up to milliseconds (a long
        // flight, a 200-point physics window), and the courts' streams on that worker would wait.
        // At most --max-predict-calls at once; the rest wait here, off the workers' CPU. The
        // permit goes with the computation, so a caller that gives up does not free it early.
        let slot = {
            // Counted while waiting, also when the caller gives up meanwhile (the guard's drop).
            let _waiting = Waiting::new(&shared.metrics.predict_waiting);
            shared.predict_slots.clone().acquire_owned().await
        }
        .map_err(|_| Status::unavailable("server shutting down"))?;
        // Its compute time counts from here (the wait for a slot is not the server computing).
        let started = Instant::now();
        let for_call = self.shared.clone();
        let response = tokio::task::spawn_blocking(move || {
            let _slot = slot;
            answer_predict(&req, &for_call.registry, &for_call.settings, started)
        })
        .await
        .map_err(|e| Status::internal(format!("the Predict task failed: {e}")))??;
        if let Some(p) = &response.prediction {
            shared
                .metrics
                .predict_latency
                .observe_us(u64::from(p.compute_us));
        }
        Ok(Response::new(response))
    }

    async fn list_models(
        &self,
        _: Request<v1::ListModelsRequest>,
    ) -> Result<Response<v1::ListModelsResponse>, Status> {
        Ok(Response::new(v1::ListModelsResponse {
            models: list(&self.shared.registry),
        }))
    }

    async fn reload(
        &self,
        _: Request<v1::ReloadRequest>,
    ) -> Result<Response<v1::ReloadResponse>, Status> {
        let refused = reload_registry(self.shared.registry.clone(), &self.shared.metrics)
            .await
            .map_err(ServiceError::Reload)?;
        Ok(Response::new(v1::ReloadResponse {
            models: list(&self.shared.registry),
            refused: refused.iter().map(ToString::to_string).collect(),
        }))
    }
}

/// The Track method's codec: requests decoded by prost, answers written as they are (an encoded
/// prediction is copied, a message encoded). Errors map to statuses as tonic's prost codec does.
#[derive(Debug, Clone, Copy, Default)]
pub struct TrackCodec;

impl Codec for TrackCodec {
    type Encode = Answer;
    type Decode = v1::TrackRequest;
    type Encoder = TrackCodec;
    type Decoder = TrackCodec;

    fn encoder(&mut self) -> Self::Encoder {
        *self
    }

    fn decoder(&mut self) -> Self::Decoder {
        *self
    }
}

impl Encoder for TrackCodec {
    type Item = Answer;
    type Error = Status;

    fn encode(&mut self, item: Answer, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        match item {
            Answer::Encoded(bytes) => {
                dst.put_slice(&bytes);
                Ok(())
            }
            Answer::Message(m) => m
                .encode(dst)
                .map_err(|e| Status::internal(format!("encoding a response: {e}"))),
        }
    }
}

impl Decoder for TrackCodec {
    type Item = v1::TrackRequest;
    type Error = Status;

    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<v1::TrackRequest>, Status> {
        v1::TrackRequest::decode(src)
            .map(Some)
            .map_err(|e| Status::internal(e.to_string()))
    }
}

/// The path of the Track method.
const TRACK_PATH: &str = "/balltraj.v1.Predictor/Track";

/// `balltraj.v1.Predictor` as [`crate::serve`] mounts it: Track with [`TrackCodec`], the other
/// methods through the generated server. Both apply `--max-message-bytes` to requests.
#[derive(Debug, Clone)]
pub struct PredictorRoutes {
    service: PredictorService,
    generated: PredictorServer<PredictorService>,
    max_message_bytes: usize,
}

impl PredictorRoutes {
    pub fn new(service: PredictorService, max_message_bytes: usize) -> Self {
        Self {
            generated: PredictorServer::new(service.clone())
                .max_decoding_message_size(max_message_bytes)
                .max_encoding_message_size(usize::MAX),
            service,
            max_message_bytes,
        }
    }
}

impl NamedService for PredictorRoutes {
    const NAME: &'static str = <PredictorServer<PredictorService> as NamedService>::NAME;
}

/// The generated server's Track call, with [`Answer`]s as responses.
#[derive(Debug, Clone)]
struct TrackCall(PredictorService);

impl StreamingService<v1::TrackRequest> for TrackCall {
    type Response = Answer;
    type ResponseStream = ReceiverStream<TrackItem>;
    type Future = BoxFuture<Response<Self::ResponseStream>, Status>;

    fn call(&mut self, request: Request<Streaming<v1::TrackRequest>>) -> Self::Future {
        let result = self.0.open_track(request).map(Response::new);
        Box::pin(async move { result })
    }
}

impl Service<http::Request<Body>> for PredictorRoutes {
    type Response = http::Response<Body>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Infallible>;

    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, req: http::Request<Body>) -> Self::Future {
        if req.uri().path() != TRACK_PATH {
            return self.generated.call(req);
        }
        let call = TrackCall(self.service.clone());
        let max_message_bytes = self.max_message_bytes;
        Box::pin(async move {
            let mut grpc = tonic::server::Grpc::new(TrackCodec)
                .apply_max_message_size_config(Some(max_message_bytes), Some(usize::MAX));
            Ok(grpc.streaming(call, req).await)
        })
    }
}
