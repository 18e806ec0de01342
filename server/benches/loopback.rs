//! Loopback benchmark of the whole service: the real server in-process on 127.0.0.1:0, one HTTP/2
//! connection and Track stream per court, simulated table-tennis flights paced at a fixed rate per
//! court. Reports end-to-end latency percentiles per point (from the moment the point is handed to
//! the client until its response arrives) and throughput; then sweeps the offered load until p99
//! passes 5 ms.
//!
//! `cargo bench -p balltraj-server --bench loopback -- [--seconds S] [--courts N] [--rate HZ]
//! [--registry DIR (relative to the workspace root)] [--no-sweep] [--aligned] [--server-threads N] [--generator-threads N]
//! [--method auto|seed|seed_free|physics] [--decode light|full] [--step S] [--pacing precise|tokio]
//! [--generator-nice N] [--repeat N] [--bounce on|off] [--predict-load N] [--predict-ball B]` (the server's
//! --default-method; default auto). `--step S` makes every trajectory ask for samples S seconds
//! apart (`PredictionOptions.step_s` on its first point): a client that wants little more than the
//! landing gets a much smaller response (the landing itself is searched at most 10 ms apart whatever
//! the step). `--bounce off` asks every trajectory for no continuation through the bounce
//! (`PredictionOptions.bounce`); with `--method parabola` that leaves the transport's own cost
//! (gRPC, HTTP/2, the kernel, the load generator) nearly alone.
//! Without `--registry` it serves a model built in code with the trainer's default shape
//! (12-64-64-3), so the MLP costs what a shipped one does.
//!
//! The server and the load generator run on two separate tokio runtimes in this one process (as
//! they would in two processes), with named threads (`srv*`, `gen*`), so that the CPU time of each
//! is read per point from `/proc/self/task/*/schedstat` and printed after every run. Both share the
//! machine's cores: the generator's cost is part of what the machine spends per point.
//!
//! The load generator speaks real gRPC on loopback (tonic, HTTP/2, one connection per court), with
//! the server's default prediction options (step 5 ms, horizon 2 s: a response carries every sample
//! up to the landing). `--decode full` goes through the real client crate, which decodes every
//! response completely with prost (~40 % of the generator's CPU is decoding the ~150 samples of each
//! response). `--decode light` (the default) opens the same Track stream with tonic directly and a
//! bench-only decoder that reads seq, status, landing and compute_us and counts the samples without
//! decoding them (each is skipped by its length): the server's work and the bytes on the wire are
//! the same, the load generator sharing its cores costs less. Either way every response is checked to
//! answer the request sent in that order (its seq); a mismatch is counted and printed.
//!
//! `--repeat N` runs the target load N times and ends with one line: each run's p99, how many were
//! at most 1 ms and their median. On a shared machine the p99 of one run varies several-fold from run
//! to run, so whether the target holds reliably is a count over runs, not one figure.
//!
//! After every run the bench also prints how late the points left after the times their clocks gave
//! them (`sent late by`): the pacing's own error, which the latency leaves out, but late points
//! bunch up into bursts that the server then queues.
//!
//! `--predict-load N` adds N clients that call the unary `Predict` back to back during every run,
//! each with a whole simulated flight of `--predict-ball B` (default tennis, whose physics window
//! of 200 points makes a cold call cost about a millisecond; the registry must have B, e.g.
//! `--registry models`): an analytics system sharing the server with the courts. Their call
//! latency is printed after each run; the courts' latency shows what the calls cost them.
//!
//! Priorities: the load generator's two worker threads run at nice 10 by default
//! (`--generator-nice N`; 0 runs them as they start, as the bench did before): the generator stands in
//! for vision systems on their own machines, and at equal priority its threads hold the cores when the
//! server's threads wake. It cannot flatter the figures: the generator takes both timestamps of a
//! point, so any wait of its own adds to the measured latency.
//!
//! Pacing: `--pacing precise` (the default) releases every court's points from one OS thread
//! (`gen-pacer`, counted as load generator CPU) at their own times, to the OS's sleep precision
//! (~0.1 ms). `--pacing tokio` is the bench's earlier pacing, a tokio interval per court: tokio's timer
//! has a 1 ms resolution, so every point due within the same millisecond leaves at once (at 11,000
//! points/s a burst of ~11 points every millisecond), which is not what independent cameras do and
//! makes the queueing, not the service, set the latency. Courts are independent vision systems, so by default their pacing clocks are spread
//! evenly over one period (court i starts i/N of a period late); `--aligned` starts every court's
//! clock at the same instant, the worst case where all courts send at once (reported too).
#![forbid(unsafe_code)]

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::Duration;

use balltraj_client::simulate::{SimulateOptions, simulate_flights};
use balltraj_client::{BalltrajClient, ConnectOptions};
use balltraj_predictor::Point;
use balltraj_predictor::model::{BallConstants, Mlp, Normalisation, SeedModel};
use balltraj_proto::v1::{self, track_response};
use balltraj_server::{Config, Listeners};
use hdrhistogram::Histogram;
use tokio::time::{Instant, MissedTickBehavior};

const BALL: &str = "table_tennis";

struct Args {
    seconds: f64,
    courts: usize,
    rate: f64,
    registry: Option<PathBuf>,
    sweep: bool,
    aligned: bool,
    server_threads: usize,
    generator_threads: usize,
    /// The server's --default-method (the generator sends no method).
    method: balltraj_server::config::DefaultMethod,
    /// How the load generator decodes responses.
    decode: Decode,
    /// `PredictionOptions.step_s` every trajectory asks for; None: the server's default.
    step: Option<f64>,
    pacing: Pacing,
    /// Nice value the load generator's worker threads (`gen`) are given, 0: as they start.
    generator_nice: i32,
    /// Runs of the target load (each `seconds` long), summarised together at the end.
    repeat: usize,
    /// `PredictionOptions.bounce` every trajectory asks for; None: the server's default (on for a
    /// model with a bounce model).
    bounce: Option<bool>,
    /// Clients calling Predict back to back during every run, and their ball.
    predict_load: usize,
    predict_ball: String,
}

/// The Predict calls of `--predict-load` (one request per simulated flight) and how many clients
/// send them; set once in `main`.
static PREDICT_LOAD: std::sync::OnceLock<(Vec<v1::PredictRequest>, usize)> =
    std::sync::OnceLock::new();

/// One `--predict-load` client: Predict calls back to back, round robin over the requests, until
/// `stop`; returns each call's latency (µs) and how many failed.
async fn predict_client(
    endpoint: String,
    first: usize,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> (Histogram<u64>, u64) {
    let mut h = histogram();
    let mut failed = 0;
    let Some((requests, _)) = PREDICT_LOAD.get() else {
        return (h, failed);
    };
    let Ok(mut client) = BalltrajClient::connect(&endpoint, ConnectOptions::default()).await else {
        return (h, 1);
    };
    let mut k = first;
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        let t0 = Instant::now();
        match client.predict(requests[k % requests.len()].clone()).await {
            Ok(_) => {
                let _ = h.record(t0.elapsed().as_micros() as u64);
            }
            Err(_) => failed += 1,
        }
        k += 1;
    }
    (h, failed)
}

/// How each court's load generator talks to the server (the same for every run).
#[derive(Debug, Clone, Copy)]
struct Generator {
    /// Every court's clock starts at the same instant (else spread over one period).
    aligned: bool,
    decode: Decode,
    /// `PredictionOptions.step_s` every trajectory asks for; None: the server's default.
    step: Option<f64>,
    /// How the points are paced.
    pacing: Pacing,
    /// `PredictionOptions.bounce` every trajectory asks for; None: the server's default.
    bounce: Option<bool>,
}

/// How each court's points are paced (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pacing {
    /// One thread (`gen-pacer`) releases every court's points at their own times (to the sleep
    /// precision of the OS, ~0.1 ms): independent cameras.
    Precise,
    /// A tokio interval per court: tokio's timer has a 1 ms resolution, so the points of every court
    /// due within the same millisecond are released together (bursts every millisecond).
    Tokio,
}

/// How the load generator decodes responses (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Decode {
    /// seq, status, landing and compute_us; samples counted, not decoded.
    Light,
    /// The real client crate: every field of every response.
    Full,
}

fn parse_args() -> Args {
    let mut args = Args {
        seconds: 5.0,
        courts: 50,
        rate: 220.0,
        registry: None,
        sweep: true,
        aligned: false,
        server_threads: 2,
        generator_threads: 2,
        method: balltraj_server::config::DefaultMethod::Auto,
        decode: Decode::Light,
        step: None,
        pacing: Pacing::Precise,
        generator_nice: 10,
        repeat: 1,
        bounce: None,
        predict_load: 0,
        predict_ball: "tennis".to_owned(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = || it.next().unwrap_or_default();
        match a.as_str() {
            "--seconds" => args.seconds = value().parse().unwrap_or(args.seconds),
            "--courts" => args.courts = value().parse().unwrap_or(args.courts),
            "--rate" => args.rate = value().parse().unwrap_or(args.rate),
            "--registry" => {
                // `cargo bench` runs a bench in its package's directory (server/), not where it was
                // typed: a relative registry path is taken from the workspace root, so
                // `--registry models` means the shipped registry.
                let path = PathBuf::from(value());
                args.registry = Some(if path.is_relative() {
                    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                        .join("..")
                        .join(path)
                } else {
                    path
                });
            }
            "--no-sweep" => args.sweep = false,
            "--aligned" => args.aligned = true,
            "--server-threads" => {
                args.server_threads = value().parse().unwrap_or(args.server_threads)
            }
            "--generator-threads" => {
                args.generator_threads = value().parse().unwrap_or(args.generator_threads)
            }
            "--method" => {
                let v = value();
                match <balltraj_server::config::DefaultMethod as clap::ValueEnum>::from_str(
                    &v, true,
                ) {
                    Ok(m) => args.method = m,
                    Err(e) => eprintln!("--method {v}: {e}; keeping {:?}", args.method),
                }
            }
            "--step" => {
                let v = value();
                match v.parse::<f64>() {
                    Ok(s) if s.is_finite() && s > 0.0 => args.step = Some(s),
                    _ => {
                        eprintln!("--step {v}: expected seconds > 0; keeping the server's default")
                    }
                }
            }
            "--generator-nice" => {
                args.generator_nice = value().parse().unwrap_or(args.generator_nice)
            }
            "--repeat" => args.repeat = value().parse().unwrap_or(args.repeat).max(1),
            "--predict-load" => args.predict_load = value().parse().unwrap_or(args.predict_load),
            "--predict-ball" => args.predict_ball = value(),
            "--bounce" => match value().as_str() {
                "on" => args.bounce = Some(true),
                "off" => args.bounce = Some(false),
                v => eprintln!("--bounce {v}: expected on or off; keeping the server's default"),
            },
            "--pacing" => match value().as_str() {
                "precise" => args.pacing = Pacing::Precise,
                "tokio" => args.pacing = Pacing::Tokio,
                v => eprintln!(
                    "--pacing {v}: expected precise or tokio; keeping {:?}",
                    args.pacing
                ),
            },
            "--decode" => match value().as_str() {
                "light" => args.decode = Decode::Light,
                "full" => args.decode = Decode::Full,
                v => eprintln!(
                    "--decode {v}: expected light or full; keeping {:?}",
                    args.decode
                ),
            },
            _ => {} // cargo bench passes --bench
        }
    }
    args
}

/// A model of the trainer's default shape with deterministic weights (not a model to ship).
fn bench_model() -> SeedModel {
    let constants = BallConstants {
        c_y2: -0.6,
        c_z3: -8.0,
    };
    let norm = Normalisation {
        mean: vec![0.0; 3],
        std: vec![1.0; 3],
    };
    let mut mlp = Mlp::constant_output(&[64, 64], [0.0, 0.0, 0.0]);
    // Non-zero last layer so that the whole network is evaluated, small so outputs stay near 0.
    if let Some(last) = mlp.weights.last_mut() {
        last.iter_mut()
            .enumerate()
            .for_each(|(i, w)| *w = ((i % 7) as f64 - 3.0) * 1e-4);
    }
    let mut model = SeedModel::for_tests(BALL, constants, norm, mlp);
    model.version = "bench".to_owned();
    model
}

#[derive(Default)]
struct Report {
    sent: u64,
    predictions: u64,
    /// Encoded bytes of all responses and predicted samples in all of them.
    response_bytes: u64,
    samples: u64,
    errors: u64,
    /// Responses whose seq was not the one of the oldest unanswered request.
    out_of_order: u64,
    latency_us: Option<Histogram<u64>>,
    compute_us: Option<Histogram<u64>>,
    /// How late each point was sent after the time its court's clock gave it (the pacing's error:
    /// not in the latency, but late points bunch up into bursts).
    lateness_us: Option<Histogram<u64>>,
}

fn histogram() -> Histogram<u64> {
    // 1 us .. 60 s, 3 significant digits; the bounds are constants, so this cannot fail.
    Histogram::new_with_bounds(1, 60_000_000, 3).expect("valid histogram bounds")
}

impl Report {
    fn merge(&mut self, other: Report) {
        self.sent += other.sent;
        self.predictions += other.predictions;
        self.response_bytes += other.response_bytes;
        self.samples += other.samples;
        self.errors += other.errors;
        self.out_of_order += other.out_of_order;
        for (mine, theirs) in [
            (&mut self.latency_us, other.latency_us),
            (&mut self.compute_us, other.compute_us),
            (&mut self.lateness_us, other.lateness_us),
        ] {
            if let Some(h) = theirs {
                match mine {
                    Some(m) => {
                        let _ = m.add(&h);
                    }
                    None => *mine = Some(h),
                }
            }
        }
    }
}

/// What the load generator reads of one response.
#[derive(Debug, Default)]
struct Received {
    seq: u64,
    /// Encoded size of the response message, bytes.
    bytes: u64,
    /// `Some((samples, compute_us))` for a prediction, None for an error or a close.
    prediction: Option<(u64, u32)>,
}

impl From<&v1::TrackResponse> for Received {
    fn from(r: &v1::TrackResponse) -> Self {
        Received {
            seq: r.seq,
            bytes: prost::Message::encoded_len(r) as u64,
            prediction: match &r.result {
                Some(track_response::Result::Prediction(p)) => {
                    Some((p.samples.len() as u64, p.compute_us))
                }
                _ => None,
            },
        }
    }
}

/// Field numbers of `balltraj.v1.TrackResponse` and `Prediction` the light decoder reads.
const RESPONSE_SEQ: u32 = 3;
const RESPONSE_PREDICTION: u32 = 4;
const PREDICTION_SAMPLES: u32 = 3;
const PREDICTION_LANDING: u32 = 4;
const PREDICTION_COMPUTE_US: u32 = 9;

/// The bench-only decoder of `--decode light`: a TrackResponse's seq and result kind, a
/// prediction's landing (decoded, then dropped) and compute_us; samples are counted and skipped by
/// their length; every other field is skipped.
fn decode_light(mut buf: &[u8]) -> Result<Received, String> {
    use prost::encoding::{DecodeContext, WireType, decode_key, decode_varint, skip_field};
    /// Splits off the next length-delimited field's bytes.
    fn delimited<'a>(buf: &mut &'a [u8]) -> Result<&'a [u8], String> {
        let len = decode_varint(buf).map_err(|e| e.to_string())? as usize;
        if len > buf.len() {
            return Err(format!("a field of {len} bytes overruns the message"));
        }
        let (field, rest) = buf.split_at(len);
        *buf = rest;
        Ok(field)
    }
    let e = |e: prost::DecodeError| e.to_string();
    let mut r = Received {
        bytes: buf.len() as u64,
        ..Received::default()
    };
    while !buf.is_empty() {
        let (tag, wire) = decode_key(&mut buf).map_err(e)?;
        match (tag, wire) {
            (RESPONSE_SEQ, WireType::Varint) => r.seq = decode_varint(&mut buf).map_err(e)?,
            (RESPONSE_PREDICTION, WireType::LengthDelimited) => {
                let mut p = delimited(&mut buf)?;
                let (mut samples, mut compute_us) = (0u64, 0u32);
                while !p.is_empty() {
                    let (tag, wire) = decode_key(&mut p).map_err(e)?;
                    match (tag, wire) {
                        (PREDICTION_SAMPLES, WireType::LengthDelimited) => {
                            delimited(&mut p)?;
                            samples += 1;
                        }
                        (PREDICTION_LANDING, WireType::LengthDelimited) => {
                            let landing = delimited(&mut p)?;
                            <v1::Landing as prost::Message>::decode(landing).map_err(e)?;
                        }
                        (PREDICTION_COMPUTE_US, WireType::Varint) => {
                            compute_us = decode_varint(&mut p).map_err(e)? as u32
                        }
                        _ => skip_field(wire, tag, &mut p, DecodeContext::default()).map_err(e)?,
                    }
                }
                r.prediction = Some((samples, compute_us));
            }
            _ => skip_field(wire, tag, &mut buf, DecodeContext::default()).map_err(e)?,
        }
    }
    Ok(r)
}

/// Codec of `--decode light`: requests encoded by prost, responses read by [`decode_light`].
#[derive(Debug, Clone, Copy, Default)]
struct LightCodec;

impl tonic::codec::Codec for LightCodec {
    type Encode = v1::TrackRequest;
    type Decode = Received;
    type Encoder = LightCodec;
    type Decoder = LightCodec;
    fn encoder(&mut self) -> LightCodec {
        *self
    }
    fn decoder(&mut self) -> LightCodec {
        *self
    }
}

impl tonic::codec::Encoder for LightCodec {
    type Item = v1::TrackRequest;
    type Error = tonic::Status;
    fn encode(
        &mut self,
        item: v1::TrackRequest,
        dst: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        prost::Message::encode(&item, dst).map_err(|e| tonic::Status::internal(e.to_string()))
    }
}

impl tonic::codec::Decoder for LightCodec {
    type Item = Received;
    type Error = tonic::Status;
    fn decode(
        &mut self,
        src: &mut tonic::codec::DecodeBuf<'_>,
    ) -> Result<Option<Received>, tonic::Status> {
        use prost::bytes::Buf;
        // tonic hands over one whole message in one contiguous buffer; copy it where it does not.
        let result = if src.chunk().len() == src.remaining() {
            let r = decode_light(src.chunk());
            src.advance(src.remaining());
            r
        } else {
            decode_light(&src.copy_to_bytes(src.remaining()))
        };
        result.map(Some).map_err(tonic::Status::internal)
    }
}

/// One court's Track stream, as the chosen decode opens it.
enum Track {
    Full(
        balltraj_client::TrackSender,
        balltraj_client::client::TrackStream,
    ),
    Light(
        tokio::sync::mpsc::Sender<v1::TrackRequest>,
        tonic::Streaming<Received>,
    ),
}

impl Track {
    async fn open(endpoint: &str, decode: Decode) -> Result<Track, String> {
        match decode {
            Decode::Full => {
                let mut client = BalltrajClient::connect(endpoint, ConnectOptions::default())
                    .await
                    .map_err(|e| e.to_string())?;
                let (tx, rx) = client.track().await.map_err(|e| e.to_string())?;
                Ok(Track::Full(tx, rx))
            }
            Decode::Light => {
                // The client crate's channel settings, without its decoding.
                let channel = tonic::transport::Endpoint::from_shared(endpoint.to_owned())
                    .map_err(|e| e.to_string())?
                    .connect_timeout(Duration::from_secs(5))
                    .timeout(Duration::from_secs(60))
                    .tcp_nodelay(true)
                    .connect()
                    .await
                    .map_err(|e| e.to_string())?;
                let mut grpc = tonic::client::Grpc::new(channel);
                grpc.ready().await.map_err(|e| e.to_string())?;
                let (tx, rx) =
                    tokio::sync::mpsc::channel(balltraj_client::client::TRACK_CHANNEL_CAPACITY);
                let path = tonic::codegen::http::uri::PathAndQuery::from_static(
                    "/balltraj.v1.Predictor/Track",
                );
                let response = grpc
                    .streaming(
                        tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx)),
                        path,
                        LightCodec,
                    )
                    .await
                    .map_err(|e| e.to_string())?;
                Ok(Track::Light(tx, response.into_inner()))
            }
        }
    }

    /// False: the stream is gone.
    async fn send(&self, request: v1::TrackRequest) -> bool {
        match self {
            Track::Full(tx, _) => tx.send(request).await.is_ok(),
            Track::Light(tx, _) => tx.send(request).await.is_ok(),
        }
    }

    /// The next response; None once the stream ended or broke. Cancel-safe (used in `select!`).
    async fn next(&mut self) -> Option<Received> {
        match self {
            Track::Full(_, rx) => rx.next().await?.ok().as_ref().map(Received::from),
            Track::Light(_, rx) => rx.message().await.ok()?,
        }
    }
}

/// When a court sends its next point.
enum Clock {
    /// A tokio interval, until `stop_at`.
    Tokio {
        interval: tokio::time::Interval,
        stop_at: Instant,
    },
    /// Tokens from the pacer thread, each the time its point was due; it hangs up when the run's
    /// time is over.
    Precise(tokio::sync::mpsc::UnboundedReceiver<std::time::Instant>),
}

impl Clock {
    /// Waits for the next point's time and returns it (when it was due); `None` when the run's
    /// time is over. Cancel-safe.
    async fn next(&mut self) -> Option<std::time::Instant> {
        match self {
            Clock::Tokio { interval, stop_at } => {
                let due = interval.tick().await;
                (due < *stop_at).then(|| due.into_std())
            }
            Clock::Precise(rx) => rx.recv().await,
        }
    }
}

/// The pacer of `Pacing::Precise`: one OS thread that releases court c's k-th point at
/// `start + (phase_c + k) period` for every court, sleeping in between (the OS's sleep precision),
/// until `seconds` after each court's first point. Named `gen-pacer`, so its CPU time counts as the
/// load generator's.
fn spawn_pacer(
    start: std::time::Instant,
    period: Duration,
    seconds: f64,
    phases: &[f64],
) -> Vec<tokio::sync::mpsc::UnboundedReceiver<std::time::Instant>> {
    use std::cmp::Reverse;
    let (txs, rxs): (Vec<_>, Vec<_>) = phases
        .iter()
        .map(|_| tokio::sync::mpsc::unbounded_channel::<std::time::Instant>())
        .unzip();
    let firsts: Vec<std::time::Instant> = phases
        .iter()
        .map(|&phase| start + period.mul_f64(phase))
        .collect();
    let length = Duration::from_secs_f64(seconds);
    let spawned = std::thread::Builder::new()
        .name("gen-pacer".to_owned())
        .spawn(move || {
            let mut due: std::collections::BinaryHeap<Reverse<(std::time::Instant, usize)>> =
                firsts
                    .iter()
                    .enumerate()
                    .map(|(c, &t)| Reverse((t, c)))
                    .collect();
            while let Some(Reverse((at, c))) = due.pop() {
                if at >= firsts[c] + length {
                    continue;
                }
                let now = std::time::Instant::now();
                if at > now {
                    std::thread::sleep(at - now);
                }
                if txs[c].send(at).is_ok() {
                    due.push(Reverse((at + period, c)));
                }
            }
        });
    if let Err(e) = spawned {
        eprintln!("loopback: cannot start the pacer thread: {e}");
    }
    rxs
}

/// One court: streams flights (cycling) at the times `clock` gives.
async fn court(
    endpoint: String,
    court_id: usize,
    flights: std::sync::Arc<Vec<Vec<Point>>>,
    mut clock: Clock,
    generator: Generator,
) -> Report {
    let mut latency = histogram();
    let mut compute = histogram();
    let mut lateness = histogram();
    let mut report = Report::default();
    let mut track = match Track::open(&endpoint, generator.decode).await {
        Ok(t) => t,
        Err(e) => {
            eprintln!("court {court_id}: cannot open a stream: {e}");
            return report;
        }
    };
    let court_name = format!("court{court_id}");
    // (seq, send time) of every unanswered request, oldest first: answers come in this order.
    let mut scheduled: VecDeque<(u64, Instant)> = VecDeque::with_capacity(1024);
    let (mut flight, mut index, mut trajectory) = (court_id % flights.len(), 0usize, 0u64);
    let mut seq = 0u64;
    let mut sending = true;
    loop {
        tokio::select! {
            due = clock.next(), if sending => {
                let Some(due) = due else {
                    sending = false;
                    if scheduled.is_empty() { break; }
                    continue;
                };
                let points = &flights[flight];
                let p = &points[index];
                let first = index == 0;
                let last = index + 1 == points.len();
                let request = v1::TrackRequest {
                    court_id: court_name.clone(),
                    trajectory_id: format!("f{trajectory}"),
                    ball_type: if first { BALL.to_owned() } else { String::new() },
                    point: Some(v1::Point { t: p.t, x: p.x, y: p.y, z: p.z }),
                    seq,
                    end: last,
                    options: (first && (generator.step.is_some() || generator.bounce.is_some()))
                        .then(|| v1::PredictionOptions {
                            step_s: generator.step,
                            bounce: generator.bounce,
                            ..Default::default()
                        }),
                    ..Default::default()
                };
                // Latency counts from the actual send: the clock's own lateness (tokio's timer fires up
                // to a millisecond late) is the pacing's error, not the server's.
                let now = Instant::now();
                let _ = lateness.record(
                    now.into_std().saturating_duration_since(due).as_micros().max(1) as u64,
                );
                scheduled.push_back((seq, now));
                seq += 1;
                if !track.send(request).await { break; }
                report.sent += 1;
                if last {
                    index = 0;
                    trajectory += 1;
                    flight = (flight + 1) % flights.len();
                } else {
                    index += 1;
                }
            }
            response = track.next() => {
                let Some(response) = response else { break };
                let Some((expected, sent_at)) = scheduled.pop_front() else { break };
                let _ = latency.record(sent_at.elapsed().as_micros().max(1) as u64);
                if response.seq != expected {
                    report.out_of_order += 1;
                }
                report.response_bytes += response.bytes;
                match response.prediction {
                    Some((samples, compute_us)) => {
                        report.predictions += 1;
                        report.samples += samples;
                        let _ = compute.record(u64::from(compute_us).max(1));
                    }
                    None => report.errors += 1,
                }
                if !sending && scheduled.is_empty() { break; }
            }
        }
    }
    if !scheduled.is_empty() {
        eprintln!(
            "court {court_id}: {} requests never answered",
            scheduled.len()
        );
        report.errors += scheduled.len() as u64;
    }
    report.latency_us = Some(latency);
    report.compute_us = Some(compute);
    report.lateness_us = Some(lateness);
    report
}

/// Gives the load generator's worker threads (named `gen`; not the pacer) the nice value `nice`
/// with `renice`: on one machine the generator stands in for vision systems on their own
/// machines, and lowering its priority keeps it from delaying the server's threads. It cannot
/// make the measured latency look better than it is: the generator takes both timestamps, so a
/// generator thread that waits only adds to them.
fn renice_generator(nice: i32) {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return;
    };
    let mut done = 0;
    for task in tasks.flatten() {
        let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
        if comm.trim() != "gen" {
            continue;
        }
        let tid = task.file_name().to_string_lossy().into_owned();
        match std::process::Command::new("renice")
            .args(["-n", &nice.to_string(), "-p", &tid])
            .output()
        {
            Ok(o) if o.status.success() => done += 1,
            Ok(o) => eprintln!(
                "loopback: renice {nice} of thread {tid}: {}",
                String::from_utf8_lossy(&o.stderr).trim()
            ),
            Err(e) => eprintln!("loopback: renice: {e}"),
        }
    }
    println!("load generator: {done} worker threads at nice {nice}");
}

/// CPU time (nanoseconds on a CPU) of this process's threads so far, by group: the server's runtime
/// (threads named `srv*`), the load generator's (`gen*`), and the rest (the main thread); and the
/// minor page faults of the server's and the generator's threads (first touches of memory: a run
/// that needs more memory than the runs before it pays for them in its latency).
#[derive(Debug, Default, Clone, Copy)]
struct CpuTime {
    server_ns: u64,
    generator_ns: u64,
    other_ns: u64,
    server_faults: u64,
    generator_faults: u64,
}

impl CpuTime {
    /// Reads `/proc/self/task/*/{comm,schedstat}`; threads that ended since are not counted, so take
    /// both snapshots while the runtimes are alive. All zero where /proc is not there.
    fn now() -> CpuTime {
        let mut cpu = CpuTime::default();
        let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
            return cpu;
        };
        for task in tasks.flatten() {
            let dir = task.path();
            let comm = std::fs::read_to_string(dir.join("comm")).unwrap_or_default();
            let ns: u64 = std::fs::read_to_string(dir.join("schedstat"))
                .ok()
                .and_then(|s| s.split_whitespace().next()?.parse().ok())
                .unwrap_or(0);
            // minflt is the 10th field of stat; the fields after the command's closing paren
            // start at the 3rd.
            let faults: u64 = std::fs::read_to_string(dir.join("stat"))
                .ok()
                .and_then(|s| {
                    s.rsplit(')')
                        .next()?
                        .split_whitespace()
                        .nth(7)?
                        .parse()
                        .ok()
                })
                .unwrap_or(0);
            if comm.starts_with("srv") {
                cpu.server_ns += ns;
                cpu.server_faults += faults;
            } else if comm.starts_with("gen") {
                cpu.generator_ns += ns;
                cpu.generator_faults += faults;
            } else {
                cpu.other_ns += ns;
            }
        }
        cpu
    }

    fn since(self, before: CpuTime) -> CpuTime {
        CpuTime {
            server_ns: self.server_ns.saturating_sub(before.server_ns),
            generator_ns: self.generator_ns.saturating_sub(before.generator_ns),
            other_ns: self.other_ns.saturating_sub(before.other_ns),
            server_faults: self.server_faults.saturating_sub(before.server_faults),
            generator_faults: self
                .generator_faults
                .saturating_sub(before.generator_faults),
        }
    }
}

async fn run(
    endpoint: &str,
    flights: &std::sync::Arc<Vec<Vec<Point>>>,
    courts: usize,
    rate: f64,
    seconds: f64,
    generator: Generator,
) -> Report {
    let cpu_before = CpuTime::now();
    let started = Instant::now();
    let stop_predicting = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let predictors: Vec<_> = (0..PREDICT_LOAD.get().map_or(0, |(_, n)| *n))
        .map(|i| {
            tokio::spawn(predict_client(
                endpoint.to_owned(),
                i * 7,
                stop_predicting.clone(),
            ))
        })
        .collect();
    let period = Duration::from_secs_f64(1.0 / rate);
    let phases: Vec<f64> = (0..courts)
        .map(|c| {
            if generator.aligned {
                0.0
            } else {
                c as f64 / courts as f64
            }
        })
        .collect();
    // The first points are due one period from now (the streams open meanwhile).
    let start = Instant::now() + period;
    let mut precise = match generator.pacing {
        Pacing::Precise => spawn_pacer(start.into_std(), period, seconds, &phases)
            .into_iter()
            .map(Some)
            .collect(),
        Pacing::Tokio => Vec::new(),
    };
    let tasks: Vec<_> = (0..courts)
        .map(|c| {
            let clock = match precise.get_mut(c).and_then(Option::take) {
                Some(rx) => Clock::Precise(rx),
                None => {
                    let first = start + period.mul_f64(phases[c]);
                    let mut interval = tokio::time::interval_at(first, period);
                    interval.set_missed_tick_behavior(MissedTickBehavior::Burst);
                    Clock::Tokio {
                        interval,
                        stop_at: first + Duration::from_secs_f64(seconds),
                    }
                }
            };
            tokio::spawn(court(
                endpoint.to_owned(),
                c,
                flights.clone(),
                clock,
                generator,
            ))
        })
        .collect();
    let mut total = Report::default();
    for t in tasks {
        if let Ok(r) = t.await {
            total.merge(r);
        }
    }
    let wall = started.elapsed().as_secs_f64();
    stop_predicting.store(true, std::sync::atomic::Ordering::Relaxed);
    if !predictors.is_empty() {
        let mut calls = histogram();
        let mut failed = 0;
        for p in predictors {
            if let Ok((h, f)) = p.await {
                let _ = calls.add(&h);
                failed += f;
            }
        }
        println!(
            "    Predict load: {} clients, {:.0} calls/s, call latency us p50 {} p99 {} max {}, {failed} failed",
            PREDICT_LOAD.get().map_or(0, |(_, n)| *n),
            calls.len() as f64 / wall,
            calls.value_at_quantile(0.5),
            calls.value_at_quantile(0.99),
            calls.max(),
        );
    }
    let cpu = CpuTime::now().since(cpu_before);
    let h = total.latency_us.clone().unwrap_or_else(histogram);
    let c = total.compute_us.clone().unwrap_or_else(histogram);
    let late = total.lateness_us.clone().unwrap_or_else(histogram);
    println!(
        "courts {courts:>3} x {rate:>6.0} pt/s offered {:>7.0} pt/s | achieved {:>7.0} pt/s | latency us p50 {:>6} p90 {:>6} p99 {:>6} p99.9 {:>6} max {:>7} | server compute us p50 {:>4} p99 {:>5} | errors {} | out of order {}",
        courts as f64 * rate,
        h.len() as f64 / wall,
        h.value_at_quantile(0.50),
        h.value_at_quantile(0.90),
        h.value_at_quantile(0.99),
        h.value_at_quantile(0.999),
        h.max(),
        c.value_at_quantile(0.50),
        c.value_at_quantile(0.99),
        total.errors,
        total.out_of_order,
    );
    let points = h.len().max(1) as f64;
    let us = |ns: u64| ns as f64 / 1e3 / points;
    println!(
        "    {} points, responses {:.0} bytes and {:.0} samples on average; cpu per point: server {:.1} us (of which compute_us mean {:.1}), load generator {:.1} us, other {:.1} us; cores busy {:.2}; sent late by us p50 {} p99 {} max {}; page faults server {} generator {}",
        h.len(),
        total.response_bytes as f64 / points,
        total.samples as f64 / total.predictions.max(1) as f64,
        us(cpu.server_ns),
        c.mean(),
        us(cpu.generator_ns),
        us(cpu.other_ns),
        (cpu.server_ns + cpu.generator_ns + cpu.other_ns) as f64 / 1e9 / wall,
        late.value_at_quantile(0.5),
        late.value_at_quantile(0.99),
        late.max(),
        cpu.server_faults,
        cpu.generator_faults,
    );
    total
}

/// The predictor alone, one thread, no gRPC: microseconds per streamed update (warm start carried),
/// the floor under the end-to-end latency and the ceiling on throughput per core.
fn predictor_baseline(
    registry: &std::path::Path,
    flights: &[Vec<Point>],
    method: balltraj_predictor::Method,
) {
    // Without the model every point would be answered with an error, and the figures would measure
    // errors: stop instead.
    let scan = match balltraj_server::Registry::load(registry) {
        Ok(scan) => scan,
        Err(e) => {
            eprintln!(
                "loopback: registry {} does not load: {e}",
                registry.display()
            );
            std::process::exit(2);
        }
    };
    let Ok(model) = scan.registry.resolve(BALL, "") else {
        eprintln!(
            "loopback: registry {} has no {BALL} model (refused: {:?})",
            registry.display(),
            scan.refused
        );
        std::process::exit(2);
    };
    let opts = balltraj_predictor::PredictOptions {
        method,
        ..Default::default()
    };
    let mut out = balltraj_predictor::Prediction::default();
    let mut per_update = histogram();
    let started = std::time::Instant::now();
    let mut updates = 0u64;
    // Cost by trajectory length so far: [1, 16), [16, 32), [32, 64), [64, 128), [128, ..).
    let mut by_len = [(0u64, 0.0f64); 5];
    for f in flights {
        let mut warm = balltraj_predictor::WarmStart::default();
        for n in 1..=f.len() {
            let t0 = std::time::Instant::now();
            let _ = balltraj_predictor::predict(model, &f[..n], &opts, &mut warm, &mut out);
            let us = t0.elapsed().as_secs_f64() * 1e6;
            let _ = per_update.record(us.max(1.0) as u64);
            let bucket = match n {
                0..16 => 0,
                16..32 => 1,
                32..64 => 2,
                64..128 => 3,
                _ => 4,
            };
            by_len[bucket].0 += 1;
            by_len[bucket].1 += us;
            updates += 1;
        }
    }
    let means: Vec<String> = ["<16", "16-31", "32-63", "64-127", ">=128"]
        .iter()
        .zip(by_len)
        .map(|(label, (n, us))| {
            format!("{label}: {:.0} us", if n > 0 { us / n as f64 } else { 0.0 })
        })
        .collect();
    println!(
        "predictor alone, mean cost by points so far: {}",
        means.join(", ")
    );
    let wall = started.elapsed().as_secs_f64();
    println!(
        "predictor alone: {updates} updates, mean {:.1} us/update ({:.0} updates/s on one core), p50 {} us p99 {} us",
        wall * 1e6 / updates as f64,
        updates as f64 / wall,
        per_update.value_at_quantile(0.5),
        per_update.value_at_quantile(0.99),
    );
}

/// One line on the target runs' p99s (microseconds, in run order): each, how many were at most
/// 1 ms, and their median: the latency of one run on a shared machine varies from run to run,
/// and whether a p99 holds reliably is a count over runs.
fn repeat_summary(p99s: &[u64]) -> String {
    let each: Vec<String> = p99s
        .iter()
        .map(|&p| format!("{:.2}", p as f64 / 1000.0))
        .collect();
    let within = p99s.iter().filter(|&&p| p <= 1000).count();
    let mut sorted = p99s.to_vec();
    sorted.sort_unstable();
    let median = match sorted.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => sorted[n / 2] as f64,
        n => (sorted[n / 2 - 1] + sorted[n / 2]) as f64 / 2.0,
    };
    format!(
        "--- target runs: p99 ms {}; at most 1 ms in {within} of {}; median {:.2} ms",
        each.join(", "),
        p99s.len(),
        median / 1000.0
    )
}

fn main() {
    let args = parse_args();
    let server_runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.server_threads.max(1))
        .thread_name("srv")
        .enable_all()
        .build()
        .expect("server runtime");
    let generator_runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.generator_threads.max(1))
        .thread_name("gen")
        .enable_all()
        .build()
        .expect("load generator runtime");
    let tmp = tempfile::tempdir().expect("tempdir");
    let registry = match &args.registry {
        Some(r) => r.clone(),
        None => {
            let model = bench_model();
            let dir = tmp.path().join(BALL).join(&model.version);
            std::fs::create_dir_all(&dir).expect("model dir");
            let (toml, weights) = model.to_parts().expect("encode bench model");
            std::fs::write(dir.join("model.toml"), toml).expect("write");
            std::fs::write(dir.join("weights.safetensors"), weights).expect("write");
            tmp.path().to_owned()
        }
    };
    let mut opts = SimulateOptions::clean(BALL, 64, 1);
    opts.rate_hz = 220.0;
    opts.noise_mm = 1.0;
    let flights: Vec<Vec<Point>> = simulate_flights(&opts)
        .expect("simulate")
        .into_iter()
        .map(|f| f.points)
        .filter(|p| p.len() >= 2)
        .collect();
    let mean_len = flights.iter().map(Vec::len).sum::<usize>() as f64 / flights.len() as f64;
    println!(
        "{} simulated {BALL} flights, {mean_len:.0} points each on average; registry {}; server threads {}, load generator threads {}, court clocks {}, pacing {}",
        flights.len(),
        registry.display(),
        args.server_threads,
        args.generator_threads,
        if args.aligned {
            "aligned"
        } else {
            "spread over one period"
        },
        match args.pacing {
            Pacing::Precise => "precise (one pacer thread; --pacing tokio for tokio intervals)",
            Pacing::Tokio =>
                "tokio intervals (1 ms timer: points due within a millisecond leave together)",
        },
    );
    println!("method: {:?} (the server's --default-method)", args.method);
    match args.step {
        Some(s) => println!(
            "samples every {s} s (PredictionOptions.step_s on every trajectory's first point)"
        ),
        None => println!("samples every 5 ms (the server's default step)"),
    }
    match args.bounce {
        Some(b) => println!(
            "bounce {} (PredictionOptions.bounce on every trajectory's first point)",
            if b { "on" } else { "off" }
        ),
        None => println!("bounce: the server's default (on: the model has a bounce model)"),
    }
    println!(
        "load generator decode: {}",
        match args.decode {
            Decode::Light =>
                "light (bench-only: seq, status, landing, compute_us; samples counted and skipped, not decoded; --decode full for the client crate's full prost decode)",
            Decode::Full =>
                "full (the client crate: every field of every response decoded by prost)",
        }
    );
    predictor_baseline(&registry, &flights, args.method.method());
    if args.predict_load > 0 {
        let mut opts = SimulateOptions::clean(&args.predict_ball, 16, 3);
        opts.noise_mm = 2.0;
        let requests: Vec<v1::PredictRequest> = simulate_flights(&opts)
            .expect("simulate the Predict load's flights")
            .into_iter()
            .map(|f| v1::PredictRequest {
                ball_type: args.predict_ball.clone(),
                points: f
                    .points
                    .iter()
                    .map(balltraj_client::client::to_wire)
                    .collect(),
                ..Default::default()
            })
            .collect();
        let mean = requests.iter().map(|r| r.points.len()).sum::<usize>() / requests.len().max(1);
        println!(
            "Predict load: {} clients calling back to back, {} {} flights of {mean} points on average",
            args.predict_load,
            requests.len(),
            args.predict_ball
        );
        let _ = PREDICT_LOAD.set((requests, args.predict_load));
    }
    let flights = std::sync::Arc::new(flights);

    let grpc = server_runtime
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .expect("bind");
    let endpoint = format!("http://{}", grpc.local_addr().expect("addr"));
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let mut config = Config::with_registry(&registry);
    config.max_streams = 10_000;
    config.default_method = args.method;
    let server = server_runtime.spawn(balltraj_server::serve(
        config,
        Listeners {
            grpc,
            metrics: None,
        },
        async {
            let _ = stop_rx.await;
        },
    ));

    let generator = Generator {
        aligned: args.aligned,
        decode: args.decode,
        step: args.step,
        pacing: args.pacing,
        bounce: args.bounce,
    };
    if args.generator_nice != 0 {
        renice_generator(args.generator_nice);
    } else {
        println!("load generator: worker threads at nice 0 (as started)");
    }
    generator_runtime.block_on(async move {
        // Warm-up (connections, allocator, caches), not reported.
        run(&endpoint, &flights, 4, 220.0, 1.0, generator).await;
        // And at the target load: the first run at 50 courts touches the memory of 50 courts'
        // streams for the first time (about 3,000 page faults in the server's threads and 6,600 in
        // the generator's, against under 1,000 and 2,000 in the runs after it), and its p99 was the
        // worst of every --repeat series. The target is about a server that has been serving; this
        // run is printed, not counted.
        println!(
            "--- warm-up at the target load ({} courts x {} points/s, 1 s; not counted)",
            args.courts, args.rate
        );
        run(&endpoint, &flights, args.courts, args.rate, 1.0, generator).await;
        println!("--- 4 courts x 220 points/s");
        run(&endpoint, &flights, 4, 220.0, args.seconds, generator).await;
        let mut p99s = Vec::with_capacity(args.repeat);
        for i in 0..args.repeat {
            if args.repeat > 1 {
                println!(
                    "--- target: {} courts x {} points/s (run {} of {})",
                    args.courts,
                    args.rate,
                    i + 1,
                    args.repeat
                );
            } else {
                println!(
                    "--- target: {} courts x {} points/s",
                    args.courts, args.rate
                );
            }
            let r = run(
                &endpoint,
                &flights,
                args.courts,
                args.rate,
                args.seconds,
                generator,
            )
            .await;
            let h = r.latency_us.unwrap_or_else(histogram);
            p99s.push(h.value_at_quantile(0.99));
        }
        if args.repeat > 1 {
            println!("{}", repeat_summary(&p99s));
        }
        if args.sweep {
            println!("--- sweep: offered load up, until p99 > 5 ms or the server falls behind");
            let mut best = 0.0f64;
            for total in [
                1000.0, 2000.0, 3000.0, 4000.0, 6000.0, 8000.0, 11_000.0, 15_000.0, 20_000.0,
                30_000.0, 40_000.0,
            ] {
                let rate = total / args.courts as f64;
                let r = run(
                    &endpoint,
                    &flights,
                    args.courts,
                    rate,
                    args.seconds,
                    generator,
                )
                .await;
                let h = r.latency_us.unwrap_or_else(histogram);
                let achieved = h.len() as f64 / args.seconds;
                let p99 = h.value_at_quantile(0.99);
                if r.errors > 0 {
                    println!(
                        "--- {} errors at {total:.0} points/s: the sweep stops",
                        r.errors
                    );
                    break;
                }
                if p99 > 5000 || achieved < 0.9 * total {
                    break;
                }
                best = best.max(achieved);
            }
            println!("--- highest throughput with p99 <= 5 ms: {best:.0} points/s");
        }
    });
    let _ = stop_tx.send(());
    let _ = server_runtime.block_on(server);
}
