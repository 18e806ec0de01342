//! Adversarial streams through one stream's sessions (`StreamSessions::handle`, exactly the code a
//! Track stream runs per request) with the shipped registry and a model of a ball's physics alone
//! (no seed network): realistic simulated flights of every
//! shipped ball and degenerate motions, spoiled by false detections, clock jitter, dropped frames,
//! long gaps, repeated or backward times, huge coordinates, wrong frame indices, and every option a
//! request may carry (methods, steps, horizons, the bounce, tilted surfaces, landing heights).
//!
//! The same cases also go through the unary `Predict` (the call, which conditions its points as a
//! stream does, and the library path under it on the points as given), and three at a time interleaved on one stream (two courts, a trajectory id on both), where each must
//! get exactly the answers it gets alone.
//!
//! What must hold for every request: an answer that is either a typed error that is not a caught
//! panic ("a server bug"), or a prediction whose every number is finite, whose samples run forward in
//! time, and whose flight after the bounce starts no earlier than its first landing.
//!
//! `BALLTRAJ_FUZZ_CASES` sets the number of cases (default 64, what CI runs; 3000 take about 30 s);
//! `BALLTRAJ_FUZZ_VERBOSE` prints each case's outcome, `BALLTRAJ_FUZZ_TRACE` every request, and
//! `BALLTRAJ_FUZZ_DUMP` every prediction.
use std::sync::{Arc, OnceLock};

use balltraj_client::simulate::{SimulateOptions, simulate_flights};
use balltraj_predictor::Point;
use balltraj_proto::v1;
use balltraj_server::Config;
use balltraj_server::metrics::Metrics;
use balltraj_server::session::{Reply, SessionCounter, SessionSettings, StreamSessions};
use proptest::prelude::*;
use prost::Message as _;
use prost::bytes::BytesMut;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::time::Instant;

/// The shipped balls, and a model of the catalogue tennis ball's physics alone (no seed network),
/// flown with tennis flights.
const BALLS: [&str; 7] = [
    "table_tennis",
    "tennis",
    "pickleball",
    "badminton",
    "volleyball",
    "throw",
    balltraj_tests::PHYSICS_ONLY_BALL,
];

/// A few noisy simulated flights of each ball, with drops and the flight after the bounce.
fn flights(ball: &str) -> &'static [Vec<Point>] {
    static FLIGHTS: OnceLock<Vec<Vec<Vec<Point>>>> = OnceLock::new();
    let all = FLIGHTS.get_or_init(|| {
        BALLS
            .iter()
            .map(|b| {
                let opts = SimulateOptions {
                    noise_mm: 2.0,
                    drop_prob: 0.02,
                    after_contact_s: Some(1.0),
                    ..SimulateOptions::clean(
                        if *b == balltraj_tests::PHYSICS_ONLY_BALL {
                            "tennis"
                        } else {
                            b
                        },
                        6,
                        11,
                    )
                };
                simulate_flights(&opts)
                    .expect("the catalogue simulates every shipped ball")
                    .into_iter()
                    .map(|f| f.points)
                    .collect()
            })
            .collect()
    });
    let i = BALLS
        .iter()
        .position(|b| *b == ball)
        .expect("a shipped ball");
    &all[i]
}

/// The motion a case streams before it is spoiled.
fn base_motion(rng: &mut ChaCha8Rng, ball: &str) -> Vec<Point> {
    let kind = rng.random_range(0..10);
    if kind < 6 {
        let f = flights(ball);
        return f[rng.random_range(0..f.len())].clone();
    }
    let n = rng.random_range(1..250);
    let dt = [1.0 / 200.0, 1.0 / 125.0, 1.0 / 30.0, 1e-4][rng.random_range(0..4)];
    let t0 = [0.0, 1e5, -3.0][rng.random_range(0..3)];
    let p0 = [
        rng.random_range(-5.0..5.0),
        rng.random_range(-5.0..5.0),
        rng.random_range(-1.0..3.0),
    ];
    let speed = [0.0, 0.01, 3.0, 30.0, 300.0][rng.random_range(0..5)];
    let dir = {
        let v: [f64; 3] = [
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ];
        let norm = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-9);
        [v[0] / norm, v[1] / norm, v[2] / norm]
    };
    (0..n)
        .map(|k| {
            let tau = k as f64 * dt;
            let g = match kind {
                // A straight line at constant speed (no gravity), possibly upward.
                6 => 0.0,
                // A ballistic flight.
                7 => -4.905 * tau * tau,
                // Circling in the horizontal plane.
                8 => 0.0,
                // Falling faster than gravity.
                _ => -50.0 * tau * tau,
            };
            let (x, y) = if kind == 8 {
                (p0[0] + (7.0 * tau).cos(), p0[1] + (7.0 * tau).sin())
            } else {
                (p0[0] + speed * dir[0] * tau, p0[1] + speed * dir[1] * tau)
            };
            Point::new(t0 + tau, x, y, p0[2] + speed * dir[2] * tau + g)
        })
        .collect()
}

/// One spoiled request stream: the points (with optional frames) and the trajectory's options.
struct Case {
    ball: &'static str,
    points: Vec<(Point, Option<u64>)>,
    options: Option<v1::PredictionOptions>,
    landing_z: Option<f64>,
    surface: Option<v1::Surface>,
}

fn spoil(seed: u64) -> Case {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let ball = BALLS[rng.random_range(0..BALLS.len())];
    let base = base_motion(&mut rng, ball);
    let outlier_p = [0.0, 0.02, 0.2, 0.6][rng.random_range(0..4)];
    let jitter_s = [0.0, 0.0005, 0.002, 0.02][rng.random_range(0..4)];
    let drop_p = [0.0, 0.1, 0.5][rng.random_range(0..3)];
    let frames = rng.random_range(0..4); // none, steady, steady with skips, arbitrary
    let mut points = Vec::with_capacity(base.len());
    let mut frame: u64 = rng.random_range(0..1_000_000);
    let mut shift = 0.0;
    for (k, p) in base.iter().enumerate() {
        frame += 1;
        if k > 0 && rng.random_bool(drop_p) {
            continue;
        }
        let mut q = *p;
        q.t += shift;
        if rng.random_bool(0.01) {
            // A long gap: the vision system lost the ball for a while.
            shift += rng.random_range(0.05..5.0);
        }
        if jitter_s > 0.0 {
            q.t += rng.random_range(-jitter_s..jitter_s);
        }
        if rng.random_bool(outlier_p) {
            let scale = [0.03, 0.5, 10.0, 1e4][rng.random_range(0..4)];
            q.x += rng.random_range(-scale..scale);
            q.y += rng.random_range(-scale..scale);
            q.z += rng.random_range(-scale..scale);
        }
        match rng.random_range(0..400) {
            0 => q.t = points.last().map_or(q.t, |(l, _): &(Point, _)| l.t),
            1 => q.t -= 1.0,
            2 => q.x = f64::NAN,
            3 => q.z = 1e15,
            4 => q.t = 1e300,
            _ => {}
        }
        let f = match frames {
            0 => None,
            1 => Some(frame),
            2 => Some(frame + rng.random_range(0..3)),
            _ => Some(rng.random_range(0..u64::MAX)),
        };
        points.push((q, f));
    }
    let method = rng.random_range(0..7);
    let options = rng.random_bool(0.8).then(|| v1::PredictionOptions {
        step_s: [
            None,
            Some(1e-4),
            Some(0.001),
            Some(0.005),
            Some(0.05),
            Some(1.0),
            Some(-1.0),
        ][rng.random_range(0..7)],
        horizon_s: [
            None,
            Some(0.01),
            Some(0.5),
            Some(2.0),
            Some(10.0),
            Some(1e3),
        ][rng.random_range(0..6)],
        method,
        bounce: [None, Some(true), Some(false)][rng.random_range(0..3)],
        // From a stream of their own, so that the rest of each case is as before planes existed.
        intercepts: intercept_planes(&mut ChaCha8Rng::seed_from_u64(seed ^ 0x1a7e_5ec7)),
        // The same: a surface kind the model may name (tennis names clay and grass), or not.
        surface_kind: ["", "", "", "clay", "grass", "ice"]
            [ChaCha8Rng::seed_from_u64(seed ^ 0x0050_face).random_range(0..6)]
        .to_owned(),
    });
    let landing_z = [
        None,
        None,
        Some(0.0),
        Some(rng.random_range(-3.0..3.0)),
        Some(1e9),
    ][rng.random_range(0..5)];
    let surface = match rng.random_range(0..5) {
        0 | 1 => None,
        2 => Some(v1::Surface {
            z0: rng.random_range(-1.0..1.0),
            slope_x: 0.0,
            slope_y: 0.0,
        }),
        3 => Some(v1::Surface {
            z0: rng.random_range(-1.0..1.0),
            slope_x: rng.random_range(-0.3..0.3),
            slope_y: rng.random_range(-0.3..0.3),
        }),
        _ => Some(v1::Surface {
            z0: rng.random_range(-1.0..1.0),
            slope_x: rng.random_range(-20.0..20.0),
            slope_y: rng.random_range(-20.0..20.0),
        }),
    };
    Case {
        ball,
        points,
        options,
        landing_z,
        surface,
    }
}

/// One stream's sessions with the server's defaults, expiry off, and room for `max` sessions.
fn stream(max: usize) -> StreamSessions {
    let mut config = Config::with_registry(balltraj_tests::shipped_registry_dir());
    config.session_idle = std::time::Duration::ZERO;
    StreamSessions::new(
        Arc::new(SessionSettings::from(&config)),
        Arc::new(SessionCounter::new(max)),
        Arc::new(Metrics::new()),
    )
}

/// Every number of the decoded response, as prost's `Debug` prints them, is finite.
fn run(seed: u64) -> Result<(), String> {
    let case = spoil(seed);
    if std::env::var_os("BALLTRAJ_FUZZ_VERBOSE").is_some() {
        eprintln!(
            "seed {seed}: start {} {} points",
            case.ball,
            case.points.len()
        );
    }
    let mut sessions = stream(16);
    let mut out = BytesMut::with_capacity(1 << 16);
    let mut answered = 0usize;
    let mut first_error: Option<String> = None;
    for (k, req) in requests(&case, "fuzz", "t").iter().enumerate() {
        out.clear();
        if std::env::var_os("BALLTRAJ_FUZZ_TRACE").is_some() {
            eprintln!("request {k}: {req:?}");
        }
        match sessions.handle(
            req,
            balltraj_tests::shipped_and_physics_only_registry(),
            Instant::now(),
            &mut out,
        ) {
            Err(e) => {
                let msg = e.to_string();
                first_error.get_or_insert_with(|| msg.clone());
                if msg.contains("panicked") {
                    return Err(format!("seed {seed}, point {k} ({}): {msg}", case.ball));
                }
            }
            Ok(Reply::Closed { .. }) => {}
            Ok(Reply::Prediction { .. }) => {
                answered += 1;
                let resp = v1::TrackResponse::decode(&out[..])
                    .map_err(|e| format!("seed {seed}, point {k}: undecodable response: {e}"))?;
                let debug = format!("{resp:?}");
                if balltraj_tests::non_finite_in(&debug) {
                    return Err(format!(
                        "seed {seed}, point {k} ({}): a non-finite number in {debug}",
                        case.ball
                    ));
                }
                if let Some(v1::track_response::Result::Prediction(pred)) = &resp.result {
                    if std::env::var_os("BALLTRAJ_FUZZ_DUMP").is_some() {
                        eprintln!("{k}: {pred:?}");
                    }
                    check_order(pred, planes(&case), points_scale(&case)).map_err(|e| {
                        format!(
                            "seed {seed}, point {k} ({}, options {:?}, landing_z {:?}, surface {:?}): {e}; points {:?}",
                            case.ball, case.options, case.landing_z, case.surface, &case.points[..=k]
                        )
                    })?;
                }
            }
        }
    }
    if std::env::var_os("BALLTRAJ_FUZZ_VERBOSE").is_some() {
        eprintln!(
            "seed {seed}: {} {} points, {answered} predictions, first error: {first_error:?}",
            case.ball,
            case.points.len()
        );
    }
    Ok(())
}

fn check_order(
    pred: &v1::Prediction,
    planes: &[v1::InterceptPlane],
    points_scale: f64,
) -> Result<(), String> {
    check_intercepts(pred, planes, points_scale)?;
    for (name, samples) in [
        ("samples", &pred.samples),
        ("bounce_samples", &pred.bounce_samples),
    ] {
        for w in samples.windows(2) {
            if w[1].t.partial_cmp(&w[0].t) != Some(std::cmp::Ordering::Greater) {
                return Err(format!(
                    "{name} not increasing in t: {} then {}",
                    w[0].t, w[1].t
                ));
            }
        }
    }
    for (name, landing) in [
        ("landing", &pred.landing),
        ("second_landing", &pred.second_landing),
    ] {
        if let Some(l) = landing
            && l.time_to_landing_s < 0.0
        {
            return Err(format!("{name} before the latest point: {l:?}"));
        }
    }
    if let (Some(second), Some(first)) = (&pred.second_landing, pred.bounce_samples.first())
        && second.point.as_ref().is_some_and(|p| p.t < first.t)
    {
        return Err(format!("second landing before the bounce: {second:?}"));
    }
    Ok(())
}

/// The largest finite coordinate of a case's points.
fn points_scale(case: &Case) -> f64 {
    case.points
        .iter()
        .flat_map(|(p, _)| [p.x, p.y, p.z])
        .filter(|v| v.is_finite())
        .fold(0.0, |m, v| m.max(v.abs()))
}

/// The planes a case's options ask to intercept.
fn planes(case: &Case) -> &[v1::InterceptPlane] {
    case.options.as_ref().map_or(&[][..], |o| &o.intercepts)
}

/// Planes to intercept: mostly none; else a few of every kind (heights, strike planes, tilted,
/// either way, each phase), now and then a bad one (no normal, a zero or non-finite normal, an
/// unknown phase) or more than the server takes.
fn intercept_planes(rng: &mut ChaCha8Rng) -> Vec<v1::InterceptPlane> {
    let n = [0, 0, 0, 1, 2, 3, 9][rng.random_range(0..7)];
    let vector = |x: f64, y: f64, z: f64| Some(v1::Vector3 { x, y, z });
    (0..n)
        .map(|_| {
            let point = vector(
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-0.5..2.0),
            );
            let normal = match rng.random_range(0..12) {
                0 => None,
                1 => vector(0.0, 0.0, 0.0),
                2 => vector(f64::NAN, 0.0, 1.0),
                3 | 4 => vector(0.0, 0.0, 1.0),
                5 | 6 => vector(1.0, 0.0, 0.0),
                _ => vector(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                ),
            };
            v1::InterceptPlane {
                point: if rng.random_bool(0.02) { None } else { point },
                normal,
                either_way: rng.random_bool(0.3),
                phase: [0, 0, 1, 2, 2, 7][rng.random_range(0..6)],
            }
        })
        .collect()
}

/// One intercept per plane asked for; each crossing on its plane, not before the latest point, with
/// a velocity, after the bounce only where the plane allows it and the bounce's samples are.
/// `points_scale`: the largest coordinate of the points sent (a crossing may be interpolated from
/// the latest of them, and rounding grows with it).
fn check_intercepts(
    pred: &v1::Prediction,
    planes: &[v1::InterceptPlane],
    points_scale: f64,
) -> Result<(), String> {
    if pred.intercepts.len() != planes.len() {
        return Err(format!(
            "{} intercepts for {} planes",
            pred.intercepts.len(),
            planes.len()
        ));
    }
    let last_t = pred.samples.first().map(|s| s.t - pred.step_s);
    for (k, (i, plane)) in pred.intercepts.iter().zip(planes).enumerate() {
        let Some(p) = &i.point else {
            if i.velocity.is_some() || i.uncertainty.is_some() || i.after_bounce {
                return Err(format!(
                    "intercept {k} without a point has other fields: {i:?}"
                ));
            }
            continue;
        };
        let (Some(q), Some(n)) = (&plane.point, &plane.normal) else {
            return Err(format!(
                "intercept {k} answered for a plane the server must refuse"
            ));
        };
        let len = (n.x * n.x + n.y * n.y + n.z * n.z).sqrt();
        let off = (n.x * (p.x - q.x) + n.y * (p.y - q.y) + n.z * (p.z - q.z)) / len;
        // Rounding scales with the samples the crossing is interpolated between, which a wild
        // flight may put far from it.
        let scale = pred
            .samples
            .iter()
            .chain(&pred.bounce_samples)
            .chain(pred.landing.as_ref().and_then(|l| l.point.as_ref()))
            .fold(
                1.0 + points_scale + q.x.abs() + q.y.abs() + q.z.abs(),
                |m, s| m.max(s.x.abs()).max(s.y.abs()).max(s.z.abs()),
            );
        if off.abs() > 1e-9 * scale {
            return Err(format!("intercept {k} is {off} m off its plane: {i:?}"));
        }
        if i.time_to_intercept_s < -1e-9 || i.velocity.is_none() {
            return Err(format!(
                "intercept {k} before the latest point or without a velocity: {i:?}"
            ));
        }
        // Once the trajectory's points have bounced, every crossing is after the bounce (points
        // waiting out of the fit next to a contact are still of the current flight).
        if pred.points_waiting > 2 || pred.segment_points + pred.points_waiting > pred.points_used {
            return Err(format!(
                "{} points waiting and {} fitted of {} used",
                pred.points_waiting, pred.segment_points, pred.points_used
            ));
        }
        let bounced = pred.segment_points + pred.points_waiting < pred.points_used;
        let in_bounce_samples = pred
            .bounce_samples
            .first()
            .is_some_and(|b| p.t >= b.t - 1e-9);
        // A point waiting next to a contact that the prediction without it puts before that point
        // is answered with the flight after the contact (`rebound::advance_to`, AfterContact): its
        // samples, landing and intercepts are after the bounce, and nothing of the bounce is left.
        let past_contact =
            pred.points_waiting > 0 && pred.bounce_samples.is_empty() && pred.bounce.is_none();
        if i.after_bounce && (plane.phase == 1 || !(bounced || in_bounce_samples || past_contact)) {
            return Err(format!(
                "intercept {k} after a bounce it may not be after: {i:?}"
            ));
        }
        if !i.after_bounce && (plane.phase == 2 || bounced) {
            return Err(format!(
                "intercept {k} before the bounce on an after-bounce plane: {i:?}"
            ));
        }
        if let (Some(last_t), false) = (last_t, in_bounce_samples)
            && pred
                .samples
                .last()
                .is_some_and(|s| p.t > s.t + 1e-9 || p.t < last_t - 1e-9)
        {
            return Err(format!("intercept {k} outside the samples: {i:?}"));
        }
        if let Some(u) = &i.uncertainty
            && (u.cov.len() != 6 || u.time_std_s < 0.0)
        {
            return Err(format!("intercept {k} has a malformed spread: {u:?}"));
        }
    }
    Ok(())
}

/// The same cases through the unary `Predict`: the call itself (`answer_predict`, which conditions
/// the points as a stream does), and the library path under it on the points as given, without the
/// conditioner (`options_from_wire`, `bounce_setup`, `predict_with_bounce`, `prediction_to_wire`),
/// every seventh prefix of the spoiled stream in turn.
fn run_unary(seed: u64) -> Result<(), String> {
    use balltraj_predictor::intercept::Intercepts;
    use balltraj_predictor::rebound::Continuation;
    use balltraj_predictor::{Prediction, WarmStart};
    use balltraj_server::session::{answer_predict, bounce_setup, predict_with_bounce};
    use balltraj_server::wire::{intercepts_from_wire, options_from_wire, prediction_to_wire};

    let case = spoil(seed);
    let config = Config::with_registry(balltraj_tests::shipped_registry_dir());
    let settings = SessionSettings::from(&config);
    let model = balltraj_tests::shipped_and_physics_only_registry()
        .current()
        .resolve(case.ball, "")
        .map_err(|e| e.to_string())?
        .clone();
    let Ok(opts) = options_from_wire(
        case.options.as_ref(),
        case.landing_z,
        &model,
        &settings.options,
    ) else {
        return Ok(());
    };
    let Ok(bounce) = bounce_setup(
        case.surface.as_ref(),
        case.landing_z,
        None,
        case.options.as_ref(),
        &model,
    ) else {
        return Ok(());
    };
    let Ok(planes_in_force) = intercepts_from_wire(case.options.as_ref(), bounce.bounce.is_some())
    else {
        return Ok(());
    };
    // The points a client could send: finite and increasing in t (the call refuses the rest).
    let mut points: Vec<Point> = Vec::with_capacity(case.points.len());
    let mut frames: Vec<Option<u64>> = Vec::with_capacity(case.points.len());
    for (p, frame) in &case.points {
        let finite = p.t.is_finite() && p.x.is_finite() && p.y.is_finite() && p.z.is_finite();
        if finite && points.last().is_none_or(|q| p.t > q.t) {
            points.push(*p);
            frames.push(*frame);
        }
    }
    // The call itself (`answer_predict`: the conditioner, then the prediction), on every seventh
    // prefix of the spoiled points as given and of the sendable ones, with their frames when each
    // point has one.
    let as_given: Vec<(Point, Option<u64>)> = case.points.clone();
    let sendable: Vec<(Point, Option<u64>)> = points.iter().copied().zip(frames).collect();
    for list in [&as_given, &sendable] {
        for n in (1..=list.len()).step_by(7) {
            let frames: Option<Vec<u64>> = list[..n].iter().map(|(_, f)| *f).collect();
            let req = v1::PredictRequest {
                ball_type: case.ball.into(),
                points: list[..n]
                    .iter()
                    .map(|(p, _)| v1::Point {
                        t: p.t,
                        x: p.x,
                        y: p.y,
                        z: p.z,
                    })
                    .collect(),
                frames: frames.unwrap_or_default(),
                landing_z: case.landing_z,
                options: case.options.clone(),
                surface: case.surface,
                ..Default::default()
            };
            match answer_predict(
                &req,
                balltraj_tests::shipped_and_physics_only_registry(),
                &settings,
                Instant::now(),
            ) {
                Err(e) => {
                    let msg = e.to_string();
                    if msg.contains("panicked") {
                        return Err(format!(
                            "seed {seed}, Predict of {n} points ({}): {msg}",
                            case.ball
                        ));
                    }
                }
                Ok(resp) => {
                    let debug = format!("{resp:?}");
                    if balltraj_tests::non_finite_in(&debug) {
                        return Err(format!(
                            "seed {seed}, Predict of {n} points ({}): a non-finite number in {debug}",
                            case.ball
                        ));
                    }
                    if let Some(wire) = &resp.prediction {
                        check_order(wire, planes(&case), points_scale(&case)).map_err(|e| {
                            format!("seed {seed}, Predict of {n} points ({}): {e}", case.ball)
                        })?;
                    }
                }
            }
        }
    }
    for n in (1..=points.len()).step_by(7) {
        let mut out = Prediction::default();
        let mut continuation = Continuation::default();
        let mut intercepts = Intercepts::new(planes_in_force.clone());
        if let Err(e) = predict_with_bounce(
            &model,
            &points[..n],
            &opts,
            &bounce,
            &mut WarmStart::default(),
            &mut out,
            &mut continuation,
            &mut intercepts,
        ) {
            let msg = e.to_string();
            if msg.contains("panicked") {
                return Err(format!("seed {seed}, {n} points ({}): {msg}", case.ball));
            }
            continue;
        }
        let wire = prediction_to_wire(&out, &continuation, &intercepts, &model, &opts, 0);
        if std::env::var_os("BALLTRAJ_FUZZ_DUMP").is_some() {
            eprintln!("{n}: {wire:?}");
        }
        let debug = format!("{wire:?}");
        if balltraj_tests::non_finite_in(&debug) {
            return Err(format!(
                "seed {seed}, {n} points ({}): a non-finite number in {debug}",
                case.ball
            ));
        }
        check_order(&wire, planes(&case), points_scale(&case)).map_err(|e| {
            format!(
                "seed {seed}, {n} points ({}, options {:?}, landing_z {:?}, surface {:?}): {e}",
                case.ball, case.options, case.landing_z, case.surface
            )
        })?;
    }
    Ok(())
}

/// The requests of one case, as trajectory `trajectory` of court `court`.
fn requests(case: &Case, court: &str, trajectory: &str) -> Vec<v1::TrackRequest> {
    case.points
        .iter()
        .enumerate()
        .map(|(k, (p, frame))| v1::TrackRequest {
            court_id: court.into(),
            trajectory_id: trajectory.into(),
            ball_type: if k == 0 {
                case.ball.into()
            } else {
                String::new()
            },
            point: Some(v1::Point {
                t: p.t,
                x: p.x,
                y: p.y,
                z: p.z,
            }),
            seq: k as u64,
            end: k + 1 == case.points.len(),
            landing_z: case.landing_z,
            options: case.options.clone(),
            frame: *frame,
            surface: case.surface,
            ..Default::default()
        })
        .collect()
}

/// Each answer as text (errors by their message; predictions without their compute time), in the
/// order the requests were sent on one stream.
fn answers(requests: &[v1::TrackRequest]) -> Vec<String> {
    let mut sessions = stream(64);
    let mut out = BytesMut::with_capacity(1 << 16);
    requests
        .iter()
        .map(|req| {
            out.clear();
            match sessions.handle(
                req,
                balltraj_tests::shipped_and_physics_only_registry(),
                Instant::now(),
                &mut out,
            ) {
                Err(e) => format!("error: {e}"),
                Ok(Reply::Closed { points }) => format!("closed: {points}"),
                Ok(Reply::Prediction { .. }) => match v1::TrackResponse::decode(&out[..]) {
                    Ok(v1::TrackResponse {
                        result: Some(v1::track_response::Result::Prediction(p)),
                        ..
                    }) => format!("{:?}", balltraj_tests::without_timing(&p)),
                    other => format!("undecodable: {other:?}"),
                },
            }
        })
        .collect()
}

/// Three spoiled trajectories on one stream, on two courts (two of them with the same trajectory
/// id), their requests interleaved at random: each trajectory gets exactly the answers it gets alone.
fn run_interleaved(seed: u64) -> Result<(), String> {
    let ids = [("a", "t"), ("b", "t"), ("a", "u")];
    let alone: Vec<Vec<v1::TrackRequest>> = ids
        .iter()
        .enumerate()
        .map(|(i, (court, id))| requests(&spoil(seed.wrapping_add(i as u64)), court, id))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut next = [0usize; 3];
    let mut order = Vec::new();
    while let Some(i) = {
        let open: Vec<usize> = (0..3).filter(|&i| next[i] < alone[i].len()).collect();
        (!open.is_empty()).then(|| open[rng.random_range(0..open.len())])
    } {
        order.push((i, next[i]));
        next[i] += 1;
    }
    let mixed: Vec<v1::TrackRequest> = order.iter().map(|&(i, k)| alone[i][k].clone()).collect();
    let got = answers(&mixed);
    for (i, reqs) in alone.iter().enumerate() {
        let want = answers(reqs);
        let mine: Vec<&String> = order
            .iter()
            .zip(&got)
            .filter(|((j, _), _)| *j == i)
            .map(|(_, a)| a)
            .collect();
        for (k, (a, b)) in mine.iter().zip(&want).enumerate() {
            if *a != b {
                return Err(format!(
                    "seed {seed}, trajectory {i}, request {k}: interleaved {a} but alone {b}"
                ));
            }
        }
    }
    Ok(())
}

/// Cases that failed once, kept: a false detection kilometres away among the first points (the
/// flight after the bounce then met the surface again at the contact's own time), a contact on a
/// grid point of the samples (two samples at one time), a timestamp of 1e300 s (the physics fit
/// integrated over it for hours), and, in a Predict call, an absurd rebound that met the surface
/// again within rounding of the contact; and since the twentieth stop two whose waiting point was
/// past its predicted contact (the check did not allow for that answer) and one whose carried
/// flight began 0.8 s after the latest point (`rebound::carry_continuation` now waits instead);
/// and since the twenty-first stop one that answered a second landing already past
/// (`rebound::advance_to` now drops it).
#[test]
fn the_cases_that_failed_once_pass() {
    for seed in [
        7351685481566257588,
        16775262086197458677,
        4630715594472409674,
        6107181127500686409,
        // A waiting point past its predicted contact, answered with the flight after it (twice).
        3358484923679570884,
        768651198067289349,
        // A flight change before the contact the prediction expected: the carried flight began
        // 0.8 s later, and a crossing was found on the chord across the gap.
        956081577675000565,
        // A waiting point past the second contact of a continuation on a surface above the
        // request's landing plane: that second landing was answered, already past.
        2809197323452289769,
    ] {
        run(seed).unwrap();
        run_unary(seed).unwrap();
    }
}

/// `BALLTRAJ_FUZZ_SEED=S cargo test -p balltraj-tests --test session_fuzz one_seed -- --ignored`:
/// replays one case (a failure's seed).
#[test]
#[ignore = "replays the case of BALLTRAJ_FUZZ_SEED"]
fn one_seed() {
    let seed = std::env::var("BALLTRAJ_FUZZ_SEED")
        .expect("BALLTRAJ_FUZZ_SEED")
        .parse()
        .expect("a u64 seed");
    run(seed).unwrap();
    run_unary(seed).unwrap();
}

proptest! {
    #![proptest_config(ProptestConfig { cases: balltraj_tests::fuzz_cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn no_request_panics_or_answers_a_non_finite_number(seed in any::<u64>()) {
        if let Err(e) = run(seed) {
            prop_assert!(false, "{}", e);
        }
    }

    #[test]
    fn interleaved_trajectories_get_the_answers_they_get_alone(seed in any::<u64>()) {
        if let Err(e) = run_interleaved(seed) {
            prop_assert!(false, "{}", e);
        }
    }

    #[test]
    fn no_predict_call_panics_or_answers_a_non_finite_number(seed in any::<u64>()) {
        if let Err(e) = run_unary(seed) {
            prop_assert!(false, "{}", e);
        }
    }
}
