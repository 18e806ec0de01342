//! End to end: simulate a small data set, start the real server on port 0, replay it with the real
//! client's replay engine, and check counts, the JSON report's fields and the accuracy on noise-free
//! simulated flights.
use balltraj_client::recording::{Units, load_dataset};
use balltraj_client::replay::{ReplayOptions, ReplayReport, replay};
use balltraj_client::simulate::{SimulateOptions, simulate_dataset};
use balltraj_client::{BalltrajClient, ConnectOptions};
use balltraj_proto::v1;
use balltraj_tests::{TestServer, replay_options as options, test_model, write_model};

/// A registry with one model of `ball` (the controls seed-fit and physics need no trained MLP). Its
/// per-ball constants come from the simulated ball's physics rather than the shuttlecock's defaults: the
/// drag constant k for the physics baseline, and for the seed closed forms c_z3 = -200 m/s, c_y2 = -0.05
/// /s: what the trainer's pooled calibration finds for thrown balls (a ball far from its terminal speed
/// wants a nearly linear term; the shuttlecock's -12 m/s costs centimetres here).
fn registry(ball: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut model = test_model(ball, "1", [0.0, 0.0, 0.0]);
    if let Some(spec) = balltraj_predictor::physics::balls::ball_spec(ball) {
        let k = spec.aero().drag_k;
        model.drag_k = k;
        model.constants.c_z3 = -200.0;
        model.constants.c_y2 = -0.05;
    }
    write_model(dir.path(), &model);
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_counts_every_point_and_reports_all_json_fields() {
    let data = tempfile::tempdir().expect("tempdir");
    let sim = SimulateOptions {
        noise_mm: 1.0,
        drop_prob: 0.02,
        ..SimulateOptions::clean("throw", 5, 42)
    };
    let summary = simulate_dataset(&sim, data.path()).expect("simulate");
    // One broken file next to the simulated ones: counted, skipped, the rest replayed.
    std::fs::write(
        data.path().join("recordings/broken.csv"),
        "t,x,y,z\n0,0,0,1\n0,0,0,1\n",
    )
    .expect("write");
    let dataset = load_dataset(data.path(), Units::default()).expect("load");
    assert_eq!(dataset.files_failed(), 1);

    let reg = registry("throw");
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let (report, replayed) = replay(&dataset, &options(&server, v1::Method::SeedFit, 2))
        .await
        .expect("replay");
    assert_eq!(report.points_sent, summary.points as u64);
    assert_eq!(report.responses, report.points_sent);
    assert_eq!(report.point_errors, 0, "{:?}", report.point_error_codes);
    assert_eq!(report.files_failed, 1);
    assert_eq!(
        (report.recordings, report.courts, report.trajectories_closed),
        (5, 2, 5)
    );
    assert!(
        report.stream_errors.is_empty(),
        "{:?}",
        report.stream_errors
    );
    assert_eq!(
        report.predictions_ok + report.predictions_warming_up + report.predictions_not_converged,
        report.responses
    );
    assert!(report.latency_us.p50 >= 1 && report.latency_us.p50 <= report.latency_us.p99);
    assert!(report.latency_us.p99 <= report.latency_us.max);
    assert!(report.throughput_per_s > 0.0);
    assert_eq!(replayed.len(), 5);
    assert_eq!(report.recordings_scored, 5, "every simulated throw bounces");

    // The JSON object has exactly the fields issue 4 names (and the added ones).
    let json: serde_json::Value = serde_json::to_value(&report).expect("json");
    for key in [
        "points_sent",
        "responses",
        "point_errors",
        "files_failed",
        "latency_us",
        "throughput_per_s",
        "accuracy",
    ] {
        assert!(json.get(key).is_some(), "missing {key}");
    }
    for key in ["p50", "p90", "p99", "max"] {
        assert!(json["latency_us"][key].is_u64(), "latency_us.{key}");
    }
    let rows = json["accuracy"].as_array().expect("accuracy list");
    let remaining: Vec<u64> = rows
        .iter()
        .map(|r| r["remaining_ms"].as_u64().unwrap_or(0))
        .collect();
    assert_eq!(remaining, vec![400, 300, 200, 100, 50]);
    for r in rows {
        for key in [
            "n",
            "horizontal_median_m",
            "horizontal_p90_m",
            "error3d_median_m",
            "error3d_p90_m",
            "missing",
        ] {
            assert!(r.get(key).is_some(), "accuracy row missing {key}");
        }
    }
    let back: ReplayReport = serde_json::from_value(json).expect("round trip");
    assert_eq!(back, report);

    // Other remaining times on request (--remaining-ms): those rows, in that order, and a time the
    // default set has is scored exactly as there (the same flights, the same answers).
    let opts = ReplayOptions {
        remaining_ms: vec![600, 50],
        ..options(&server, v1::Method::SeedFit, 2)
    };
    let (custom, _) = replay(&dataset, &opts).await.expect("replay");
    let ms: Vec<u32> = custom.accuracy.iter().map(|r| r.remaining_ms).collect();
    assert_eq!(ms, vec![600, 50]);
    assert_eq!(custom.accuracy[1], report.accuracy[4]);
    let long = &custom.accuracy[0];
    assert_eq!(
        long.n + long.missing + long.unscorable + long.too_short,
        5,
        "{long:?}"
    );
    server.stop().await.expect("stop");
}

/// Noise-free simulated throws, scored at 100 and 50 ms before the last point before the bounce.
///
/// The bound: with no noise the only error is the model's, over a short extrapolation. The
/// physics baseline fits gravity and drag to the points; the simulated ball also has a small Magnus
/// term (spin of at most 5 rad/s) and a drag constant different from the test model's, which over the
/// last 100 ms (the ball moving ~4-6 m/s) shifts it by well under a centimetre. The seed closed forms
/// fitted to the whole observed flight reproduce a smooth drag flight to millimetres over 100 ms. Yet an
/// off-by-one in the scored point (5 ms at 300 Hz ~ 3 cm), a wrong landing plane or a sign error in a
/// frame transform would exceed them. Measured when written (8 flights, seed 7): seed-fit 1.3 mm
/// horizontal / 6.1 mm 3D median at 100 ms, physics 0.0 / 0.5 mm; the bounds (2 cm median, 4 cm p90,
/// 2 cm 3D median) leave room for solver changes, not for a broken pipeline.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn noise_free_flights_are_predicted_within_centimetres_near_the_bounce() {
    let data = tempfile::tempdir().expect("tempdir");
    let sim = SimulateOptions {
        rate_hz: 300.0,
        ..SimulateOptions::clean("throw", 8, 7)
    };
    simulate_dataset(&sim, data.path()).expect("simulate");
    let dataset = load_dataset(data.path(), Units::default()).expect("load");
    let reg = registry("throw");
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    for method in [v1::Method::SeedFit, v1::Method::Physics] {
        let (report, _) = replay(&dataset, &options(&server, method, 1))
            .await
            .expect("replay");
        assert_eq!(
            report.point_errors, 0,
            "{method:?}: {:?}",
            report.point_error_codes
        );
        assert_eq!(report.recordings_scored, 8);
        for row in report.accuracy.iter().filter(|r| r.remaining_ms <= 100) {
            assert_eq!(row.n, 8, "{method:?} at {} ms: {row:?}", row.remaining_ms);
            let (med, p90) = (
                row.horizontal_median_m.unwrap_or(f64::MAX),
                row.horizontal_p90_m.unwrap_or(f64::MAX),
            );
            assert!(
                med < 0.05 && p90 < 0.10,
                "{method:?} at {} ms: median {med} p90 {p90}",
                row.remaining_ms
            );
            let e3 = row.error3d_median_m.unwrap_or(f64::MAX);
            assert!(
                e3 < 0.05,
                "{method:?} at {} ms: 3D median {e3}",
                row.remaining_ms
            );
        }
        // Errors shrink as the bounce nears (medians at 400 ms vs 50 ms).
        let first = report.accuracy[0].horizontal_median_m.unwrap_or(0.0);
        let last = report.accuracy[4].horizontal_median_m.unwrap_or(f64::MAX);
        assert!(last <= first, "{method:?}: 50 ms {last} vs 400 ms {first}");
    }
    server.stop().await.expect("stop");
}

/// Through the server, physics states each landing's uncertainty and it covers the truth about as
/// often as it says; seed-fit states none. Simulated throws with 2 mm of noise (what the test
/// model's fit assumes), scored with the recorded truth's 2 mm. Measured when written (16 flights,
/// seed 5): 55 % of 80 landings inside the 50 % ellipse and 90 % inside the 90 % one; with the
/// spread a factor of 3 too small (uncertainty_scale 1/3) 12 % and 39 %, which the bounds reject.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn physics_states_a_landing_uncertainty_that_covers_the_truth() {
    let data = tempfile::tempdir().expect("tempdir");
    let sim = SimulateOptions {
        noise_mm: 2.0,
        ..SimulateOptions::clean("throw", 16, 5)
    };
    simulate_dataset(&sim, data.path()).expect("simulate");
    let dataset = load_dataset(data.path(), Units::default()).expect("load");
    let reg = registry("throw");
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let opts = |method| ReplayOptions {
        truth_noise_m: 0.002,
        ..options(&server, method, 1)
    };
    let (physics, _) = replay(&dataset, &opts(v1::Method::Physics))
        .await
        .expect("replay");
    let (seed_fit, _) = replay(&dataset, &opts(v1::Method::SeedFit))
        .await
        .expect("replay");
    let (mut n, mut in50, mut in90) = (0, 0.0, 0.0);
    for (p, s) in physics.accuracy.iter().zip(&seed_fit.accuracy) {
        assert_eq!(p.uncertainty_n, p.n, "{p:?}");
        assert!(p.n > 0, "{p:?}");
        assert_eq!(s.uncertainty_n, 0, "{s:?}");
        assert_eq!((s.within_50, s.within_90), (None, None), "{s:?}");
        n += p.n;
        in50 += p.within_50.expect("covered") * p.n as f64;
        in90 += p.within_90.expect("covered") * p.n as f64;
    }
    let (f50, f90) = (in50 / n as f64, in90 / n as f64);
    eprintln!("{n} physics landings: {f50:.2} inside the 50 % ellipse, {f90:.2} inside the 90 %");
    assert!(
        (0.35..=0.75).contains(&f50),
        "{f50} inside the 50 % ellipse"
    );
    assert!(f90 >= 0.75, "{f90} inside the 90 % ellipse");
    server.stop().await.expect("stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unknown_ball_type_is_answered_inline_and_counted() {
    let data = tempfile::tempdir().expect("tempdir");
    simulate_dataset(&SimulateOptions::clean("tennis", 2, 3), data.path()).expect("simulate");
    let dataset = load_dataset(data.path(), Units::default()).expect("load");
    let reg = registry("throw");
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let (report, _) = replay(&dataset, &options(&server, v1::Method::Physics, 1))
        .await
        .expect("replay");
    // The first point of each trajectory names an unknown ball; the server answers it inline.
    assert!(report.point_errors >= 2, "{report:?}");
    let unknown = report
        .point_error_codes
        .get("ERROR_CODE_UNKNOWN_BALL_TYPE")
        .copied()
        .unwrap_or(0);
    assert!(unknown >= 2, "{:?}", report.point_error_codes);
    assert_eq!(report.responses, report.points_sent);
    assert_eq!(report.accuracy.iter().map(|r| r.n).sum::<usize>(), 0);
    server.stop().await.expect("stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn typed_client_streams_a_trajectory_and_reads_health_and_models() {
    let reg = registry("throw");
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let mut client = BalltrajClient::connect(&server.endpoint(), ConnectOptions::default())
        .await
        .expect("connect");
    let status = client.health("").await.expect("health");
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );
    let models = client.list_models().await.expect("models");
    assert_eq!(
        models
            .iter()
            .map(|m| m.ball_type.as_str())
            .collect::<Vec<_>>(),
        vec!["throw"]
    );
    let flight =
        &balltraj_client::simulate::simulate_flights(&SimulateOptions::clean("throw", 1, 1))
            .expect("sim")[0];
    let spec = balltraj_client::TrajectorySpec {
        court_id: "c1".into(),
        trajectory_id: "t1".into(),
        ball_type: "throw".into(),
        options: Some(v1::PredictionOptions {
            method: v1::Method::Physics as i32,
            ..Default::default()
        }),
        ..Default::default()
    };
    let responses = client
        .track_trajectory(&spec, &flight.points[..40])
        .await
        .expect("track");
    assert_eq!(responses.len(), 41);
    assert!(
        responses
            .iter()
            .take(40)
            .enumerate()
            .all(|(i, r)| r.seq == i as u64 && r.trajectory_id == "t1")
    );
    assert!(matches!(
        responses[40].result,
        Some(v1::track_response::Result::Closed(v1::Closed {
            points: 40
        }))
    ));
    server.stop().await.expect("stop");
}

/// METHOD_PARABOLA over the wire: every prediction after the warm-up says "parabola", carries
/// samples and a landing on a noise-free throw, and zero seed constants (they do not apply to it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn method_parabola_over_the_wire_is_reported_as_parabola() {
    let reg = registry("throw");
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let mut client = BalltrajClient::connect(&server.endpoint(), ConnectOptions::default())
        .await
        .expect("connect");
    let flight =
        &balltraj_client::simulate::simulate_flights(&SimulateOptions::clean("throw", 1, 2))
            .expect("sim")[0];
    let spec = balltraj_client::TrajectorySpec {
        court_id: "c1".into(),
        trajectory_id: "p1".into(),
        ball_type: "throw".into(),
        options: Some(v1::PredictionOptions {
            method: v1::Method::Parabola as i32,
            ..Default::default()
        }),
        ..Default::default()
    };
    let responses = client
        .track_trajectory(&spec, &flight.points[..40])
        .await
        .expect("track");
    let predictions: Vec<&v1::Prediction> = responses
        .iter()
        .filter_map(|r| match &r.result {
            Some(v1::track_response::Result::Prediction(p))
                if p.status == v1::PredictionStatus::Ok as i32 =>
            {
                Some(p)
            }
            _ => None,
        })
        .collect();
    assert_eq!(predictions.len(), 40 - 5, "all but the 5 warm-up points");
    for p in predictions {
        assert_eq!(p.method, "parabola");
        assert!(!p.samples.is_empty() && p.landing.is_some(), "{p:?}");
        let c = p.constants.as_ref().expect("constants");
        assert_eq!((c.c_x1, c.c_y1, c.c_z1, c.c_z3), (0.0, 0.0, 0.0, 0.0));
        assert!(
            c.fit_rms_m < 1e-3,
            "a clean throw is nearly a parabola: {}",
            c.fit_rms_m
        );
    }
    server.stop().await.expect("stop");
}
