//! The typed client over the generated `balltraj.v1` stubs: connecting with a timeout and retries, the
//! Track stream as a bounded request sink plus a response stream, and the unary calls (Predict,
//! ListModels, Reload, the gRPC health check). It owns no replay logic and no file I/O.
use std::time::Duration;

use balltraj_proto::v1::predictor_client::PredictorClient;
use balltraj_proto::v1::{
    ListModelsRequest, ModelInfo, PredictRequest, PredictResponse, PredictionOptions,
    ReloadRequest, ReloadResponse, TrackRequest, TrackResponse,
};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Channel, Endpoint};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

/// Capacity of the request channel behind a [`TrackSender`] (tonic's streaming example uses 128):
/// a producer that outruns the network waits instead of buffering without bound.
pub const TRACK_CHANNEL_CAPACITY: usize = 128;

/// Why a client call failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("invalid endpoint `{endpoint}`: {reason}")]
    InvalidEndpoint { endpoint: String, reason: String },
    #[error("could not connect to {endpoint} after {attempts} attempt(s): {reason}")]
    Connect {
        endpoint: String,
        attempts: u32,
        reason: String,
    },
    #[error("server answered {}: {}", .0.code(), .0.message())]
    Status(#[from] tonic::Status),
    /// The Track stream's request side is gone (the call ended or the server closed the stream).
    #[error("the track stream is closed")]
    StreamClosed,
    /// The server ended the response stream before answering every request sent.
    #[error("the server answered {got} of {sent} requests before closing the stream")]
    MissingResponses { sent: usize, got: usize },
}

/// How [`BalltrajClient::connect`] reaches the server.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConnectOptions {
    /// Limit of one connection attempt.
    pub connect_timeout: Duration,
    /// Further attempts after the first one fails (a server that is still starting up).
    pub retries: u32,
    /// Wait before the first retry; doubled after every failed retry (capped at 5 s).
    pub backoff: Duration,
}

impl Default for ConnectOptions {
    fn default() -> Self {
        Self {
            connect_timeout: Duration::from_secs(5),
            retries: 3,
            backoff: Duration::from_millis(200),
        }
    }
}

/// The longest wait between two connection attempts.
const MAX_BACKOFF: Duration = Duration::from_secs(5);

/// A connected balltraj client. Cheap to clone: clones share one HTTP/2 connection.
#[derive(Debug, Clone)]
pub struct BalltrajClient {
    predictor: PredictorClient<Channel>,
    health: HealthClient<Channel>,
}

/// The request side of one Track stream. Dropping it (or every clone of it) ends the stream's
/// request side, after which the server answers what is in flight and closes.
#[derive(Debug, Clone)]
pub struct TrackSender {
    tx: mpsc::Sender<TrackRequest>,
}

impl TrackSender {
    /// Queues one request; waits while the bounded channel is full.
    pub async fn send(&self, request: TrackRequest) -> Result<(), ClientError> {
        self.tx
            .send(request)
            .await
            .map_err(|_| ClientError::StreamClosed)
    }
}

/// The response side of one Track stream: exactly one response per request, in request order.
#[derive(Debug)]
pub struct TrackStream {
    inner: tonic::Streaming<TrackResponse>,
}

impl TrackStream {
    /// The next response; `None` once the server has closed the stream cleanly.
    pub async fn next(&mut self) -> Option<Result<TrackResponse, ClientError>> {
        self.inner
            .message()
            .await
            .map_err(ClientError::from)
            .transpose()
    }
}

/// What identifies one trajectory on a Track stream, and the options read on its first point.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrajectorySpec {
    pub court_id: String,
    pub trajectory_id: String,
    pub ball_type: String,
    /// Landing plane height (world z), when not the model's default.
    pub landing_z: Option<f64>,
    /// Pinned model version; empty means the newest.
    pub model_version: String,
    pub options: Option<PredictionOptions>,
    /// The surface the ball bounces on (first point only), when not the court's or the model's.
    pub surface: Option<balltraj_proto::v1::Surface>,
}

impl TrajectorySpec {
    /// The request carrying `point` as point number `seq` of this trajectory. The ball type, landing
    /// plane, version pin and options are sent on the first point only (seq 0), as the contract reads
    /// them there.
    pub fn request(&self, seq: u64, point: balltraj_proto::v1::Point) -> TrackRequest {
        let first = seq == 0;
        TrackRequest {
            court_id: self.court_id.clone(),
            trajectory_id: self.trajectory_id.clone(),
            ball_type: if first {
                self.ball_type.clone()
            } else {
                String::new()
            },
            point: Some(point),
            seq,
            end: false,
            landing_z: if first { self.landing_z } else { None },
            model_version: if first {
                self.model_version.clone()
            } else {
                String::new()
            },
            options: if first { self.options.clone() } else { None },
            frame: None,
            surface: if first { self.surface } else { None },
        }
    }

    /// The request that closes this trajectory without a point.
    pub fn end_request(&self, seq: u64) -> TrackRequest {
        TrackRequest {
            court_id: self.court_id.clone(),
            trajectory_id: self.trajectory_id.clone(),
            seq,
            end: true,
            ..TrackRequest::default()
        }
    }
}

/// The transport error with its causes ("transport error: Connection refused ..."), since tonic's
/// top-level message alone does not say what went wrong.
fn transport_reason(e: &tonic::transport::Error) -> String {
    let mut reason = e.to_string();
    let mut source = std::error::Error::source(e);
    while let Some(s) = source {
        reason.push_str(": ");
        reason.push_str(&s.to_string());
        source = s.source();
    }
    reason
}

/// Converts a predictor point to its wire form.
pub fn to_wire(p: &balltraj_predictor::Point) -> balltraj_proto::v1::Point {
    balltraj_proto::v1::Point {
        t: p.t,
        x: p.x,
        y: p.y,
        z: p.z,
    }
}

/// Converts a wire point to the predictor's form.
pub fn from_wire(p: &balltraj_proto::v1::Point) -> balltraj_predictor::Point {
    balltraj_predictor::Point::new(p.t, p.x, p.y, p.z)
}

impl BalltrajClient {
    /// Connects to `endpoint` (for example `http://127.0.0.1:50051`), trying `1 + opts.retries` times
    /// with exponential backoff between attempts.
    pub async fn connect(
        endpoint: &str,
        opts: ConnectOptions,
    ) -> Result<BalltrajClient, ClientError> {
        let ep = Endpoint::from_shared(endpoint.to_string())
            .map_err(|e| ClientError::InvalidEndpoint {
                endpoint: endpoint.to_string(),
                reason: e.to_string(),
            })?
            .connect_timeout(opts.connect_timeout)
            .timeout(Duration::from_secs(60))
            .tcp_nodelay(true);
        let mut wait = opts.backoff;
        let mut attempt = 0u32;
        loop {
            attempt += 1;
            // The whole attempt is bounded, not only the TCP connect (an HTTP/2 handshake can hang too).
            let result = match tokio::time::timeout(opts.connect_timeout, ep.connect()).await {
                Ok(Ok(channel)) => Ok(channel),
                Ok(Err(e)) => Err(transport_reason(&e)),
                Err(_) => Err(format!("timed out after {:?}", opts.connect_timeout)),
            };
            match result {
                Ok(channel) => {
                    return Ok(BalltrajClient {
                        predictor: PredictorClient::new(channel.clone()),
                        health: HealthClient::new(channel),
                    });
                }
                Err(reason) if attempt > opts.retries => {
                    return Err(ClientError::Connect {
                        endpoint: endpoint.to_string(),
                        attempts: attempt,
                        reason,
                    });
                }
                Err(_) => {
                    tokio::time::sleep(wait).await;
                    wait = (wait * 2).min(MAX_BACKOFF);
                }
            }
        }
    }

    /// Opens a Track stream: a bounded request sink and the stream of its responses.
    pub async fn track(&mut self) -> Result<(TrackSender, TrackStream), ClientError> {
        let (tx, rx) = mpsc::channel(TRACK_CHANNEL_CAPACITY);
        let response = self.predictor.track(ReceiverStream::new(rx)).await?;
        Ok((
            TrackSender { tx },
            TrackStream {
                inner: response.into_inner(),
            },
        ))
    }

    /// Streams one whole trajectory on a fresh Track stream as fast as the server answers, closes it
    /// with an `end` request, and returns every response in order (`points.len() + 1` of them; the
    /// last one acknowledges the end).
    pub async fn track_trajectory(
        &mut self,
        spec: &TrajectorySpec,
        points: &[balltraj_predictor::Point],
    ) -> Result<Vec<TrackResponse>, ClientError> {
        let (sender, mut stream) = self.track().await?;
        let total = points.len() + 1;
        let send_all = async move {
            for (i, p) in points.iter().enumerate() {
                sender.send(spec.request(i as u64, to_wire(p))).await?;
            }
            sender.send(spec.end_request(points.len() as u64)).await?;
            // `sender` drops here, closing the request side.
            Ok::<(), ClientError>(())
        };
        let receive_all = async {
            let mut responses = Vec::with_capacity(total);
            while responses.len() < total {
                match stream.next().await {
                    Some(Ok(r)) => responses.push(r),
                    Some(Err(e)) => return Err(e),
                    None => {
                        return Err(ClientError::MissingResponses {
                            sent: total,
                            got: responses.len(),
                        });
                    }
                }
            }
            Ok(responses)
        };
        let (sent, received) = tokio::join!(send_all, receive_all);
        // A send failure usually means the server ended the stream; its status (from the receive side)
        // says why, so prefer that error.
        let responses = received?;
        sent?;
        Ok(responses)
    }

    /// One-shot prediction from a whole list of points.
    pub async fn predict(
        &mut self,
        request: PredictRequest,
    ) -> Result<PredictResponse, ClientError> {
        Ok(self.predictor.predict(request).await?.into_inner())
    }

    /// The models the server has loaded.
    pub async fn list_models(&mut self) -> Result<Vec<ModelInfo>, ClientError> {
        Ok(self
            .predictor
            .list_models(ListModelsRequest {})
            .await?
            .into_inner()
            .models)
    }

    /// Asks the server to re-read its registry.
    pub async fn reload(&mut self) -> Result<ReloadResponse, ClientError> {
        Ok(self.predictor.reload(ReloadRequest {}).await?.into_inner())
    }

    /// The gRPC health check of `service` (empty string: the server as a whole).
    pub async fn health(&mut self, service: &str) -> Result<ServingStatus, ClientError> {
        let response = self
            .health
            .check(HealthCheckRequest {
                service: service.to_string(),
            })
            .await?;
        Ok(ServingStatus::try_from(response.into_inner().status).unwrap_or(ServingStatus::Unknown))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn invalid_endpoint_is_refused_by_name() {
        let err = BalltrajClient::connect("not a uri", ConnectOptions::default())
            .await
            .unwrap_err();
        assert!(
            matches!(&err, ClientError::InvalidEndpoint { endpoint, .. } if endpoint == "not a uri"),
            "{err}"
        );
    }

    #[tokio::test]
    async fn connect_retries_then_reports_attempts() {
        // A port that was just free: nothing listens there, so every attempt is refused.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let opts = ConnectOptions {
            connect_timeout: Duration::from_secs(1),
            retries: 2,
            backoff: Duration::from_millis(1),
        };
        let err = BalltrajClient::connect(&format!("http://127.0.0.1:{port}"), opts)
            .await
            .unwrap_err();
        match err {
            ClientError::Connect { attempts, .. } => assert_eq!(attempts, 3),
            other => panic!("expected a connect error, got {other}"),
        }
    }

    #[test]
    fn first_point_carries_the_trajectory_options_later_points_do_not() {
        let spec = TrajectorySpec {
            court_id: "c".into(),
            trajectory_id: "t".into(),
            ball_type: "tennis".into(),
            landing_z: Some(0.033),
            model_version: "v1".into(),
            options: Some(PredictionOptions {
                step_s: Some(0.01),
                ..Default::default()
            }),
            surface: Some(balltraj_proto::v1::Surface {
                z0: 0.03,
                slope_x: 0.01,
                slope_y: 0.0,
            }),
        };
        let p = balltraj_proto::v1::Point {
            t: 1.0,
            x: 2.0,
            y: 3.0,
            z: 4.0,
        };
        let first = spec.request(0, p);
        assert_eq!(
            (
                first.ball_type.as_str(),
                first.landing_z,
                first.model_version.as_str()
            ),
            ("tennis", Some(0.033), "v1")
        );
        assert_eq!(first.options.and_then(|o| o.step_s), Some(0.01));
        assert_eq!(first.surface.map(|s| s.slope_x), Some(0.01));
        let later = spec.request(5, p);
        assert_eq!(later.surface, None);
        assert_eq!(
            (
                later.ball_type.as_str(),
                later.landing_z,
                later.options,
                later.seq
            ),
            ("", None, None, 5)
        );
        let end = spec.end_request(6);
        assert!(end.end && end.point.is_none());
        assert_eq!(end.seq, 6);
    }
}
