//! Robust input end to end: a false detection metres away is answered `point_rejected` and does not
//! move the prediction; frame indices give the fitted clock period.
use balltraj_proto::v1::{self, track_response};
use balltraj_tests::*;

fn requests(
    trajectory: &str,
    points: &[balltraj_predictor::Point],
    frames: bool,
) -> Vec<v1::TrackRequest> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| v1::TrackRequest {
            frame: frames.then_some(5_000 + i as u64),
            ..point_request("c1", trajectory, i as u64, wire(p))
        })
        .collect()
}

#[tokio::test]
async fn a_false_detection_metres_away_is_rejected_and_flagged() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let clean = typical_flight(40, 0);
    let mut dirty = clean.clone();
    dirty[25].x += 2.0;
    dirty[25].z -= 1.0;
    let with = exchange(&server, requests("dirty", &dirty, false)).await;
    let without = exchange(&server, requests("clean", &clean, false)).await;
    let rejected = prediction(&with[25]);
    assert!(rejected.point_rejected);
    assert!(
        rejected.rejection_reason.starts_with("unreachable: 2.2"),
        "{}",
        rejected.rejection_reason
    );
    assert_eq!(rejected.points_used, 25);
    assert_eq!(
        without_timing(rejected).samples,
        without_timing(prediction(&with[24])).samples
    );
    for (i, r) in with.iter().enumerate().take(40).skip(26) {
        let p = prediction(r);
        assert!(
            !p.point_rejected && p.rejection_reason.is_empty(),
            "seq {i}"
        );
        assert_eq!(p.points_used as usize, i, "seq {i}");
    }
    // The flight without the detection predicts the same landing within 2 mm (the rejected point skips
    // one update, so the warm starts differ; the seed's error correction then stops at a different
    // iterate within its tolerance, see balltraj_predictor::seed::correction_tol).
    let (a, b) = (prediction(&with[39]), prediction(&without[39]));
    let (la, lb) = (
        a.landing.unwrap().point.unwrap(),
        b.landing.unwrap().point.unwrap(),
    );
    assert!((la.x - lb.x).hypot(la.y - lb.y) < 2e-3, "{la:?} vs {lb:?}");
    assert!(without.iter().all(|r| !prediction(r).point_rejected));
}

/// 40 points of a flight on a 220 Hz clock whose timestamps jitter by +-1 ms (deterministic).
fn jittered_flight() -> Vec<balltraj_predictor::Point> {
    let mut points = typical_flight(40, 1);
    for (i, p) in points.iter_mut().enumerate() {
        p.t += 0.001 * ((i * 7919 % 13) as f64 / 6.0 - 1.0);
    }
    points
}

#[tokio::test]
async fn frame_indices_give_the_clock_period() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let points = jittered_flight();
    let responses = exchange(&server, requests("t", &points, true)).await;
    assert_eq!(
        prediction(&responses[3]).clock_period_s,
        0.0,
        "not trusted after 4 points"
    );
    let period = prediction(&responses[39]).clock_period_s;
    assert!((period - 1.0 / 220.0).abs() < 2e-5, "period {period}");
    let bad = exchange(
        &server,
        vec![
            v1::TrackRequest {
                frame: Some(9),
                ..point_request("c1", "f", 0, wire(&points[0]))
            },
            v1::TrackRequest {
                frame: Some(9),
                ..point_request("c1", "f", 1, wire(&points[1]))
            },
        ],
    )
    .await;
    assert!(matches!(
        bad[1].result,
        Some(track_response::Result::Error(_))
    ));
    let (code, message) = point_error(&bad[1]);
    assert_eq!(code, v1::ErrorCode::InvalidArgument);
    assert!(
        message.contains("frame index does not increase"),
        "{message}"
    );
}

/// A false detection that opens a trajectory: the second point, unreachable from it, is rejected
/// and flagged; once the points after it agree, the first is taken out (points_used counts only the
/// flight), and the prediction at the end is the one of the flight without the false point.
#[tokio::test]
async fn a_false_detection_that_opens_a_trajectory_is_taken_out() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let clean = typical_flight(41, 0);
    let mut dirty = clean.clone();
    dirty[0].x += 3.0;
    dirty[0].z += 1.0;
    let with = exchange(&server, requests("dirty", &dirty, false)).await;
    let without = exchange(&server, requests("clean", &clean[1..], false)).await;
    let second = prediction(&with[1]);
    assert!(second.point_rejected);
    assert!(
        second.rejection_reason.starts_with("unreachable"),
        "{}",
        second.rejection_reason
    );
    assert_eq!(second.points_used, 1);
    // From the third point on, the flight's own points only: the first is out.
    let used: Vec<u32> = with[2..]
        .iter()
        .map(|r| prediction(r).points_used)
        .collect();
    let want: Vec<u32> = (2..=40).collect();
    assert_eq!(used, want);
    assert!(with[2..].iter().all(|r| !prediction(r).point_rejected));
    let (a, b) = (prediction(&with[40]), prediction(&without[39]));
    let (la, lb) = (
        a.landing.unwrap().point.unwrap(),
        b.landing.unwrap().point.unwrap(),
    );
    assert!((la.x - lb.x).hypot(la.y - lb.y) < 2e-3, "{la:?} vs {lb:?}");
}

/// The unary Predict conditions its points as a Track stream does: a false detection among them is
/// left out and counted, its answer is the stream's last, frames give the fitted clock, and a
/// point the conditioner refuses refuses the call, naming the point.
#[tokio::test]
async fn predict_conditions_its_points_as_the_stream_does() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let mut client = server.client().await;
    let clean = typical_flight(40, 0);
    let mut dirty = clean.clone();
    dirty[25].x += 2.0;
    dirty[25].z -= 1.0;
    let call = |points: &[balltraj_predictor::Point], frames: Vec<u64>| v1::PredictRequest {
        ball_type: BALL.to_owned(),
        points: points.iter().map(wire).collect(),
        frames,
        ..Default::default()
    };
    let mut predict = async |req: v1::PredictRequest| client.predict(req).await;
    let with = predict(call(&dirty, vec![])).await.expect("predict");
    let without = predict(call(&clean, vec![])).await.expect("predict");
    assert_eq!(with.points_rejected, 1);
    assert_eq!(without.points_rejected, 0);
    let (a, b) = (with.prediction.unwrap(), without.prediction.unwrap());
    assert_eq!(a.points_used, 39);
    assert!(!a.point_rejected, "the last point was not the false one");
    let (la, lb) = (
        a.landing.unwrap().point.unwrap(),
        b.landing.unwrap().point.unwrap(),
    );
    // Cold fits of the same 39 and 40 real points: one point apart.
    assert!((la.x - lb.x).hypot(la.y - lb.y) < 5e-3, "{la:?} vs {lb:?}");
    // The same points through a stream: Predict answers what the stream's last update answers.
    let streamed = exchange(&server, requests("dirty", &dirty, false)).await;
    let last = prediction(&streamed[39]);
    assert_eq!(last.points_used, a.points_used);
    // The false detection last: flagged, and left out.
    let flagged = predict(call(&dirty[..26], vec![])).await.expect("predict");
    let p = flagged.prediction.unwrap();
    assert_eq!(flagged.points_rejected, 1);
    assert!(p.point_rejected && p.rejection_reason.starts_with("unreachable"));
    assert_eq!(p.points_used, 25);

    // Frames: the fitted clock's period, as the stream states it.
    let jittered = jittered_flight();
    let frames: Vec<u64> = (0..40).map(|i| 5_000 + i).collect();
    let clocked = predict(call(&jittered, frames.clone()))
        .await
        .expect("predict");
    let period = clocked.prediction.unwrap().clock_period_s;
    assert!((period - 1.0 / 220.0).abs() < 2e-5, "period {period}");

    // Refused, naming the problem: frames not one per point, a frame that does not increase, and a
    // gap longer than a flight.
    let mut backwards = frames.clone();
    backwards.swap(10, 11);
    let mut gap = clean.clone();
    for p in &mut gap[20..] {
        p.t += 3.0;
    }
    for (req, needle) in [
        (
            call(&jittered, frames[..39].to_vec()),
            "39 frames for 40 points",
        ),
        (
            call(&jittered, backwards),
            "point 11: frame index does not increase",
        ),
        (call(&gap, vec![]), "point 20: time jumps"),
    ] {
        match predict(req).await {
            Err(balltraj_client::ClientError::Status(s)) => {
                assert_eq!(s.code(), tonic::Code::InvalidArgument, "{s:?}");
                assert!(s.message().contains(needle), "{}", s.message());
            }
            other => panic!("expected INVALID_ARGUMENT ({needle}), got {other:?}"),
        }
    }
    server.stop().await.expect("clean stop");
}

/// `balltraj predict`'s library part: a recording file with a false detection, sent whole or its
/// first points, in one Predict call; the answer counts the point left out.
#[tokio::test]
async fn a_recording_file_is_predicted_in_one_call() {
    use balltraj_client::one_shot::{OneShotError, predict_recording};
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let mut client = server.client().await;
    let mut points = typical_flight(40, 0);
    points[25].x += 2.0;
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("shot.csv");
    let mut csv = String::from("frame,t,x,y,z\n");
    for (i, p) in points.iter().enumerate() {
        csv.push_str(&format!("{i},{},{},{},{}\n", p.t, p.x, p.y, p.z));
    }
    std::fs::write(&file, csv).expect("write");
    let recording =
        balltraj_client::recording::load_recording(&file, Default::default(), 0.0).expect("load");
    let whole = predict_recording(
        &mut client,
        &recording,
        BALL,
        None,
        v1::Method::Unspecified,
        &[],
        None,
    )
    .await
    .expect("predict");
    assert_eq!(whole.points_sent, 40);
    assert_eq!(whole.response.points_rejected, 1);
    assert_eq!(whole.last_t, points[39].t);
    let p = whole.response.prediction.expect("prediction");
    assert_eq!(p.points_used, 39);
    assert!(p.landing.is_some());
    let first = predict_recording(
        &mut client,
        &recording,
        BALL,
        Some(20),
        v1::Method::Physics,
        &[],
        None,
    )
    .await
    .expect("predict");
    assert_eq!(first.points_sent, 20);
    assert_eq!(first.response.points_rejected, 0);
    assert_eq!(
        first.response.prediction.expect("prediction").method,
        "physics"
    );
    assert!(matches!(
        predict_recording(
            &mut client,
            &recording,
            BALL,
            Some(0),
            v1::Method::Unspecified,
            &[],
            None
        )
        .await,
        Err(OneShotError::NothingToSend)
    ));
    match predict_recording(
        &mut client,
        &recording,
        "nope",
        None,
        v1::Method::Unspecified,
        &[],
        None,
    )
    .await
    {
        Err(OneShotError::Call(balltraj_client::ClientError::Status(s))) => {
            assert_eq!(s.code(), tonic::Code::NotFound, "{s:?}")
        }
        other => panic!("expected NOT_FOUND, got {other:?}"),
    }
    server.stop().await.expect("clean stop");
}
