//! The Track protocol against a reference model: random sequences of requests that use the stream
//! the way a careless or broken vision system might (several courts and trajectories interleaved,
//! ids reused after `end`, the first point without a ball type or with an unknown one, the ball type
//! or the landing height changed mid-flight, repeated times, NaN, requests with neither point nor end, `end` alone, empty or
//! over-long ids, every limit reached). Two streams share the server's session count.
//!
//! For each request the answer must be the one a small model of the protocol expects (which error,
//! or a prediction, or the closing count), a prediction must count exactly the points its
//! trajectory has taken, the server's count of open sessions must equal the model's after every
//! request, and when a stream goes its sessions are freed. Through the real server (gRPC), the same
//! sequences must get exactly one response per request, in order, echoing its seq and ids, with the
//! error code the sessions gave, and the server's metrics must count every point and every error by
//! its code: nothing a client sent is silently lost.
//!
//! `BALLTRAJ_FUZZ_CASES` sets the number of cases (default 64).
use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, OnceLock};

use balltraj_client::simulate::{SimulateOptions, simulate_flights};
use balltraj_predictor::Point;
use balltraj_proto::v1::{self, track_response};
use balltraj_server::Config;
use balltraj_server::metrics::Metrics;
use balltraj_server::session::{
    MAX_ID_BYTES, Reply, SessionCounter, SessionError, SessionSettings, StreamSessions,
};
use proptest::prelude::*;
use prost::Message as _;
use prost::bytes::BytesMut;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::time::Instant;

const BALLS: [&str; 2] = ["table_tennis", "throw"];
const COURTS: [&str; 2] = ["a", "b"];
const MAX_PER_COURT: usize = 2;
const MAX_IN_ALL: usize = 5;
const MAX_POINTS: usize = 40;

/// One clean simulated flight of each ball (every trajectory of a case streams its ball's points in
/// order; the conditioner takes them all).
fn flight(ball: &str) -> &'static [Point] {
    static FLIGHTS: OnceLock<Vec<Vec<Point>>> = OnceLock::new();
    let all = FLIGHTS.get_or_init(|| {
        BALLS
            .iter()
            .map(|b| {
                let opts = SimulateOptions {
                    noise_mm: 1.0,
                    ..SimulateOptions::clean(b, 1, 5)
                };
                simulate_flights(&opts).expect("simulates")[0]
                    .points
                    .clone()
            })
            .collect()
    });
    &all[BALLS.iter().position(|b| *b == ball).expect("a ball")]
}

fn settings() -> Arc<SessionSettings> {
    let mut config = Config::with_registry(balltraj_tests::shipped_registry_dir());
    config.session_idle = std::time::Duration::ZERO;
    config.max_sessions_per_court = MAX_PER_COURT;
    config.max_sessions = MAX_IN_ALL;
    config.max_points_per_trajectory = MAX_POINTS;
    Arc::new(SessionSettings::from(&config))
}

/// What the model expects of one request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Expect {
    /// A prediction counting this many points.
    Prediction {
        points: usize,
    },
    /// A prediction, or PREDICTION_FAILED, counting this many points (the point is kept either way).
    PredictionOrFailed {
        points: usize,
    },
    Closed {
        points: usize,
    },
    InvalidArgument,
    MissingBallType,
    Unknown,
    NonFinite,
    TimeNotIncreasing,
    Ended,
    PerCourt,
    InAll,
    PointsLimit,
}

#[derive(Debug, Clone)]
struct Open {
    ball: &'static str,
    /// The landing height the first point set (fixed for the trajectory).
    landing_z: Option<f64>,
    /// Points taken so far.
    taken: usize,
    /// Index of the next point of the ball's flight to send.
    next: usize,
}

/// The protocol as the model understands it, for one stream (the count of open sessions is shared
/// with the other stream).
#[derive(Debug, Default)]
struct Model {
    open: BTreeMap<(String, String), Open>,
    ended: BTreeSet<(String, String)>,
    /// The highest trajectory id number drawn so far.
    next_id: usize,
}

impl Model {
    fn per_court(&self, court: &str) -> usize {
        self.open.keys().filter(|(c, _)| c == court).count()
    }
}

/// One generated request and what the model expects of it. `models[s]` is the model of stream `s`.
fn next_request(
    rng: &mut ChaCha8Rng,
    models: &mut [Model; 2],
    stream: usize,
    seq: u64,
) -> (v1::TrackRequest, Expect) {
    let in_all: usize = models.iter().map(|m| m.open.len()).sum();
    let model = &mut models[stream];
    let court = match rng.random_range(0..40) {
        0 => String::new(),
        1 => "c".repeat(MAX_ID_BYTES + 1),
        _ => COURTS[rng.random_range(0..COURTS.len())].to_owned(),
    };
    // Mostly a trajectory this court has open; else a new id, or any id used before (ended, open
    // elsewhere, or never used).
    let open_here: Vec<&String> = model
        .open
        .keys()
        .filter(|(c, _)| *c == court)
        .map(|(_, t)| t)
        .collect();
    let trajectory = match rng.random_range(0..100) {
        0 => String::new(),
        1 => "t".repeat(MAX_ID_BYTES + 1),
        r if r < 70 && !open_here.is_empty() => {
            open_here[rng.random_range(0..open_here.len())].clone()
        }
        r if r < 90 => {
            model.next_id += 1;
            format!("t{}", model.next_id)
        }
        _ => format!("t{}", rng.random_range(0..=model.next_id + 1)),
    };
    let key = (court.clone(), trajectory.clone());
    let mut req = v1::TrackRequest {
        court_id: court.clone(),
        trajectory_id: trajectory.clone(),
        seq,
        ..Default::default()
    };
    let kind = rng.random_range(0..100);
    let ids_bad = court.is_empty()
        || trajectory.is_empty()
        || court.len() > MAX_ID_BYTES
        || trajectory.len() > MAX_ID_BYTES;
    let open = model.open.get(&key).cloned();
    // Flights end now and then, mostly long ones (some after the point limit was reached).
    let taken = open.as_ref().map_or(0, |o| o.taken);
    req.end = kind >= 98 || rng.random_range(0..100) < if taken > 30 { 8 } else { 2 };
    // The trajectory's ball (a new one picks its ball), and the ball type the request names: the
    // right one, none, an unknown one, or another ball.
    let ball = open
        .as_ref()
        .map_or(BALLS[rng.random_range(0..BALLS.len())], |o| o.ball);
    req.ball_type = match rng.random_range(0..20) {
        0 => String::new(),
        1 => "curling_stone".to_owned(),
        2 => {
            BALLS[(BALLS.iter().position(|b| *b == ball).unwrap_or(0) + 1) % BALLS.len()].to_owned()
        }
        _ if open.is_some() && rng.random_range(0..2) == 0 => String::new(),
        _ => ball.to_owned(),
    };
    // The landing height: a new trajectory sets one now and then; a later request mostly leaves
    // it out, sometimes repeats the first one's, and sometimes changes it (refused: it is fixed).
    req.landing_z = match (&open, rng.random_range(0..30)) {
        (None, 0..=7) => Some(0.0),
        (Some(o), 0) => Some(o.landing_z.unwrap_or(0.0) + 0.125),
        (Some(o), 1..=3) => o.landing_z,
        _ => None,
    };
    // A new trajectory streams the flight of the ball it names (when it names a known one).
    let ball = match (&open, BALLS.iter().find(|b| **b == req.ball_type)) {
        (None, Some(named)) => *named,
        _ => ball,
    };
    let next = open.as_ref().map_or(0, |o| o.next);
    let points = flight(ball);
    assert!(
        points.len() > MAX_POINTS + 1,
        "{ball}'s flight is too short"
    );
    let point_of = |p: &Point| v1::Point {
        t: p.t,
        x: p.x,
        y: p.y,
        z: p.z,
    };
    // What the point is: none, the trajectory's next point, its previous one again, or NaN.
    #[derive(PartialEq)]
    enum Pt {
        None,
        Next,
        Repeat,
        Nan,
    }
    let pt = match kind {
        0..=4 => Pt::None,
        5..=9 if next > 0 => Pt::Repeat,
        10..=12 => Pt::Nan,
        k if k >= 98 => Pt::None,
        _ => Pt::Next,
    };
    req.point = match pt {
        Pt::None => None,
        Pt::Next => Some(point_of(&points[next])),
        Pt::Repeat => Some(point_of(&points[next - 1])),
        Pt::Nan => Some(v1::Point {
            x: f64::NAN,
            ..point_of(&points[next])
        }),
    };

    let expect = if ids_bad {
        Expect::InvalidArgument
    } else if let Some(o) = open {
        let changed = (!req.ball_type.is_empty() && req.ball_type != o.ball)
            || (req.landing_z.is_some() && req.landing_z != o.landing_z);
        let refused = if changed {
            Some(Expect::InvalidArgument)
        } else {
            match pt {
                Pt::None => None,
                Pt::Nan => Some(Expect::NonFinite),
                _ if o.taken >= MAX_POINTS => Some(Expect::PointsLimit),
                Pt::Repeat => Some(Expect::TimeNotIncreasing),
                Pt::Next => None,
            }
        };
        let taken = o.taken + usize::from(refused.is_none() && pt == Pt::Next);
        let expect = match (refused, &pt) {
            (Some(e), _) => e,
            (None, Pt::None) if req.end => Expect::Closed { points: o.taken },
            (None, Pt::None) => Expect::InvalidArgument,
            (None, _) => Expect::PredictionOrFailed { points: taken },
        };
        let entry = model.open.get_mut(&key).expect("open");
        entry.taken = taken;
        if pt == Pt::Next && refused.is_none() {
            entry.next += 1;
        }
        if req.end {
            model.open.remove(&key);
            model.ended.insert(key);
        }
        expect
    } else if model.ended.contains(&key) {
        Expect::Ended
    } else if pt == Pt::None {
        Expect::InvalidArgument
    } else if req.ball_type.is_empty() {
        Expect::MissingBallType
    } else if pt == Pt::Nan {
        Expect::NonFinite
    } else if !BALLS.contains(&req.ball_type.as_str()) {
        Expect::Unknown
    } else if model.per_court(&court) >= MAX_PER_COURT {
        Expect::PerCourt
    } else if in_all >= MAX_IN_ALL {
        Expect::InAll
    } else {
        let ball = BALLS
            .iter()
            .copied()
            .find(|b| *b == req.ball_type)
            .expect("a ball");
        let taken = 1;
        if req.end {
            model.ended.insert(key);
        } else {
            model.open.insert(
                key,
                Open {
                    ball,
                    landing_z: req.landing_z,
                    taken,
                    next: next + 1,
                },
            );
        }
        Expect::PredictionOrFailed { points: taken }
    };
    (req, expect)
}

/// What a session answer is, for comparing with the model and with the server's.
fn outcome(r: &Result<Reply, SessionError>, out: &[u8]) -> Result<(Expect, Option<usize>), String> {
    Ok(match r {
        Ok(Reply::Prediction { .. }) => {
            let resp = v1::TrackResponse::decode(out).map_err(|e| format!("undecodable: {e}"))?;
            let Some(track_response::Result::Prediction(p)) = resp.result else {
                return Err(format!("a prediction reply without a prediction: {resp:?}"));
            };
            let n = p.points_used as usize;
            (Expect::Prediction { points: n }, Some(n))
        }
        Ok(Reply::Closed { points }) => (
            Expect::Closed {
                points: *points as usize,
            },
            None,
        ),
        Err(e) => (
            match e {
                SessionError::InvalidArgument(_) => Expect::InvalidArgument,
                SessionError::MissingBallType { .. } => Expect::MissingBallType,
                SessionError::Unknown(_) => Expect::Unknown,
                SessionError::NonFinite { .. } => Expect::NonFinite,
                SessionError::TimeNotIncreasing { .. } => Expect::TimeNotIncreasing,
                SessionError::Ended { .. } => Expect::Ended,
                SessionError::SessionsPerCourt { .. } => Expect::PerCourt,
                SessionError::SessionsInAll { .. } => Expect::InAll,
                SessionError::PointsPerTrajectory { .. } => Expect::PointsLimit,
                SessionError::PredictionFailed(e) => {
                    if e.to_string().contains("panicked") {
                        return Err(format!("a caught panic: {e}"));
                    }
                    Expect::PredictionOrFailed { points: usize::MAX }
                }
                SessionError::Expired { .. } => {
                    return Err(format!("expired with expiry off: {e}"));
                }
            },
            None,
        ),
    })
}

fn matches(expect: Expect, got: Expect) -> bool {
    match (expect, got) {
        (Expect::PredictionOrFailed { points }, Expect::Prediction { points: n }) => points == n,
        (Expect::PredictionOrFailed { .. }, Expect::PredictionOrFailed { .. }) => true,
        (e, g) => e == g,
    }
}

/// One request of a case: its stream (0 or 1), the request, what the model expects, and how many
/// sessions the model has open in all after it.
type Step = (usize, v1::TrackRequest, Expect, usize);

/// A case: its requests.
fn generate(seed: u64) -> Vec<Step> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut models = [Model::default(), Model::default()];
    let n = rng.random_range(20..400);
    let mut seqs = [0u64; 2];
    (0..n)
        .map(|_| {
            let stream = usize::from(rng.random_range(0..4) == 0);
            let (req, expect) = next_request(&mut rng, &mut models, stream, seqs[stream]);
            seqs[stream] += 1;
            let open = models.iter().map(|m| m.open.len()).sum();
            (stream, req, expect, open)
        })
        .collect()
}

/// Runs a case through two streams' sessions sharing one count; the answer of every request, as the
/// wire's error code (0 for a prediction or a closing count).
fn run(seed: u64) -> Result<Vec<i32>, String> {
    let case = generate(seed);
    let settings = settings();
    let counter = Arc::new(SessionCounter::new(MAX_IN_ALL));
    let metrics = Arc::new(Metrics::new());
    let mut streams = [
        StreamSessions::new(settings.clone(), counter.clone(), metrics.clone()),
        StreamSessions::new(settings, counter.clone(), metrics.clone()),
    ];
    let mut out = BytesMut::with_capacity(1 << 16);
    let mut codes = Vec::with_capacity(case.len());
    for (k, (s, req, expect, open)) in case.iter().enumerate() {
        out.clear();
        let r = streams[*s].handle(
            req,
            balltraj_tests::shipped_registry(),
            Instant::now(),
            &mut out,
        );
        let (got, _) = outcome(&r, &out).map_err(|e| format!("seed {seed}, request {k}: {e}"))?;
        if !matches(*expect, got) {
            return Err(format!(
                "seed {seed}, request {k} on stream {s} ({} / {}, ball {:?}, point {:?}, end {}): expected {expect:?}, got {got:?} ({r:?})",
                req.court_id.chars().take(8).collect::<String>(),
                req.trajectory_id.chars().take(8).collect::<String>(),
                req.ball_type,
                req.point,
                req.end
            ));
        }
        codes.push(match &r {
            Ok(_) => 0,
            Err(e) => e.code() as i32,
        });
        let lens = streams[0].len() + streams[1].len();
        let gauge = metrics.active_sessions.get();
        if counter.open() != *open || lens != *open || gauge != *open as i64 {
            return Err(format!(
                "seed {seed}, request {k}: {} sessions counted, {lens} held and {gauge} in the metrics, but {open} open",
                counter.open()
            ));
        }
    }
    let [first, second] = streams;
    let left = second.len();
    drop(first);
    if counter.open() != left {
        return Err(format!(
            "seed {seed}: a stream went, {} sessions still counted, {left} open",
            counter.open()
        ));
    }
    drop(second);
    if counter.open() != 0 || metrics.active_sessions.get() != 0 {
        return Err(format!(
            "seed {seed}: both streams went, {} sessions still counted",
            counter.open()
        ));
    }
    Ok(codes)
}

/// The same case through the real server: two Track streams, one response per request, in order,
/// echoing seq and ids, with the code the sessions gave.
async fn run_server(
    server: &balltraj_tests::TestServer,
    seed: u64,
    tally: &mut Tally,
) -> Result<(), String> {
    let case = generate(seed);
    let codes = run(seed)?;
    let mut client = server.client().await;
    let mut senders = Vec::new();
    let mut receivers = Vec::new();
    for _ in 0..2 {
        let (tx, rx) = client.track().await.map_err(|e| format!("open: {e}"))?;
        senders.push(tx);
        receivers.push(rx);
    }
    // Requests go one at a time, each answered before the next, so that the two streams' shares of
    // the session count change in the order the model saw them.
    for (k, (s, req, _, _)) in case.iter().enumerate() {
        senders[*s]
            .send(req.clone())
            .await
            .map_err(|e| format!("seed {seed}, request {k}: send: {e}"))?;
        let resp = receivers[*s]
            .next()
            .await
            .ok_or_else(|| format!("seed {seed}, request {k}: the stream ended"))?
            .map_err(|e| format!("seed {seed}, request {k}: stream status {e}"))?;
        if resp.seq != req.seq
            || resp.court_id != req.court_id
            || resp.trajectory_id != req.trajectory_id
        {
            return Err(format!(
                "seed {seed}, request {k}: answered seq {} court {:?} trajectory {:?}",
                resp.seq, resp.court_id, resp.trajectory_id
            ));
        }
        let code = match &resp.result {
            Some(track_response::Result::Error(e)) => e.code,
            Some(_) => 0,
            None => return Err(format!("seed {seed}, request {k}: an empty response")),
        };
        tally.points += u64::from(req.point.is_some());
        if code != 0 {
            *tally.errors.entry(code).or_default() += 1;
        }
        if code != codes[k] {
            return Err(format!(
                "seed {seed}, request {k}: the server answered code {code}, the sessions {}: {resp:?}",
                codes[k]
            ));
        }
    }
    // Close both streams and wait until the server has closed them too: their sessions are freed
    // by then, so the next case starts with the server's session count at zero.
    drop(senders);
    for mut rx in receivers {
        while let Some(r) = rx.next().await {
            if let Ok(resp) = r {
                return Err(format!("seed {seed}: a response to no request: {resp:?}"));
            }
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: balltraj_tests::fuzz_cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn every_request_gets_the_answer_the_protocol_says(seed in any::<u64>()) {
        if let Err(e) = run(seed) {
            prop_assert!(false, "{}", e);
        }
    }
}

/// What the server's metrics must have counted.
#[derive(Debug, Default)]
struct Tally {
    points: u64,
    errors: BTreeMap<i32, u64>,
}

/// The value of the metric line that starts with `name` (labels included) in `text`.
fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .find(|l| l.starts_with(name) && l[name.len()..].starts_with(' '))
        .and_then(|l| l[name.len()..].trim().parse().ok())
}

#[tokio::test]
async fn through_the_server_every_request_gets_one_response_with_its_code() {
    let server =
        balltraj_tests::TestServer::start_with(&balltraj_tests::shipped_registry_dir(), |c| {
            c.session_idle = std::time::Duration::ZERO;
            c.max_sessions_per_court = MAX_PER_COURT;
            c.max_sessions = MAX_IN_ALL;
            c.max_points_per_trajectory = MAX_POINTS;
        })
        .await;
    let cases = balltraj_tests::fuzz_cases().div_ceil(4);
    let mut tally = Tally::default();
    for seed in 0..u64::from(cases) {
        // Each case on two fresh streams (the last case's are closed, their sessions freed).
        run_server(&server, seed, &mut tally).await.unwrap();
    }
    // The metrics counted every point and every error by its code, and no session is left.
    let text = server.metrics_text().await;
    assert_eq!(
        metric(&text, "balltraj_points_total"),
        Some(tally.points as f64),
        "{text}"
    );
    for code in 1..=9 {
        let Ok(name) = v1::ErrorCode::try_from(code) else {
            continue;
        };
        let line = format!(
            "balltraj_point_errors_total{{code=\"{}\"}}",
            name.as_str_name()
        );
        assert_eq!(
            metric(&text, &line),
            Some(tally.errors.get(&code).copied().unwrap_or(0) as f64),
            "{line} in {text}"
        );
    }
    assert!(tally.errors.len() >= 7, "too few kinds of error: {tally:?}");
    assert_eq!(
        metric(&text, "balltraj_active_sessions"),
        Some(0.0),
        "{text}"
    );
}

/// Found by the model above: an `end` alone that named another ball than its trajectory's was
/// taken as a plain end. It is refused like a point naming another ball, and still closes.
#[test]
fn an_end_naming_another_ball_is_refused_and_still_closes() {
    let counter = Arc::new(SessionCounter::new(MAX_IN_ALL));
    let mut sessions = StreamSessions::new(settings(), counter.clone(), Arc::new(Metrics::new()));
    let mut out = BytesMut::new();
    let p = &flight("table_tennis")[0];
    let first = v1::TrackRequest {
        court_id: "a".into(),
        trajectory_id: "t".into(),
        ball_type: "table_tennis".into(),
        point: Some(v1::Point {
            t: p.t,
            x: p.x,
            y: p.y,
            z: p.z,
        }),
        ..Default::default()
    };
    assert!(
        sessions
            .handle(
                &first,
                balltraj_tests::shipped_registry(),
                Instant::now(),
                &mut out
            )
            .is_ok()
    );
    let end = v1::TrackRequest {
        ball_type: "throw".into(),
        point: None,
        end: true,
        seq: 1,
        ..first.clone()
    };
    let r = sessions.handle(
        &end,
        balltraj_tests::shipped_registry(),
        Instant::now(),
        &mut out,
    );
    assert!(
        matches!(&r, Err(SessionError::InvalidArgument(m)) if m.contains("ball_type changed")),
        "{r:?}"
    );
    assert_eq!(counter.open(), 0, "the end closed the trajectory");
    let again = sessions.handle(
        &first,
        balltraj_tests::shipped_registry(),
        Instant::now(),
        &mut out,
    );
    assert!(
        matches!(again, Err(SessionError::Ended { .. })),
        "{again:?}"
    );
}

/// What the first point fixed (landing height, version pin, options, surface) may be repeated on a
/// later request, or left out; a change is refused with INVALID_ARGUMENT naming the field, and the
/// trajectory goes on as its first point set it.
#[test]
fn a_change_of_what_the_first_point_fixed_is_refused_by_name() {
    let counter = Arc::new(SessionCounter::new(MAX_IN_ALL));
    let mut sessions = StreamSessions::new(settings(), counter, Arc::new(Metrics::new()));
    let mut out = BytesMut::new();
    let points = flight("table_tennis");
    let at = |k: usize| {
        let p = &points[k];
        Some(v1::Point {
            t: p.t,
            x: p.x,
            y: p.y,
            z: p.z,
        })
    };
    let options = Some(v1::PredictionOptions {
        horizon_s: Some(1.0),
        ..Default::default()
    });
    let surface = v1::Surface {
        z0: 0.76,
        slope_x: 0.0,
        slope_y: 0.01,
    };
    let first = v1::TrackRequest {
        court_id: "a".into(),
        trajectory_id: "t".into(),
        ball_type: "table_tennis".into(),
        point: at(0),
        options,
        surface: Some(surface),
        ..Default::default()
    };
    let mut handle = |req: &v1::TrackRequest| {
        out.clear();
        sessions.handle(
            req,
            balltraj_tests::shipped_registry(),
            Instant::now(),
            &mut out,
        )
    };
    assert!(handle(&first).is_ok());
    // Repeated unchanged, or the version the trajectory resolved to: taken.
    let repeat = v1::TrackRequest {
        point: at(1),
        seq: 1,
        model_version: "1".into(),
        ..first.clone()
    };
    assert!(matches!(handle(&repeat), Ok(Reply::Prediction { .. })));
    let later = |k: usize| v1::TrackRequest {
        court_id: "a".into(),
        trajectory_id: "t".into(),
        point: at(k),
        seq: k as u64,
        ..Default::default()
    };
    for (k, field, req) in [
        (
            2,
            "landing_z",
            v1::TrackRequest {
                landing_z: Some(0.5),
                ..later(2)
            },
        ),
        (
            2,
            "model_version",
            v1::TrackRequest {
                model_version: "999".into(),
                ..later(2)
            },
        ),
        (
            2,
            "options",
            v1::TrackRequest {
                options: Some(v1::PredictionOptions {
                    horizon_s: Some(2.0),
                    ..Default::default()
                }),
                ..later(2)
            },
        ),
        (
            2,
            "surface",
            v1::TrackRequest {
                surface: Some(v1::Surface { z0: 0.0, ..surface }),
                ..later(2)
            },
        ),
    ] {
        let r = handle(&req);
        assert!(
            matches!(&r, Err(SessionError::InvalidArgument(m)) if m.starts_with(field)),
            "{field} at {k}: {r:?}"
        );
    }
    // The refused points were not taken: the next one is the trajectory's third.
    match handle(&later(2)) {
        Ok(Reply::Prediction { .. }) => {
            let resp = v1::TrackResponse::decode(&out[..]).expect("decodes");
            let Some(track_response::Result::Prediction(p)) = resp.result else {
                panic!("a prediction: {resp:?}");
            };
            assert_eq!(p.points_used, 3);
        }
        other => panic!("expected a prediction, got {other:?}"),
    }
}
