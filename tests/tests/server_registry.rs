//! The model registry end to end: bad models are refused while the rest serve, an empty registry
//! is a start-up error, Reload swaps models for new trajectories only, ListModels, health, metrics.
use balltraj_proto::v1::{self, ErrorCode};
use balltraj_server::{Config, Listeners, RegistryError, ServeError};
use balltraj_tests::*;
use tonic_health::pb::health_check_response::ServingStatus;

async fn ask(
    tx: &balltraj_client::TrackSender,
    rx: &mut balltraj_client::TrackStream,
    req: v1::TrackRequest,
) -> v1::TrackResponse {
    tx.send(req).await.expect("send");
    rx.next().await.expect("stream open").expect("no status")
}

fn later(trajectory: &str, seq: u64, p: &balltraj_predictor::Point) -> v1::TrackRequest {
    let mut r = point_request("c", trajectory, seq, wire(p));
    r.ball_type.clear();
    r
}

#[tokio::test]
async fn broken_models_are_refused_while_the_others_serve() {
    let registry = registry_with_one_model();
    write_broken_model(registry.path(), BALL, "2");
    write_broken_model(registry.path(), "other_ball", "1");
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let mut client = server.client().await;

    let models = client.list_models().await.expect("list");
    assert_eq!(models.len(), 1, "{models:?}");
    let m = &models[0];
    assert_eq!(
        (m.ball_type.as_str(), m.version.as_str(), m.is_default),
        (BALL, "1", true)
    );
    assert_eq!(m.layers, [12, 16, 3]);
    assert_eq!((m.c_y2, m.c_z3), (-1.87, -12.0));
    assert!(m.path.ends_with("test_ball/1"), "{}", m.path);
    // A model without measured ellipses states the Gaussian's, and says so.
    let levels: Vec<(f64, bool, bool, bool)> = m
        .ellipse_levels
        .iter()
        .map(|e| {
            (
                e.level,
                e.measured,
                e.measured_after_bounce,
                e.measured_carried,
            )
        })
        .collect();
    assert_eq!(
        levels,
        [0.5, 0.75, 0.9, 0.95, 0.99].map(|q| (q, false, false, false))
    );
    for e in &m.ellipse_levels {
        let gaussian = -2.0 * (1.0 - e.level).ln();
        assert!((e.mahalanobis2 - gaussian).abs() < 1e-12, "{e:?}");
        assert!(
            (e.mahalanobis2_after_bounce - gaussian).abs() < 1e-12,
            "{e:?}"
        );
        assert!((e.mahalanobis2_carried - gaussian).abs() < 1e-12, "{e:?}");
        // The time's intervals too: a Gaussian's half widths, not measured.
        assert!(!e.time_measured && !e.time_measured_after_bounce, "{e:?}");
        assert!(e.time_half_width > 0.0 && e.time_half_width == e.time_half_width_after_bounce);
    }
    let widths: Vec<f64> = m.ellipse_levels.iter().map(|e| e.time_half_width).collect();
    assert_eq!(
        widths,
        balltraj_predictor::model::gaussian_time_half_widths().to_vec()
    );

    let (tx, mut rx) = client.track().await.expect("track");
    let r = ask(
        &tx,
        &mut rx,
        point_request("c", "t", 0, wire(&typical_flight(1, 0)[0])),
    )
    .await;
    assert_eq!(prediction(&r).model_version, "1");
    let mut other = point_request("c", "o", 1, wire(&typical_flight(1, 0)[0]));
    other.ball_type = "other_ball".to_owned();
    assert_eq!(
        point_error(&ask(&tx, &mut rx, other).await).0,
        ErrorCode::UnknownBallType
    );

    assert_eq!(
        client.health("").await.expect("health"),
        ServingStatus::Serving
    );
    assert_eq!(
        client
            .health("balltraj.v1.Predictor")
            .await
            .expect("health"),
        ServingStatus::Serving
    );
    server.stop().await.expect("clean stop");
}

#[tokio::test]
async fn a_registry_without_a_valid_model_is_a_start_up_error() {
    let registry = tempfile::tempdir().expect("tempdir");
    write_broken_model(registry.path(), BALL, "1");
    let grpc = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let outcome = balltraj_server::serve(
        Config::with_registry(registry.path()),
        Listeners {
            grpc,
            metrics: None,
        },
        std::future::pending(),
    )
    .await;
    match outcome {
        Err(ServeError::Registry(e @ RegistryError::NoValidModel { refused: 1, .. })) => {
            assert!(e.to_string().contains("holds no valid model"), "{e}");
        }
        other => panic!("expected NoValidModel, got {other:?}"),
    }

    let missing = registry.path().join("does-not-exist");
    let grpc = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let outcome = balltraj_server::serve(
        Config::with_registry(&missing),
        Listeners {
            grpc,
            metrics: None,
        },
        std::future::pending(),
    )
    .await;
    assert!(
        matches!(
            outcome,
            Err(ServeError::Registry(RegistryError::Unreadable { .. }))
        ),
        "{outcome:?}"
    );
}

#[tokio::test]
async fn reload_swaps_models_for_new_trajectories_only() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let mut client = server.client().await;
    let (tx, mut rx) = client.track().await.expect("track");
    let f = typical_flight(4, 0);
    assert_eq!(
        prediction(&ask(&tx, &mut rx, point_request("c", "old", 0, wire(&f[0]))).await)
            .model_version,
        "1"
    );

    // A new version appears; a reload makes it the default.
    write_model(registry.path(), &test_model(BALL, "2", [0.1, 0.0, 0.0]));
    let reloaded = client.reload().await.expect("reload");
    assert!(reloaded.refused.is_empty(), "{:?}", reloaded.refused);
    let defaults: Vec<_> = reloaded
        .models
        .iter()
        .map(|m| (m.version.as_str(), m.is_default))
        .collect();
    assert_eq!(defaults, [("1", false), ("2", true)]);

    // The running trajectory keeps its model; a new one gets the new model; a pin still works.
    assert_eq!(
        prediction(&ask(&tx, &mut rx, later("old", 1, &f[1])).await).model_version,
        "1"
    );
    assert_eq!(
        prediction(&ask(&tx, &mut rx, point_request("c", "new", 2, wire(&f[0]))).await)
            .model_version,
        "2"
    );
    let mut pinned = point_request("c", "pinned", 3, wire(&f[0]));
    pinned.model_version = "1".to_owned();
    assert_eq!(
        prediction(&ask(&tx, &mut rx, pinned).await).model_version,
        "1"
    );

    // A broken newer version is refused, naming the file; version 2 keeps serving.
    let broken = write_broken_model(registry.path(), BALL, "3");
    let reloaded = client.reload().await.expect("reload");
    assert_eq!(reloaded.refused.len(), 1, "{:?}", reloaded.refused);
    assert!(
        reloaded.refused[0].starts_with(&broken.join("model.toml").display().to_string()),
        "{:?}",
        reloaded.refused
    );
    assert_eq!(
        prediction(&ask(&tx, &mut rx, point_request("c", "newer", 4, wire(&f[0]))).await)
            .model_version,
        "2"
    );

    // Version 2 broken in place: its last good load keeps serving.
    std::fs::write(
        registry.path().join(BALL).join("2").join("model.toml"),
        "garbage = [",
    )
    .expect("overwrite");
    let reloaded = client.reload().await.expect("reload");
    assert_eq!(reloaded.refused.len(), 2, "{:?}", reloaded.refused);
    assert!(
        reloaded
            .models
            .iter()
            .any(|m| m.version == "2" && m.is_default)
    );
    assert_eq!(
        prediction(&ask(&tx, &mut rx, point_request("c", "newest", 5, wire(&f[0]))).await)
            .model_version,
        "2"
    );

    // A registry emptied of valid models fails the reload and keeps everything loaded.
    std::fs::remove_dir_all(registry.path().join(BALL)).expect("remove");
    write_broken_model(registry.path(), BALL, "9");
    match client.reload().await {
        Err(balltraj_client::ClientError::Status(s)) => {
            assert_eq!(s.code(), tonic::Code::FailedPrecondition, "{s:?}");
        }
        other => panic!("expected the reload to fail, got {other:?}"),
    }
    assert_eq!(client.list_models().await.expect("list").len(), 2);
    server.stop().await.expect("clean stop");
}

#[tokio::test]
async fn metrics_count_points_errors_sessions_and_latency() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let mut client = server.client().await;
    let (tx, mut rx) = client.track().await.expect("track");
    let f = typical_flight(3, 0);
    prediction(&ask(&tx, &mut rx, point_request("c", "t", 0, wire(&f[0]))).await);
    prediction(&ask(&tx, &mut rx, later("t", 1, &f[1])).await);
    assert_eq!(
        point_error(&ask(&tx, &mut rx, later("t", 2, &f[0])).await).0,
        ErrorCode::TimeNotIncreasing
    );
    let mut end = later("t", 3, &f[2]);
    end.end = true;
    prediction(&ask(&tx, &mut rx, end).await);
    prediction(&ask(&tx, &mut rx, point_request("c", "u", 4, wire(&f[0]))).await);

    let text = server.metrics_text().await;
    assert!(text.starts_with("HTTP/1.1 200 OK"), "{text}");
    for line in [
        "balltraj_points_total 5",
        "balltraj_point_errors_total{code=\"ERROR_CODE_TIME_NOT_INCREASING\"} 1",
        "balltraj_point_errors_total{code=\"ERROR_CODE_NON_FINITE\"} 0",
        "balltraj_active_sessions 1",
        "balltraj_active_streams 1",
        "balltraj_sessions_closed_total{reason=\"ended\"} 1",
        "balltraj_prediction_latency_seconds_count 4",
    ] {
        assert!(
            text.lines().any(|l| l == line),
            "missing `{line}` in\n{text}"
        );
    }
    drop(tx);
    assert!(rx.next().await.is_none());
    server.stop().await.expect("clean stop");
}

#[tokio::test]
async fn reflection_lists_the_predictor_service() {
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let channel = tonic::transport::Endpoint::from_shared(server.endpoint())
        .expect("endpoint")
        .connect()
        .await
        .expect("connect");
    let mut reflection = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut responses = reflection
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .expect("call")
        .into_inner();
    let response = responses
        .message()
        .await
        .expect("message")
        .expect("one response");
    let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
        panic!(
            "expected a service list, got {:?}",
            response.message_response
        );
    };
    let names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
    assert!(names.contains(&"balltraj.v1.Predictor"), "{names:?}");
    server.stop().await.expect("clean stop");
}

/// A model that measured its time intervals states them in ListModels, for the fits before and
/// after a bounce (the same table where it has no time scale of its own after the bounce).
#[tokio::test]
async fn list_models_states_a_models_measured_time_intervals() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut model = test_model(BALL, "1", [0.0, 0.0, 0.0]);
    let table = [0.66, 1.15, 1.64, 2.14, 3.69];
    model.physics.time_half_widths = Some(table);
    write_model(dir.path(), &model);
    let server = TestServer::start_with(dir.path(), |_| {}).await;
    let mut client = server.client().await;
    let models = client.list_models().await.expect("list");
    let levels = &models[0].ellipse_levels;
    assert_eq!(
        levels.iter().map(|e| e.time_half_width).collect::<Vec<_>>(),
        table.to_vec()
    );
    assert_eq!(
        levels
            .iter()
            .map(|e| e.time_half_width_after_bounce)
            .collect::<Vec<_>>(),
        table.to_vec()
    );
    assert!(
        levels
            .iter()
            .all(|e| e.time_measured && e.time_measured_after_bounce && !e.measured)
    );
    server.stop().await.expect("stop");
}
