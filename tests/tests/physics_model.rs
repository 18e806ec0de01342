//! Models of a ball from its physics alone (`balltraj-server physics-model`): no recordings, no seed
//! network. They land simulated flights of their ball, the registry loads them without a weights
//! file, ListModels says they have no MLP, seed is refused for them by name, and the server's
//! default method falls back to auto on them.
use balltraj_client::accuracy::{first_bounce, query_index, score_prediction};
use balltraj_client::simulate::{SimulateOptions, simulate_flights};
use balltraj_predictor::model::SeedModel;
use balltraj_predictor::physics::balls::ball_spec;
use balltraj_predictor::physics_model::{BallPhysics, physics_model};
use balltraj_predictor::{Method, PredictOptions, Prediction, WarmStart, predict};
use balltraj_proto::v1::{self, ErrorCode};
use balltraj_server::config::DefaultMethod;
use balltraj_tests::*;

/// The catalogue ball `like`'s physics-only model, registered as `ball_type`.
fn catalogue_model(like: &str, ball_type: &str) -> SeedModel {
    let spec = ball_spec(like).expect("a catalogue ball");
    let mut ball = BallPhysics::from_catalogue(&spec);
    ball.ball_type = ball_type.to_owned();
    physics_model(&ball).expect("the catalogue makes a valid model")
}

/// Horizontal landing errors 300 ms before the first bounce on fresh simulated flights of `ball`
/// (2 mm camera noise, 200 Hz), with `method` on `model`.
fn errors_300ms(model: &SeedModel, ball: &str, method: Method) -> Vec<f64> {
    let opts = SimulateOptions {
        noise_mm: 2.0,
        ..SimulateOptions::clean(ball, 8, 23)
    };
    let mut errors = Vec::new();
    for flight in &simulate_flights(&opts).expect("simulate") {
        let Some(truth) = first_bounce(&flight.points, ball_spec(ball).unwrap().radius) else {
            continue;
        };
        let Some(ask) = query_index(&flight.points, &truth, 0.3) else {
            continue;
        };
        let o = PredictOptions {
            method,
            landing_z: truth.p_l.z,
            ..Default::default()
        };
        let out = balltraj_tests::streamed(model, &flight.points[..=ask], &o);
        errors.push(
            score_prediction(&out, &truth)
                .horizontal
                .unwrap_or(f64::INFINITY),
        );
    }
    errors.sort_by(f64::total_cmp);
    errors
}

/// A ball nobody trained lands its flights: the catalogue's published constants alone, auto (which
/// is physics here), 300 ms before the bounce, with the 200-point window the trained simulated
/// balls carry (`--physics-window 200`). The bounds are about twice what this run measures (tennis
/// 12.6, pickleball 8.8, volleyball 6.9, badminton 2.3 mm; with the default 25-point window 93, 52,
/// 73 and 5.7 mm); the trained models' own bounds in `shipped_models.rs` are 30, 20, 30 and 10 mm on
/// the same flights.
#[test]
fn a_ball_from_its_physics_alone_lands_simulated_flights() {
    for (ball, bound) in [
        ("tennis", 0.025),
        ("pickleball", 0.018),
        ("volleyball", 0.015),
        ("badminton", 0.005),
    ] {
        let mut model = catalogue_model(ball, ball);
        model.physics.window = 200;
        let errors = errors_300ms(&model, ball, Method::Auto);
        assert!(errors.len() >= 6, "{ball}: {} flights scored", errors.len());
        let median = errors[errors.len() / 2];
        eprintln!("{ball}: median {median:.4} m over {}", errors.len());
        assert!(
            median < bound,
            "{ball}: median landing error 300 ms ahead {median} m ({errors:?})"
        );
        // Seed needs the network it does not have: refused, never guessed.
        let mut warm = WarmStart::default();
        let mut out = Prediction::default();
        let o = PredictOptions {
            method: Method::SeedMlp,
            ..Default::default()
        };
        let e = predict(&model, &typical_flight(30, 0), &o, &mut warm, &mut out).unwrap_err();
        assert!(e.to_string().contains("seed network"), "{e}");
    }
}

fn track_point(
    trajectory: &str,
    seq: u64,
    p: &balltraj_predictor::Point,
    method: Option<v1::Method>,
) -> v1::TrackRequest {
    let mut r = point_request("c", trajectory, seq, wire(p));
    r.ball_type = "padel".to_owned();
    if seq > 0 {
        r.ball_type.clear();
    } else {
        r.options = method.map(|m| v1::PredictionOptions {
            method: m as i32,
            ..Default::default()
        });
    }
    r
}

#[tokio::test]
async fn the_server_serves_a_model_without_a_network_and_refuses_seed_for_it() {
    let registry = tempfile::tempdir().expect("tempdir");
    let dir = write_model(registry.path(), &catalogue_model("tennis", "padel"));
    assert!(!dir.join("weights.safetensors").exists());
    let server = TestServer::start_with(registry.path(), |c| {
        c.default_method = DefaultMethod::Seed;
    })
    .await;
    let mut client = server.client().await;
    let models = client.list_models().await.expect("list");
    assert_eq!(models.len(), 1, "{models:?}");
    let m = &models[0];
    assert_eq!(m.ball_type, "padel");
    assert!(!m.has_mlp && m.has_bounce && m.layers.is_empty(), "{m:?}");
    assert!(m.trained_on.starts_with("not trained"), "{}", m.trained_on);

    // A tennis-like flight of 60 points at 200 Hz.
    let flight = flight(60, 0.005, 10.0, [0.0, -11.0, 1.0], [0.5, 22.0, 2.0]);
    // Seed, asked for by name: refused at the first point, by name.
    let r = exchange(
        &server,
        vec![track_point("s", 0, &flight[0], Some(v1::Method::SeedMlp))],
    )
    .await;
    let (code, message) = point_error(&r[0]);
    assert_eq!(code, ErrorCode::InvalidArgument);
    assert!(
        message.contains("seed network") && message.contains("padel/1"),
        "{message}"
    );
    // No method named, on a server whose default is seed: auto serves, and auto is physics here.
    let answers = |method: Option<v1::Method>, id: &'static str| {
        let requests: Vec<v1::TrackRequest> = flight
            .iter()
            .enumerate()
            .map(|(i, p)| track_point(id, i as u64, p, method))
            .collect();
        exchange(&server, requests)
    };
    let default = answers(None, "d").await;
    let physics = answers(Some(v1::Method::Physics), "p").await;
    let last = prediction(&default[59]);
    assert_eq!(last.method, "physics");
    assert_eq!(last.points_used, 60);
    let landing = last.landing.as_ref().expect("a landing");
    assert!(landing.time_to_landing_s > 0.0, "{landing:?}");
    assert!(
        !last.bounce_samples.is_empty(),
        "the catalogue's bounce serves"
    );
    assert_eq!(
        without_timing(last).samples,
        without_timing(prediction(&physics[59])).samples
    );
    assert_eq!(last.landing, prediction(&physics[59]).landing);
    // The unary Predict refuses seed the same way, and answers with auto when no method is named.
    let call = |method: Option<v1::Method>| v1::PredictRequest {
        ball_type: "padel".to_owned(),
        points: flight.iter().map(wire).collect(),
        options: method.map(|m| v1::PredictionOptions {
            method: m as i32,
            ..Default::default()
        }),
        ..Default::default()
    };
    match client.predict(call(Some(v1::Method::SeedMlp))).await {
        Err(balltraj_client::ClientError::Status(s)) => {
            assert_eq!(s.code(), tonic::Code::InvalidArgument, "{s:?}");
            assert!(s.message().contains("seed network"), "{s:?}");
        }
        other => panic!("expected seed to be refused, got {other:?}"),
    }
    let answer = client.predict(call(None)).await.expect("predict");
    let p = answer.prediction.expect("a prediction");
    assert_eq!(p.method, "physics");
    // One cold fit against the stream's warm-started one: the same landing to well under a millimetre.
    let (a, b) = (
        p.landing.and_then(|l| l.point).expect("a landing"),
        landing.point.expect("a landing point"),
    );
    assert!(
        (a.x - b.x).hypot(a.y - b.y) < 1e-3,
        "Predict {a:?}, stream {b:?}"
    );
    server.stop().await.expect("stop");
}

#[tokio::test]
async fn the_registry_names_a_weights_file_that_does_not_belong_and_one_that_is_missing() {
    let registry = tempfile::tempdir().expect("tempdir");
    write_model(registry.path(), &test_model(BALL, "1", [0.0, 0.0, 0.0]));
    // A physics-only model with a stray weights file: refused, naming the file.
    let stray = write_model(registry.path(), &catalogue_model("tennis", "padel"));
    std::fs::write(stray.join("weights.safetensors"), b"left over").expect("write");
    // A model with an MLP whose weights are gone: refused, naming the file.
    let gone = write_model(registry.path(), &test_model(BALL, "2", [0.0, 0.0, 0.0]));
    std::fs::remove_file(gone.join("weights.safetensors")).expect("remove");
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let mut client = server.client().await;
    let reloaded = client.reload().await.expect("reload");
    let mut refused = reloaded.refused.clone();
    refused.sort();
    assert_eq!(refused.len(), 2, "{refused:?}");
    let names_file = |dir: &std::path::Path, words: &str| {
        let file = dir.join("weights.safetensors").display().to_string();
        refused
            .iter()
            .any(|r| r.starts_with(&file) && r.contains(words))
    };
    assert!(names_file(&stray, "no [mlp] table"), "{refused:?}");
    assert!(names_file(&gone, "needs the network"), "{refused:?}");
    assert_eq!(reloaded.models.len(), 1, "{:?}", reloaded.models);
    server.stop().await.expect("stop");
}
