//! The bounce served over gRPC: a surface of any tilt (request, court, model default), predictions
//! continued through the first bounce to the second landing, bounce off, bad surfaces answered inline,
//! the `replay --protocol bounce-crossing` measurement on simulated flights, and staged rebound
//! corrections served by the number of points.
use balltraj_client::bounce_crossing::{
    BounceCrossingOptions, SurfaceChoice, replay_bounce_crossing,
};
use balltraj_client::replay::ReplayOptions;
use balltraj_client::simulate::{SimulateOptions, simulate_dataset};
use balltraj_predictor::model::BounceParams;
use balltraj_predictor::physics::balls::{TABLE_TENNIS, ball_spec};
use balltraj_proto::v1;
use balltraj_tests::{
    BALL, TestServer, exchange, flight, point_error, point_request, prediction, replay_options,
    test_model, wire, write_model,
};

/// A registry with `BALL` (with the table-tennis catalogue bounce) and "plain" (no bounce model).
fn registry() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut bouncy = test_model(BALL, "1", [0.0, 0.0, 0.0]);
    bouncy.bounce = Some(BounceParams::from_spec(&TABLE_TENNIS));
    write_model(dir.path(), &bouncy);
    write_model(dir.path(), &test_model("plain", "1", [0.0, 0.0, 0.0]));
    dir
}

/// A table-tennis-like shot: 30 points at 200 Hz, from 0.4 m up, moving 4 m/s along +y.
fn shot() -> Vec<balltraj_predictor::Point> {
    flight(30, 0.005, 50.0, [0.1, -1.0, 0.4], [0.3, 4.0, 0.5])
}

fn requests(
    trajectory: &str,
    ball: &str,
    surface: Option<v1::Surface>,
    bounce: Option<bool>,
) -> Vec<v1::TrackRequest> {
    shot()
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let mut r = point_request("court", trajectory, i as u64, wire(p));
            r.ball_type = ball.to_owned();
            if i == 0 {
                r.surface = surface;
                r.options = Some(v1::PredictionOptions {
                    method: v1::Method::Physics as i32,
                    bounce,
                    ..Default::default()
                });
            }
            r
        })
        .collect()
}

fn height(s: &v1::Surface, p: &v1::Point) -> f64 {
    p.z - (s.z0 + s.slope_x * p.x + s.slope_y * p.y)
}

const TILTED: v1::Surface = v1::Surface {
    z0: 0.05,
    slope_x: 0.03,
    slope_y: -0.04,
};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tilted_surface_gets_a_landing_on_it_bounce_samples_and_a_second_landing() {
    let reg = registry();
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let responses = exchange(&server, requests("t", BALL, Some(TILTED), None)).await;
    let p = prediction(responses.last().expect("responses"));
    let landing = p.landing.as_ref().and_then(|l| l.point).expect("landing");
    assert!(height(&TILTED, &landing).abs() < 1e-6, "{landing:?}");
    assert_eq!(p.samples.last(), Some(&landing));
    assert!(p.samples.iter().all(|s| height(&TILTED, s) >= -1e-9));
    // Through the bounce: from the contact on the same 5 ms grid to the second landing on the plane.
    assert_eq!(p.bounce_samples.first(), Some(&landing));
    let second = p.second_landing.as_ref().expect("second landing");
    let sp = second.point.expect("second landing point");
    assert!(height(&TILTED, &sp).abs() < 1e-6, "{sp:?}");
    assert_eq!(p.bounce_samples.last(), Some(&sp));
    assert!(sp.t > landing.t + 0.05 && second.time_to_landing_s > 0.0);
    let last_t = shot().last().expect("points").t;
    assert!((second.time_to_landing_s - (sp.t - last_t)).abs() < 1e-9);
    let inner = &p.bounce_samples[1..p.bounce_samples.len() - 1];
    assert!(inner.len() > 10);
    assert!(inner.iter().all(|s| height(&TILTED, s) > 0.0));
    assert!(inner.iter().all(|s| {
        let k = (s.t - last_t) / 0.005;
        (k - k.round()).abs() < 1e-6
    }));
    assert!(p.bounce_samples.windows(2).all(|w| w[1].t > w[0].t));
    // The rebound goes on along +y, and up off the plane.
    let b = p.bounce.as_ref().expect("bounce contact");
    assert_eq!(b.point, Some(landing));
    assert_eq!(b.surface, Some(TILTED));
    assert_eq!(b.source, "physics_fit");
    let (vin, vout) = (b.velocity_in.expect("in"), b.velocity_out.expect("out"));
    assert!(
        vin.z < 0.0 && vout.z > 0.0 && vout.y > 2.0,
        "{vin:?} -> {vout:?}"
    );
    assert!(sp.y > landing.y + 0.3);

    // The one-shot Predict gives the same continuation for the same points and surface.
    let mut client = server.client().await;
    let one = client
        .predict(v1::PredictRequest {
            ball_type: BALL.into(),
            points: shot().iter().map(wire).collect(),
            surface: Some(TILTED),
            options: Some(v1::PredictionOptions {
                method: v1::Method::Physics as i32,
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .expect("predict");
    let one = one.prediction.expect("prediction");
    let one_second = one.second_landing.and_then(|l| l.point).expect("second");
    assert!((one_second.x - sp.x).abs() < 0.01 && (one_second.y - sp.y).abs() < 0.01);
    server.stop().await.expect("stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bounce_off_or_no_bounce_model_gives_no_continuation() {
    let reg = registry();
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    // Off: the landing is still on the tilted surface, nothing after it.
    let off = exchange(&server, requests("off", BALL, Some(TILTED), Some(false))).await;
    let p = prediction(off.last().expect("responses"));
    let landing = p.landing.as_ref().and_then(|l| l.point).expect("landing");
    assert!(height(&TILTED, &landing).abs() < 1e-6);
    assert!(p.bounce_samples.is_empty() && p.second_landing.is_none() && p.bounce.is_none());
    // A model without a bounce model, no surface: exactly as before (landing on z = landing_z).
    let plain = exchange(&server, requests("plain", "plain", None, None)).await;
    let p = prediction(plain.last().expect("responses"));
    let landing = p.landing.as_ref().and_then(|l| l.point).expect("landing");
    assert_eq!(landing.z, 0.0);
    assert!(p.bounce_samples.is_empty() && p.second_landing.is_none() && p.bounce.is_none());
    // Asking for the bounce of a model that has none is refused, naming the model.
    let refused = exchange(&server, requests("ask", "plain", None, Some(true))).await;
    let (code, message) = point_error(&refused[0]);
    assert_eq!(code, v1::ErrorCode::InvalidArgument);
    assert!(message.contains("plain/1 has no bounce model"), "{message}");
    server.stop().await.expect("stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_surfaces_are_answered_inline_and_the_stream_goes_on() {
    let reg = registry();
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let nan = v1::Surface {
        z0: f64::NAN,
        ..TILTED
    };
    let steep = v1::Surface {
        slope_x: 1.5,
        ..TILTED
    };
    let mut reqs = vec![];
    reqs.extend(requests("nan", BALL, Some(nan), None).into_iter().take(1));
    reqs.extend(
        requests("steep", BALL, Some(steep), None)
            .into_iter()
            .take(1),
    );
    reqs.extend(requests("good", BALL, Some(TILTED), None));
    let responses = exchange(&server, reqs).await;
    let (code, message) = point_error(&responses[0]);
    assert_eq!(code, v1::ErrorCode::NonFinite);
    assert_eq!(message, "surface.z0 is NaN, not a finite number");
    let (code, message) = point_error(&responses[1]);
    assert_eq!(code, v1::ErrorCode::InvalidArgument);
    assert!(message.contains("tilted more than 45 degrees"), "{message}");
    let good = prediction(responses.last().expect("responses"));
    assert!(good.second_landing.is_some());
    server.stop().await.expect("stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_courts_surface_applies_to_its_court_and_the_request_overrides_it() {
    let reg = registry();
    let courts = reg.path().join("courts.toml");
    std::fs::write(
        &courts,
        "[courts.court]\nz0 = 0.08\nslope_x = -0.02\nslope_y = 0.01\n",
    )
    .expect("write courts");
    let server = TestServer::start_with(reg.path(), |c| c.courts = Some(courts.clone())).await;
    let court = v1::Surface {
        z0: 0.08,
        slope_x: -0.02,
        slope_y: 0.01,
    };
    let from_court = exchange(&server, requests("c", BALL, None, None)).await;
    let p = prediction(from_court.last().expect("responses"));
    assert_eq!(p.bounce.as_ref().and_then(|b| b.surface), Some(court));
    let landing = p.landing.as_ref().and_then(|l| l.point).expect("landing");
    assert!(height(&court, &landing).abs() < 1e-6);
    let own = exchange(&server, requests("r", BALL, Some(TILTED), None)).await;
    let p = prediction(own.last().expect("responses"));
    assert_eq!(p.bounce.as_ref().and_then(|b| b.surface), Some(TILTED));
    // The request's own landing_z also beats the court: the level plane there, as before surfaces.
    let mut level = requests("lz", BALL, None, None);
    level[0].landing_z = Some(0.02);
    let level = exchange(&server, level).await;
    let p = prediction(level.last().expect("responses"));
    let flat = v1::Surface {
        z0: 0.02,
        ..Default::default()
    };
    assert_eq!(p.bounce.as_ref().and_then(|b| b.surface), Some(flat));
    assert_eq!(
        p.landing.as_ref().and_then(|l| l.point).map(|q| q.z),
        Some(0.02)
    );
    server.stop().await.expect("stop");

    // A bad courts file stops the server at start, naming the court.
    std::fs::write(&courts, "[courts.bad]\nz0 = 0.0\nslope_y = 3.0\n").expect("write");
    let mut config = balltraj_server::Config::with_registry(reg.path());
    config.courts = Some(courts.clone());
    let err = TestServer::start(config)
        .await
        .stop()
        .await
        .expect_err("refused");
    assert!(err.to_string().contains("court `bad`"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bounce_crossing_protocol_scores_simulated_rebounds() {
    // Simulated table-tennis shots (the repo's simulator: Garwin bounce on z = radius, drag and
    // Magnus from the catalogue), served by a model whose bounce is the catalogue's.
    let data = tempfile::tempdir().expect("tempdir");
    // Each recording goes on to its second contact (the second landing's truth).
    let sim = SimulateOptions {
        after_contact_s: Some(2.0),
        ..SimulateOptions::clean("table_tennis", 12, 7)
    };
    simulate_dataset(&sim, data.path()).expect("simulate");
    let reg = tempfile::tempdir().expect("tempdir");
    let spec = ball_spec("table_tennis").expect("catalogue");
    let mut model = test_model("table_tennis", "1", [0.0, 0.0, 0.0]);
    model.drag_k = spec.aero().drag_k;
    model.physics.spin_decay = spec.spin_decay;
    model.bounce = Some(BounceParams::from_spec(&spec));
    write_model(reg.path(), &model);
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let dataset =
        balltraj_client::recording::load_dataset(data.path(), Default::default()).expect("dataset");
    let opts = replay_options(&server, v1::Method::Physics, 1);
    let bc = BounceCrossingOptions {
        observe: 20,
        crossing_z: 0.1,
        surface: SurfaceChoice::Dataset,
    };
    let report = replay_bounce_crossing(&dataset, &opts, &bc)
        .await
        .expect("replay");
    let score = report.bounce_crossing.as_ref().expect("score");
    assert_eq!(score.truth, "recordings");
    assert_eq!(score.shots.len(), 12);
    assert_eq!(score.n + score.missing + score.no_truth, 12);
    assert!(score.n >= 8, "{score:?}");
    assert_eq!(report.points_sent, 12 * 20);
    assert_eq!(report.point_errors, 0);
    let median = score.median_m.expect("median");
    // From 100 ms of clean 200 Hz frames the fitted spin is close to the simulator's; the served
    // chain is the simulator's own physics, so the crossing is found within a few centimetres.
    assert!(median < 0.01, "{score:?}");
    assert!(score.p90_m.expect("p90") < 0.03, "{score:?}");
    assert!(score.p90_m.expect("p90") >= median);
    // Every physics crossing comes with the rebound's stated spread over the wire
    // (`BounceContact.uncertainty`), carried to the crossing by the client. The frames are clean
    // and the model assumes noise, so the truth is well inside; a dropped field or a spread
    // carried wrongly to the crossing would not be.
    assert_eq!(score.uncertainty_n, score.n, "{score:?}");
    assert!(score.within_90.expect("coverage") >= 0.9, "{score:?}");
    // The server's own intercept of the scored plane is the crossing the protocol scores from the
    // samples, with the same spread's coverage.
    let check = score.intercept.as_ref().expect("the intercept check");
    assert_eq!(check.n, score.n, "{check:?}");
    assert_eq!(
        (check.scored_without, check.unscored_with),
        (0, 0),
        "{check:?}"
    );
    assert!(check.max_offset_m < 1e-9, "{check:?}");
    assert_eq!(check.uncertainty_n, score.n, "{check:?}");
    assert!(check.within_90.expect("coverage") >= 0.9, "{check:?}");
    // And when: every scored crossing has its time error (the recording's own crossing time
    // minus the predicted one), a few milliseconds at most from the simulator's own physics, and
    // the intercept's stated time spread covers it.
    let times: Vec<f64> = score.shots.iter().filter_map(|s| s.time_error_s).collect();
    assert_eq!(times.len(), score.n, "{score:?}");
    let sizes: Vec<f64> = times.iter().map(|t| t.abs() * 1e3).collect();
    let time_median = score.time_median_ms.expect("a time median");
    let own = balltraj_client::accuracy::percentile(&sizes, 0.5).expect("a median");
    assert!(
        (own - time_median).abs() < 1e-9,
        "{sizes:?} vs {time_median}"
    );
    assert!(time_median < 3.0, "{score:?}");
    assert!(score.time_p90_ms.expect("p90") >= time_median);
    assert!(score.time_bias_ms.expect("bias").abs() <= score.time_p90_ms.expect("p90"));
    assert_eq!(check.time_n, score.n, "{check:?}");
    assert!(check.time_within_90.expect("coverage") >= 0.8, "{check:?}");
    assert!(
        score
            .shots
            .iter()
            .filter(|s| s.error_m.is_some())
            .all(|s| s.time_z.is_some_and(f64::is_finite)),
        "{score:?}"
    );
    assert!(
        score
            .shots
            .iter()
            .filter(|s| s.error_m.is_some())
            .all(|s| s.mahalanobis2.is_some_and(|d| d.is_finite() && d >= 0.0)),
        "{score:?}"
    );
    // The second landing is scored too, with its stated spread: the served flight after the
    // bounce is the simulator's own, so it lands where the recording does.
    let second = score
        .second_landing
        .as_ref()
        .expect("a second-landing score");
    assert!(second.n >= 8, "{second:?}");
    assert_eq!(second.uncertainty_n, second.n, "{second:?}");
    assert!(second.median_m.expect("median") < 0.03, "{second:?}");
    assert!(second.within_90.expect("coverage") >= 0.75, "{second:?}");
    // The seed's closed forms state none.
    let seed_fit = ReplayOptions {
        method: v1::Method::SeedFit,
        ..opts.clone()
    };
    let unstated = replay_bounce_crossing(&dataset, &seed_fit, &bc)
        .await
        .expect("replay");
    let unstated = unstated.bounce_crossing.expect("score");
    assert!(unstated.n > 0, "{unstated:?}");
    assert_eq!(unstated.uncertainty_n, 0, "{unstated:?}");
    assert_eq!((unstated.within_50, unstated.within_90), (None, None));

    // A surface sent with every trajectory replaces the level plane: a plane far below the flight
    // moves every crossing away (the error grows), proving the field is used.
    let low = BounceCrossingOptions {
        surface: SurfaceChoice::Plane(v1::Surface {
            z0: -0.3,
            slope_x: 0.0,
            slope_y: 0.0,
        }),
        ..bc.clone()
    };
    let moved = replay_bounce_crossing(&dataset, &opts, &low)
        .await
        .expect("replay");
    let moved = moved.bounce_crossing.expect("score");
    assert!(moved.median_m.is_none_or(|m| m > 2.0 * median), "{moved:?}");

    // Observing past the bounce: such a shot is not sent and not scored, but counted.
    let past = BounceCrossingOptions {
        observe: 100_000,
        ..bc.clone()
    };
    let past = replay_bounce_crossing(&dataset, &opts, &past)
        .await
        .expect("replay");
    let late = past.bounce_crossing.as_ref().expect("score");
    assert_eq!(late.n, 0, "{late:?}");
    assert_eq!(late.bounced_before, score.n + score.missing, "{late:?}");
    assert!(
        late.shots
            .iter()
            .filter(|s| s.reason.as_deref() == Some("bounced_before"))
            .count()
            == late.bounced_before
    );
    server.stop().await.expect("stop");
}

/// A correction whose output is its intercept alone: `side` m/s to the side of the velocity going
/// in (the one training row has no weight).
fn constant_correction(side: f64) -> balltraj_predictor::rebound_correction::ReboundCorrection {
    use balltraj_predictor::rebound_correction::{FEATURE_NAMES, FEATURES, ReboundCorrection};
    ReboundCorrection {
        crossing_z: 0.25,
        features: FEATURE_NAMES.iter().map(|s| s.to_string()).collect(),
        mean: [0.0; FEATURES],
        scale: [1.0; FEATURES],
        intercept: [side, 0.0],
        length: 1.0,
        linear: 0.0,
        max_norm: 5.0,
        rows: vec![[0.0; FEATURES]],
        alpha: vec![[0.0, 0.0]],
        observed_from_s: None,
        observed_below_s: None,
        points_from: None,
        points_below: None,
        residual_std: None,
        fit_scale: None,
        time_intercept: None,
        time_length: None,
        time_linear: None,
        time_max_s: None,
        time_alpha: None,
        time_spread_scale: None,
    }
}

/// Stages keyed by points, through the server: a trajectory of 20 points that spans dropped frames
/// (as long as 30 frames) is served by the stage below 25 points, the full 30 points by the one from
/// 25: each update's rebound moves by its own stage's correction.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn staged_rebound_corrections_serve_by_the_number_of_points() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut bare = test_model("bare", "1", [0.0, 0.0, 0.0]);
    bare.bounce = Some(BounceParams::from_spec(&TABLE_TENNIS));
    let mut staged = bare.clone();
    staged.ball_type = "staged".into();
    let mut early = constant_correction(1.0);
    early.points_below = Some(25);
    let mut late = constant_correction(-1.0);
    late.points_from = Some(25);
    staged.rebound_correction = vec![early, late];
    write_model(dir.path(), &bare);
    write_model(dir.path(), &staged);
    let server = TestServer::start_with(dir.path(), |_| {}).await;
    let full = shot();
    // 20 points over the same 145 ms: every other point of the middle 20 dropped.
    let gappy: Vec<_> = full
        .iter()
        .enumerate()
        .filter(|(i, _)| *i < 5 || *i >= 25 || i % 2 == 1)
        .map(|(_, p)| *p)
        .collect();
    assert_eq!(gappy.len(), 20);
    assert_eq!(gappy.last(), full.last());
    let vel_out = |responses: &[v1::TrackResponse]| {
        let p = prediction(responses.last().expect("responses"));
        let v = p
            .bounce
            .as_ref()
            .expect("bounce")
            .velocity_out
            .expect("out");
        [v.x, v.y, v.z]
    };
    let mut out = Vec::new();
    for (name, points) in [("gappy", &gappy), ("full", &full)] {
        let mut by_model = Vec::new();
        for ball in ["bare", "staged"] {
            let requests: Vec<v1::TrackRequest> = points
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    let mut r =
                        point_request("court", &format!("{name}-{ball}"), i as u64, wire(p));
                    r.ball_type = ball.to_owned();
                    if i == 0 {
                        r.options = Some(v1::PredictionOptions {
                            method: v1::Method::Physics as i32,
                            ..Default::default()
                        });
                    }
                    r
                })
                .collect();
            by_model.push(vel_out(&exchange(&server, requests).await));
        }
        let d: Vec<f64> = (0..3).map(|k| by_model[1][k] - by_model[0][k]).collect();
        out.push(d);
    }
    // Each moved by 1 m/s horizontally, and the two stages the opposite ways.
    for d in &out {
        assert!(
            (d[0].hypot(d[1]) - 1.0).abs() < 1e-6 && d[2].abs() < 1e-9,
            "{out:?}"
        );
    }
    let dot = out[0][0] * out[1][0] + out[0][1] * out[1][1];
    assert!(
        dot < -0.9,
        "the 20-point update took the 30-point stage: {out:?}"
    );
    server.stop().await.expect("stop");
}

/// A court of another kind than the model's own: simulated tennis shots bouncing on the
/// catalogue's clay (`simulate --surface-kind clay`), served by a model whose bounce is the
/// catalogue's hard court and which names the catalogue's kinds. Asking for clay
/// (`PredictionOptions.surface_kind`) puts the rise after the bounce where the recording rises;
/// the model's own court, or grass, misses it by more; a kind the model does not name is refused
/// at the first point.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_surface_kind_serves_the_bounce_on_that_kind_of_court() {
    let data = tempfile::tempdir().expect("tempdir");
    let sim = SimulateOptions::clean("tennis", 12, 11);
    balltraj_client::simulate::simulate_dataset_on(&sim, Some("clay"), data.path())
        .expect("simulate");
    let reg = tempfile::tempdir().expect("tempdir");
    let spec = ball_spec("tennis").expect("catalogue");
    let mut model = test_model("tennis", "1", [0.0, 0.0, 0.0]);
    model.drag_k = spec.aero().drag_k;
    model.physics.spin_decay = spec.spin_decay;
    model.physics.window = 200;
    model.bounce = Some(BounceParams::from_spec(&spec));
    for (name, kind) in balltraj_predictor::physics::balls::surface_kinds("tennis") {
        model.surfaces.insert((*name).to_owned(), *kind);
    }
    write_model(reg.path(), &model);
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let dataset =
        balltraj_client::recording::load_dataset(data.path(), Default::default()).expect("dataset");
    let opts = |kind: Option<&str>| ReplayOptions {
        surface_kind: kind.map(str::to_owned),
        ..replay_options(&server, v1::Method::Physics, 1)
    };
    let bc = BounceCrossingOptions {
        observe: 60,
        crossing_z: 0.25,
        surface: SurfaceChoice::Dataset,
    };
    let mut medians = Vec::new();
    for kind in [Some("clay"), None, Some("grass")] {
        let report = replay_bounce_crossing(&dataset, &opts(kind), &bc)
            .await
            .expect("replay");
        assert_eq!(report.point_errors, 0, "{kind:?}");
        let score = report.bounce_crossing.expect("score");
        assert!(score.n >= 8, "{kind:?}: {} crossings", score.n);
        medians.push(score.median_m.expect("median"));
    }
    let [clay, own, grass] = medians[..] else {
        unreachable!()
    };
    eprintln!(
        "rise after the bounce on clay, median: asked clay {clay:.4} m, own {own:.4}, grass {grass:.4}"
    );
    assert!(clay < 0.03, "{clay}");
    assert!(
        own > 2.0 * clay && grass > own,
        "clay {clay}, own {own}, grass {grass}"
    );
    // Refused at the first point: every point answered with an error.
    let refused = replay_bounce_crossing(&dataset, &opts(Some("ice")), &bc)
        .await
        .expect("replay");
    assert_eq!(refused.point_errors, refused.points_sent);
}
