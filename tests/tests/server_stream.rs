//! The Track stream end to end: one response per request in order, isolation of trajectories and
//! courts, inline errors for bad input, and the per-stream limits.
use balltraj_client::TrajectorySpec;
use balltraj_predictor::{PredictOptions, Prediction, WarmStart};
use balltraj_proto::v1::{self, ErrorCode, PredictionStatus, track_response};
use balltraj_tests::*;

/// What the predictor library itself gives for `points` with the test model and default options.
fn local_prediction(points: &[balltraj_predictor::Point], warm: &mut WarmStart) -> Prediction {
    let model = test_model(BALL, "1", [0.0, 0.0, 0.0]);
    let opts = PredictOptions {
        // The server's default method.
        method: balltraj_predictor::Method::Auto,
        landing_z: model.default_landing_z,
        ..PredictOptions::default()
    };
    let mut out = Prediction::default();
    // Errors (too few points) leave `out` empty, as the server then answers PREDICTION_FAILED.
    let _ = balltraj_predictor::predict(&model, points, &opts, warm, &mut out);
    out
}

fn spec(court: &str, trajectory: &str) -> TrajectorySpec {
    TrajectorySpec {
        court_id: court.to_owned(),
        trajectory_id: trajectory.to_owned(),
        ball_type: BALL.to_owned(),
        ..TrajectorySpec::default()
    }
}

#[tokio::test]
async fn every_point_gets_one_response_in_order_with_its_seq() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let points = typical_flight(60, 0);
    let mut client = server.client().await;
    let responses = client
        .track_trajectory(&spec("c1", "t1"), &points)
        .await
        .expect("track");

    assert_eq!(responses.len(), points.len() + 1);
    for (i, r) in responses.iter().enumerate() {
        assert_eq!(r.seq, i as u64);
        assert_eq!(r.court_id, "c1");
        assert_eq!(r.trajectory_id, "t1");
    }
    for (i, r) in responses[..points.len()].iter().enumerate() {
        let p = prediction(r);
        assert_eq!(p.points_used as usize, i + 1, "seq {i}");
        assert_eq!(p.ball_type, BALL);
        assert_eq!(p.model_version, "1");
        assert_eq!(p.step_s, 0.005);
        assert_eq!(p.landing_z, 0.0);
    }
    // The first points only warm up; later ones predict samples.
    assert_eq!(
        prediction(&responses[0]).status,
        PredictionStatus::WarmingUp as i32
    );
    let last = prediction(&responses[points.len() - 1]);
    assert_ne!(last.status, PredictionStatus::WarmingUp as i32);
    assert!(!last.samples.is_empty());
    assert!(last.samples[0].t > points[points.len() - 1].t);
    assert_eq!(
        responses[points.len()].result,
        Some(track_response::Result::Closed(v1::Closed {
            points: points.len() as u32
        }))
    );
    // The stream is a thin adapter: each update equals the library's, warm start carried along.
    let mut warm = WarmStart::default();
    for (i, r) in responses[..points.len()].iter().enumerate() {
        let expected = local_prediction(&points[..=i], &mut warm);
        let got = prediction(r);
        assert_eq!(
            got.samples,
            expected.samples.iter().map(wire).collect::<Vec<_>>(),
            "seq {i}"
        );
        assert_eq!(
            got.landing.as_ref().and_then(|l| l.point).map(|p| p.t),
            expected.landing.map(|l| l.point.t)
        );
    }
    server.stop().await.expect("clean stop");
}

#[tokio::test]
async fn interleaved_trajectories_and_concurrent_courts_predict_as_each_alone() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let flights: Vec<_> = (0..3).map(|k| typical_flight(40, k)).collect();

    // Each trajectory alone on its own stream.
    let mut alone = Vec::new();
    for (k, f) in flights.iter().enumerate() {
        let mut client = server.client().await;
        let r = client
            .track_trajectory(&spec("solo", &format!("t{k}")), f)
            .await
            .expect("track");
        alone.push(r);
    }

    // All three interleaved point by point on one stream.
    let mut requests = Vec::new();
    let mut seq = 0;
    for i in 0..40 {
        for (k, f) in flights.iter().enumerate() {
            let s = spec("mixed", &format!("t{k}"));
            let mut r = s.request(i as u64, wire(&f[i]));
            r.seq = seq;
            seq += 1;
            requests.push(r);
        }
    }
    let mixed = exchange(&server, requests).await;
    for (n, r) in mixed.iter().enumerate() {
        assert_eq!(r.seq, n as u64);
        let (i, k) = (n / 3, n % 3);
        assert_eq!(r.trajectory_id, format!("t{k}"));
        assert_eq!(
            without_timing(prediction(r)),
            without_timing(prediction(&alone[k][i])),
            "point {i} of t{k}"
        );
    }

    // Three courts at once, same trajectory ids on each: no court sees another's sessions.
    let tasks: Vec<_> = flights
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let endpoint = server.endpoint();
            let f = f.clone();
            tokio::spawn(async move {
                let mut client =
                    balltraj_client::BalltrajClient::connect(&endpoint, Default::default())
                        .await
                        .expect("connect");
                client
                    .track_trajectory(&spec(&format!("court{k}"), "same-id"), &f)
                    .await
                    .expect("track")
            })
        })
        .collect();
    for (k, task) in tasks.into_iter().enumerate() {
        let responses = task.await.expect("court task");
        for (i, r) in responses[..40].iter().enumerate() {
            assert_eq!(r.court_id, format!("court{k}"));
            assert_eq!(
                without_timing(prediction(r)),
                without_timing(prediction(&alone[k][i])),
                "court{k} point {i}"
            );
        }
    }
    server.stop().await.expect("clean stop");
}

#[tokio::test]
async fn each_bad_input_gets_its_inline_error_and_the_stream_goes_on() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let f = typical_flight(10, 0);
    let good = |seq: u64, i: usize| {
        let mut r = point_request("c", "t", seq, wire(&f[i]));
        if i > 0 {
            r.ball_type.clear();
        }
        r
    };
    let mut nan = good(2, 1);
    if let Some(p) = nan.point.as_mut() {
        p.x = f64::NAN;
    }
    let mut inf_t = good(3, 1);
    if let Some(p) = inf_t.point.as_mut() {
        p.t = f64::INFINITY;
    }
    let mut backwards = good(5, 2);
    if let Some(p) = backwards.point.as_mut() {
        p.t = f[0].t;
    }
    let repeated = good(6, 2); // the same t as seq 4's point
    let mut unknown = point_request("c", "other", 7, wire(&f[0]));
    unknown.ball_type = "curling_stone".to_owned();
    let mut missing = point_request("c", "third", 8, wire(&f[0]));
    missing.ball_type.clear();
    let mut changed = good(9, 2);
    changed.ball_type = "other_ball".to_owned();
    let mut empty_ids = good(10, 2);
    empty_ids.trajectory_id.clear();
    let mut no_point = good(11, 2);
    no_point.point = None;
    let mut bad_version = point_request("c", "fourth", 12, wire(&f[0]));
    bad_version.model_version = "99".to_owned();
    let mut bad_landing = point_request("c", "fifth", 13, wire(&f[0]));
    bad_landing.landing_z = Some(f64::NAN);
    let mut bad_step = point_request("c", "sixth", 14, wire(&f[0]));
    bad_step.options = Some(v1::PredictionOptions {
        step_s: Some(-0.01),
        ..Default::default()
    });
    let mut end = good(15, 3);
    end.end = true;
    let after_end = good(16, 4);
    let mut end_unknown = good(17, 3);
    end_unknown.trajectory_id = "never-opened".to_owned();
    end_unknown.point = None;
    end_unknown.end = true;

    let requests = vec![
        good(0, 0),
        good(1, 1),
        nan,
        inf_t,
        good(4, 2), // seq 2 and 3 were refused; the stream goes on
        backwards,
        repeated,
        unknown,
        missing,
        changed,
        empty_ids,
        no_point,
        bad_version,
        bad_landing,
        bad_step,
        end,
        after_end,
        end_unknown,
    ];
    let responses = exchange(&server, requests).await;
    let codes: Vec<_> = responses
        .iter()
        .map(|r| match &r.result {
            Some(track_response::Result::Error(e)) => {
                ErrorCode::try_from(e.code).unwrap_or(ErrorCode::Unspecified)
            }
            _ => ErrorCode::Unspecified,
        })
        .collect();
    use ErrorCode::*;
    assert_eq!(
        codes,
        [
            Unspecified,
            Unspecified,
            NonFinite,
            NonFinite,
            Unspecified,
            TimeNotIncreasing,
            TimeNotIncreasing,
            UnknownBallType,
            MissingBallType,
            InvalidArgument,
            InvalidArgument,
            InvalidArgument,
            UnknownBallType,
            NonFinite,
            NonFinite,
            Unspecified,
            TrajectoryEnded,
            InvalidArgument,
        ]
    );
    assert_eq!(prediction(&responses[1]).points_used, 2);
    assert_eq!(prediction(&responses[4]).points_used, 3);
    // The end request's point (seq 15) was accepted, then the trajectory closed.
    assert_eq!(prediction(&responses[15]).points_used, 4);
    assert!(
        point_error(&responses[2]).1.contains("x is NaN"),
        "{}",
        point_error(&responses[2]).1
    );
    assert!(point_error(&responses[7]).1.contains("curling_stone"));
    assert!(point_error(&responses[12]).1.contains("99"));
    for (i, r) in responses.iter().enumerate() {
        assert_eq!(r.seq, i as u64);
    }
    server.stop().await.expect("clean stop");
}

#[tokio::test]
async fn session_and_point_limits_answer_inline_and_free_on_end() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |c| {
        c.max_sessions_per_court = 2;
        c.max_sessions = 3;
        c.max_points_per_trajectory = 4;
    })
    .await;
    let f = typical_flight(6, 0);
    let first = |court: &str, t: &str, seq| point_request(court, t, seq, wire(&f[0]));
    let later = |t: &str, seq, i: usize| {
        let mut r = point_request("a", t, seq, wire(&f[i]));
        r.ball_type.clear();
        r
    };
    let mut end_a1 = later("a1", 0, 0);
    end_a1.point = None;
    end_a1.end = true;
    let requests_a = vec![
        first("a", "a1", 0),
        first("a", "a2", 1),
        first("a", "a3", 2), // third on court a: per-court limit
        later("a1", 3, 1),
        later("a1", 4, 2),
        later("a1", 5, 3),
        later("a1", 6, 4), // fifth point: per-trajectory limit
        {
            let mut e = end_a1;
            e.seq = 7;
            e
        },
        first("a", "a4", 8), // a1 is closed, so a4 fits again
    ];
    let responses = exchange(&server, requests_a).await;
    assert_eq!(point_error(&responses[2]).0, ErrorCode::LimitExceeded);
    assert!(
        point_error(&responses[2])
            .1
            .contains("--max-sessions-per-court")
    );
    assert_eq!(prediction(&responses[5]).points_used, 4);
    assert_eq!(point_error(&responses[6]).0, ErrorCode::LimitExceeded);
    assert!(
        point_error(&responses[6])
            .1
            .contains("--max-points-per-trajectory")
    );
    assert_eq!(
        responses[7].result,
        Some(track_response::Result::Closed(v1::Closed { points: 4 }))
    );
    prediction(&responses[8]);

    // The stream above ended, freeing its sessions; now fill the server-wide limit from two courts
    // on two streams held open together.
    let mut client = server.client().await;
    let (tx_b, mut rx_b) = client.track().await.expect("track b");
    let (tx_c, mut rx_c) = client.track().await.expect("track c");
    tx_b.send(first("b", "b1", 0)).await.expect("send");
    tx_b.send(first("b", "b2", 1)).await.expect("send");
    prediction(&rx_b.next().await.expect("b0").expect("b0"));
    prediction(&rx_b.next().await.expect("b1").expect("b1"));
    tx_c.send(first("c", "c1", 0)).await.expect("send");
    prediction(&rx_c.next().await.expect("c0").expect("c0"));
    tx_c.send(first("c", "c2", 1)).await.expect("send");
    let r = rx_c.next().await.expect("c1").expect("c1");
    assert_eq!(point_error(&r).0, ErrorCode::LimitExceeded);
    assert!(point_error(&r).1.contains("--max-sessions"));
    server.stop().await.expect("clean stop");
}

#[tokio::test]
async fn stream_limit_and_message_size_end_with_a_status() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |c| {
        c.max_streams = 1;
        c.max_message_bytes = 200;
    })
    .await;
    let mut client = server.client().await;
    let (tx1, mut rx1) = client.track().await.expect("first stream");
    tx1.send(point_request("c", "t", 0, wire(&typical_flight(1, 0)[0])))
        .await
        .expect("send");
    prediction(&rx1.next().await.expect("r0").expect("r0"));

    match client.track().await {
        Ok(_) => panic!("a second stream was accepted beyond --max-streams 1"),
        Err(err) => match err {
            balltraj_client::ClientError::Status(s) => {
                assert_eq!(s.code(), tonic::Code::ResourceExhausted);
                assert!(s.message().contains("--max-streams"), "{}", s.message());
            }
            other => panic!("expected a status, got {other}"),
        },
    }

    let mut big = point_request("c", "t2", 1, wire(&typical_flight(1, 0)[0]));
    big.trajectory_id = "x".repeat(400);
    tx1.send(big).await.expect("send big");
    let status = match rx1.next().await {
        Some(Err(balltraj_client::ClientError::Status(s))) => s,
        other => panic!("expected the stream to end with a status, got {other:?}"),
    };
    assert_eq!(status.code(), tonic::Code::OutOfRange, "{status:?}");

    // The first stream is gone, so its slot is free again.
    let (tx2, mut rx2) = client
        .track()
        .await
        .expect("a stream after the first ended");
    tx2.send(point_request("c", "t", 0, wire(&typical_flight(1, 0)[0])))
        .await
        .expect("send");
    prediction(&rx2.next().await.expect("r").expect("r"));
    server.stop().await.expect("clean stop");
}

#[tokio::test]
async fn predict_rpc_matches_the_stream_and_refuses_bad_requests() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let f = typical_flight(30, 1);
    let mut client = server.client().await;
    let streamed = client
        .track_trajectory(&spec("c", "t"), &f)
        .await
        .expect("track");
    let request = v1::PredictRequest {
        ball_type: BALL.to_owned(),
        points: f.iter().map(wire).collect(),
        ..Default::default()
    };
    let one_shot = client
        .predict(request.clone())
        .await
        .expect("predict")
        .prediction
        .expect("prediction");
    // The one-shot call is a cold prediction by the same predictor: exactly what the library gives.
    let expected = local_prediction(&f, &mut WarmStart::default());
    assert_eq!(one_shot.points_used, 30);
    assert_eq!(
        one_shot.samples,
        expected.samples.iter().map(wire).collect::<Vec<_>>()
    );
    assert_eq!(
        one_shot.constants.map(|c| c.c_x2),
        Some(expected.constants.c_x2)
    );
    assert_eq!(prediction(&streamed[29]).points_used, 30);

    let mut unknown = request.clone();
    unknown.ball_type = "nope".to_owned();
    let mut backwards = request.clone();
    backwards.points.swap(3, 4);
    let mut empty = request.clone();
    empty.points.clear();
    for (req, code) in [
        (unknown, tonic::Code::NotFound),
        (backwards, tonic::Code::InvalidArgument),
        (empty, tonic::Code::InvalidArgument),
    ] {
        match client.predict(req).await {
            Err(balltraj_client::ClientError::Status(s)) => assert_eq!(s.code(), code, "{s:?}"),
            other => panic!("expected {code:?}, got {other:?}"),
        }
    }
    server.stop().await.expect("clean stop");
}

/// With one Predict slot, many calls at once all get their answer (they wait their turn), each the
/// same as the call alone.
#[tokio::test]
async fn predict_calls_beyond_the_slots_wait_their_turn() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |c| c.max_predict_calls = 1).await;
    let client = server.client().await;
    let request = v1::PredictRequest {
        ball_type: BALL.to_owned(),
        points: typical_flight(30, 1).iter().map(wire).collect(),
        ..Default::default()
    };
    let alone = client
        .clone()
        .predict(request.clone())
        .await
        .expect("predict")
        .prediction
        .map(|p| without_timing(&p));
    let calls: Vec<_> = (0..8)
        .map(|_| {
            let mut c = client.clone();
            let r = request.clone();
            tokio::spawn(async move { c.predict(r).await })
        })
        .collect();
    for call in calls {
        let got = call.await.expect("task").expect("predict").prediction;
        assert_eq!(got.map(|p| without_timing(&p)), alone);
    }
    // The calls have their own latency histogram (the per-point one saw no point), and none waits.
    let text = server.metrics_text().await;
    for line in [
        "balltraj_predict_calls_total 9",
        "balltraj_predict_call_latency_seconds_count 9",
        "balltraj_prediction_latency_seconds_count 0",
        "balltraj_predict_waiting 0",
    ] {
        assert!(text.lines().any(|l| l == line), "{line} in {text}");
    }
    server.stop().await.expect("clean stop");
}
