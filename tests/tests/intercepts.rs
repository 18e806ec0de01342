//! Intercept planes over gRPC (`PredictionOptions.intercepts`, `Prediction.intercepts`): where the
//! predicted flight crosses a robot's strike plane before the bounce and a height on the rise after
//! it, checked against the recorded (simulated) flight and against the samples and spreads the same
//! response carries; planes the server must refuse, refused by name.
use balltraj_client::simulate::{SimulateOptions, simulate_flights};
use balltraj_predictor::Point;
use balltraj_predictor::bounce_predict::rising_crossing;
use balltraj_predictor::model::BounceParams;
use balltraj_predictor::physics::balls::ball_spec;
use balltraj_predictor::rebound::ReboundUncertainty;
use balltraj_proto::v1::{self, ErrorCode};
use balltraj_tests::{
    TestServer, exchange, point_error, point_request, prediction, test_model, wire, write_model,
};

/// A registry with "table_tennis" (the catalogue's drag, spin decay and bounce: the simulator's own
/// physics) and "plain" (no bounce model).
fn registry() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    let spec = ball_spec("table_tennis").expect("catalogue");
    let mut model = test_model("table_tennis", "1", [0.0, 0.0, 0.0]);
    model.drag_k = spec.aero().drag_k;
    model.physics.spin_decay = spec.spin_decay;
    model.bounce = Some(BounceParams::from_spec(&spec));
    write_model(dir.path(), &model);
    write_model(dir.path(), &test_model("plain", "1", [0.0, 0.0, 0.0]));
    dir
}

fn vector(x: f64, y: f64, z: f64) -> Option<v1::Vector3> {
    Some(v1::Vector3 { x, y, z })
}

fn plane(
    p: [f64; 3],
    n: [f64; 3],
    either_way: bool,
    phase: v1::InterceptPhase,
) -> v1::InterceptPlane {
    v1::InterceptPlane {
        point: vector(p[0], p[1], p[2]),
        normal: vector(n[0], n[1], n[2]),
        either_way,
        phase: phase as i32,
    }
}

/// The first crossing of the recorded polyline `points` through the plane (`p`, unit `n`) along
/// `n`, after `after_t`: linear between frames.
fn recorded_crossing(points: &[Point], p: [f64; 3], n: [f64; 3], after_t: f64) -> Option<Point> {
    let side = |q: &Point| n[0] * (q.x - p[0]) + n[1] * (q.y - p[1]) + n[2] * (q.z - p[2]);
    points.windows(2).find_map(|w| {
        let (a, b) = (&w[0], &w[1]);
        let (sa, sb) = (side(a), side(b));
        (b.t > after_t && sa < 0.0 && sb >= 0.0).then(|| {
            let f = sa / (sa - sb);
            Point::new(
                a.t + f * (b.t - a.t),
                a.x + f * (b.x - a.x),
                a.y + f * (b.y - a.y),
                a.z + f * (b.z - a.z),
            )
        })
    })
}

/// The Track requests of a table-tennis shot's `points` as trajectory `trajectory`: physics, the
/// simulator's table (the ball's centre touches it at z = `radius`), these planes.
fn shot_requests(
    trajectory: &str,
    points: &[Point],
    radius: f64,
    planes: &[v1::InterceptPlane],
) -> Vec<v1::TrackRequest> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let mut r = point_request("court", trajectory, i as u64, wire(p));
            r.ball_type = "table_tennis".to_owned();
            r.surface = Some(v1::Surface {
                z0: radius,
                ..Default::default()
            });
            r.options = Some(v1::PredictionOptions {
                method: v1::Method::Physics as i32,
                intercepts: planes.to_vec(),
                ..Default::default()
            });
            r
        })
        .collect()
}

/// The unary Predict of a table-tennis shot's `points`, as [`shot_requests`] streams them.
fn shot_predict_request(
    points: &[Point],
    radius: f64,
    planes: &[v1::InterceptPlane],
) -> v1::PredictRequest {
    v1::PredictRequest {
        ball_type: "table_tennis".to_owned(),
        points: points.iter().map(wire).collect(),
        surface: Some(v1::Surface {
            z0: radius,
            ..Default::default()
        }),
        options: Some(v1::PredictionOptions {
            method: v1::Method::Physics as i32,
            intercepts: planes.to_vec(),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn distance(a: &v1::Point, b: &Point) -> f64 {
    ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2)).sqrt()
}

/// Twelve clean simulated shots, 20 points each on one Track stream with four planes: a strike
/// plane across the flight before the bounce (through where the recorded ball is 60 % of the way to
/// its contact), the rise through 0.1 m after the bounce, the fall through 0.1 m wherever it comes
/// first, and a height never reached. The served chain is the simulator's own physics, so the
/// crossings must be where the recording crosses; the rise after the bounce must be exactly where
/// the response's own bounce samples rise through 0.1 m, with the spread the response's rebound
/// covariance gives there.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn intercepts_are_where_the_flight_crosses_the_planes() {
    let reg = registry();
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let sim = SimulateOptions {
        after_contact_s: Some(0.4),
        ..SimulateOptions::clean("table_tennis", 12, 11)
    };
    let flights = simulate_flights(&sim).expect("simulate");
    let radius = ball_spec("table_tennis").expect("catalogue").radius;
    let (mut strike_errors, mut rise_errors, mut checked) = (Vec::new(), Vec::new(), 0);
    for (k, f) in flights.iter().enumerate() {
        let pts = &f.points;
        // The recorded first contact: the lowest point before the ball rises again.
        let Some(contact) = pts.windows(2).position(|w| w[1].z > w[0].z && w[0].z < 0.1) else {
            continue;
        };
        if contact < 30 {
            continue;
        }
        let (a, b) = (pts[contact * 6 / 10], pts[contact * 6 / 10 + 1]);
        let (vx, vy) = (b.x - a.x, b.y - a.y);
        let h = vx.hypot(vy);
        let strike_n = [vx / h, vy / h, 0.0];
        let strike_p = [a.x, a.y, a.z];
        let planes = vec![
            plane(strike_p, strike_n, false, v1::InterceptPhase::BeforeBounce),
            plane(
                [0.0, 0.0, 0.1],
                [0.0, 0.0, 1.0],
                false,
                v1::InterceptPhase::AfterBounce,
            ),
            plane(
                [0.0, 0.0, 0.1],
                [0.0, 0.0, -2.0],
                false,
                v1::InterceptPhase::Any,
            ),
            plane(
                [0.0, 0.0, 5.0],
                [0.0, 0.0, 1.0],
                true,
                v1::InterceptPhase::Any,
            ),
        ];
        let requests = shot_requests(&format!("shot{k}"), &pts[..20], radius, &planes);
        let responses = exchange(&server, requests).await;
        // One entry per plane on every answer, none crossed while warming up.
        for r in &responses {
            let p = prediction(r);
            assert_eq!(p.intercepts.len(), 4, "{p:?}");
            if p.status == v1::PredictionStatus::WarmingUp as i32 {
                assert!(p.intercepts.iter().all(|i| i.point.is_none()), "{p:?}");
            }
        }
        let p = prediction(responses.last().expect("answers"));
        let last_t = pts[19].t;
        let [strike, rise, fall, never] = &p.intercepts[..] else {
            unreachable!()
        };
        assert!(never.point.is_none(), "{never:?}");

        // The strike plane, before the bounce.
        let hit = strike.point.as_ref().expect("the strike plane is crossed");
        assert!(!strike.after_bounce);
        let truth = recorded_crossing(pts, strike_p, strike_n, last_t).expect("recorded crossing");
        strike_errors.push(distance(hit, &truth));
        assert!((strike.time_to_intercept_s - (hit.t - last_t)).abs() < 1e-12);
        let v = strike.velocity.expect("velocity");
        assert!(v.x * strike_n[0] + v.y * strike_n[1] > 0.0, "{v:?}");
        let u = strike
            .uncertainty
            .as_ref()
            .expect("physics states the spread");
        assert_eq!(u.cov.len(), 6);
        assert!(
            u.time_std_s > 0.0 && u.cov[0] + u.cov[3] + u.cov[5] > 0.0,
            "{u:?}"
        );
        // The spread lies in the plane: nothing along its normal.
        let along = strike_n[0] * strike_n[0] * u.cov[0]
            + 2.0 * strike_n[0] * strike_n[1] * u.cov[1]
            + strike_n[1] * strike_n[1] * u.cov[3];
        assert!(
            along.abs() < 1e-9 * (u.cov[0] + u.cov[3] + u.cov[5]),
            "{u:?}"
        );

        // The fall through 0.1 m comes first, before the bounce, on the way down to the table.
        let down = fall.point.as_ref().expect("the fall through 0.1 m");
        assert!(!fall.after_bounce && fall.velocity.expect("velocity").z < 0.0);
        assert!(
            (down.z - 0.1).abs() < 1e-9 && down.t < p.landing.as_ref().unwrap().point.unwrap().t
        );

        // The rise after the bounce: the response's own bounce samples, exactly.
        let up = rise.point.as_ref().expect("the rise after the bounce");
        assert!(rise.after_bounce && rise.velocity.expect("velocity").z > 0.0);
        let samples: Vec<Point> = p
            .bounce_samples
            .iter()
            .map(|q| Point::new(q.t, q.x, q.y, q.z))
            .collect();
        let contact_point = p.bounce.as_ref().and_then(|b| b.point).expect("contact");
        let own = rising_crossing(&samples, 0.1, contact_point.t).expect("the samples rise");
        assert!(
            distance(up, &own) < 1e-9 && (up.t - own.t).abs() < 1e-12,
            "{up:?} {own:?}"
        );
        let truth = recorded_crossing(pts, [0.0, 0.0, 0.1], [0.0, 0.0, 1.0], pts[contact].t)
            .expect("the recording rises through 0.1 m");
        rise_errors.push(distance(up, &truth));
        // Its spread is the rebound covariance's at that crossing, as the replay client computes it
        // from the response (`level_crossing_spread`, with the chord's velocity where the intercept
        // takes the central differences' at the crossing: within 15 % low on the rise, where the
        // vertical speed changes fastest).
        let rebound = ReboundUncertainty {
            cov: p
                .bounce
                .as_ref()
                .and_then(|b| b.uncertainty.as_ref())
                .expect("the rebound's spread")
                .cov
                .clone()
                .try_into()
                .expect("21 values"),
            time_scale: 1.0,
        };
        let level = rebound
            .level_crossing_spread(&samples, contact_point.t, &own)
            .expect("the level crossing's spread");
        let u = rise.uncertainty.as_ref().expect("the rise's spread");
        for (ours, theirs) in [(u.cov[0], level[0]), (u.cov[3], level[2])] {
            assert!(
                (ours - theirs).abs() <= 0.15 * theirs.abs().max(1e-12),
                "{u:?} {level:?}"
            );
        }
        // With the intercept's own velocity it is that covariance exactly.
        let v = rise.velocity.expect("velocity");
        let exact = rebound
            .crossing_cov(
                up.t - contact_point.t,
                &nalgebra::Vector3::new(v.x, v.y, v.z),
                &nalgebra::Vector3::z(),
            )
            .expect("crossing covariance");
        for (k, (i, j)) in [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
            .into_iter()
            .enumerate()
        {
            assert!(
                (u.cov[k] - exact[(i, j)]).abs() <= 1e-12 * exact.norm(),
                "{u:?} {exact:?}"
            );
        }
        // A level plane's crossing has no spread in z.
        assert!(u.cov[5].abs() < 1e-12 * (u.cov[0] + u.cov[3]), "{u:?}");
        checked += 1;
    }
    assert!(checked >= 8, "{checked} shots checked");
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (strike, rise) = (median(&mut strike_errors), median(&mut rise_errors));
    eprintln!("median error: strike plane {strike:.5} m, rise after the bounce {rise:.5} m");
    // Clean frames and the simulator's own physics (this run: 0.01 mm before the bounce, 0.6 mm
    // after it, where the spin fitted from 100 ms of frames counts).
    assert!(strike < 0.001, "{strike_errors:?}");
    assert!(rise < 0.005, "{rise_errors:?}");
    server.stop().await.expect("clean stop");
}

/// Bad planes are refused at the trajectory's first point (Track) or fail the call (Predict), each
/// naming what is wrong; a later point that changes the planes is refused as a change of options.
#[tokio::test]
async fn bad_planes_are_refused_by_name() {
    let reg = registry();
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let p0 = wire(&Point::new(0.0, 0.0, 0.0, 0.5));
    let good = plane(
        [0.0, 0.0, 0.25],
        [0.0, 0.0, 1.0],
        false,
        v1::InterceptPhase::Any,
    );
    let first = |ball: &str, planes: Vec<v1::InterceptPlane>| {
        let mut r = point_request("c", "t", 0, p0);
        r.ball_type = ball.to_owned();
        r.options = Some(v1::PredictionOptions {
            intercepts: planes,
            ..Default::default()
        });
        r
    };
    let cases: Vec<(&str, Vec<v1::InterceptPlane>, ErrorCode, &str)> = vec![
        (
            "table_tennis",
            vec![good; 9],
            ErrorCode::InvalidArgument,
            "9 planes, more than 8",
        ),
        (
            "table_tennis",
            vec![v1::InterceptPlane {
                normal: vector(0.0, 0.0, 0.0),
                ..good
            }],
            ErrorCode::InvalidArgument,
            "no direction",
        ),
        (
            "table_tennis",
            vec![
                good,
                v1::InterceptPlane {
                    normal: None,
                    ..good
                },
            ],
            ErrorCode::InvalidArgument,
            "intercepts[1] has no normal",
        ),
        (
            "table_tennis",
            vec![v1::InterceptPlane {
                point: vector(f64::NAN, 0.0, 0.0),
                ..good
            }],
            ErrorCode::NonFinite,
            "options.intercepts.point",
        ),
        (
            "table_tennis",
            vec![v1::InterceptPlane { phase: 7, ..good }],
            ErrorCode::InvalidArgument,
            "unknown phase 7",
        ),
        (
            "plain",
            vec![v1::InterceptPlane {
                phase: v1::InterceptPhase::AfterBounce as i32,
                ..good
            }],
            ErrorCode::InvalidArgument,
            "the bounce is off",
        ),
    ];
    for (ball, planes, code, says) in &cases {
        let r = exchange(&server, vec![first(ball, planes.clone())]).await;
        let (got, message) = point_error(&r[0]);
        assert_eq!(got, *code, "{says}: {message}");
        assert!(message.contains(says), "{says}: {message}");
        // The same planes fail a Predict call with INVALID_ARGUMENT.
        let mut client = server.client().await;
        let err = client
            .predict(v1::PredictRequest {
                ball_type: (*ball).to_owned(),
                points: vec![p0],
                options: Some(v1::PredictionOptions {
                    intercepts: planes.clone(),
                    ..Default::default()
                }),
                ..Default::default()
            })
            .await
            .expect_err("refused");
        assert!(err.to_string().contains(says), "{says}: {err}");
    }
    // A later point may repeat the planes or leave the options out, not change them.
    let mut second = point_request("c", "t", 1, wire(&Point::new(0.005, 0.02, 0.0, 0.5)));
    second.ball_type.clear();
    second.options = Some(v1::PredictionOptions {
        intercepts: vec![plane(
            [0.0, 0.0, 0.3],
            [0.0, 0.0, 1.0],
            false,
            v1::InterceptPhase::Any,
        )],
        ..Default::default()
    });
    let r = exchange(&server, vec![first("table_tennis", vec![good]), second]).await;
    assert_eq!(prediction(&r[0]).intercepts.len(), 1);
    let (code, message) = point_error(&r[1]);
    assert_eq!(code, ErrorCode::InvalidArgument);
    assert!(message.contains("options differs"), "{message}");
    server.stop().await.expect("clean stop");
}

/// `balltraj replay --protocol intercept`: every point streamed, the trajectories bounce on the
/// data set's surface, and each plane is scored at the remaining times before the recorded ball
/// crosses it. On clean simulated table-tennis shots served with the simulator's own physics the
/// crossings are found within millimetres, every scored intercept states its spread, and no
/// remaining time is asked from a point after the recorded bounce.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_scores_intercepts_against_the_recorded_crossings() {
    use balltraj_client::bounce_crossing::SurfaceChoice;
    use balltraj_client::replay::{ReplayError, ReplayOptions, replay};
    use balltraj_client::simulate::simulate_dataset;

    let reg = registry();
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let data = tempfile::tempdir().expect("tempdir");
    let sim = SimulateOptions {
        after_contact_s: Some(0.4),
        ..SimulateOptions::clean("table_tennis", 10, 12)
    };
    simulate_dataset(&sim, data.path()).expect("simulate");
    let dataset =
        balltraj_client::recording::load_dataset(data.path(), Default::default()).expect("dataset");
    let rise = plane(
        [0.0, 0.0, 0.1],
        [0.0, 0.0, 1.0],
        false,
        v1::InterceptPhase::AfterBounce,
    );
    let never = plane(
        [0.0, 0.0, 5.0],
        [0.0, 0.0, 1.0],
        true,
        v1::InterceptPhase::Any,
    );
    let opts = ReplayOptions {
        remaining_ms: vec![300, 200, 100, 50, 10],
        intercepts: vec![rise, never],
        surface: Some(SurfaceChoice::Dataset),
        ..balltraj_tests::replay_options(&server, v1::Method::Physics, 2)
    };
    let (report, _) = replay(&dataset, &opts).await.expect("replay");
    assert_eq!(report.point_errors, 0, "{report:?}");
    let [rise, never] = &report.intercepts[..] else {
        panic!("two planes scored: {:?}", report.intercepts)
    };
    assert_eq!(rise.plane, "0,0,0.1,0,0,1,after");
    assert!(rise.crossed >= 8, "{rise:?}");
    assert_eq!(never.crossed, 0, "{never:?}");
    // Every recording is counted once at each remaining time: scored, missing (a prediction from
    // the first few points that does not cross yet, or one warming up again after the bounce), or
    // too short.
    for row in &rise.rows {
        assert_eq!(row.n + row.missing + row.too_short, rise.crossed, "{row:?}");
    }
    // 100 and 50 ms before the rise (about 60 ms after the contact) the ball has not bounced yet:
    // every shot scored, within millimetres, with its spread. 10 ms before it the ball has, and
    // that point is counted as asked after the bounce.
    for row in &rise.rows[2..4] {
        assert!(row.n == rise.crossed && row.after_bounce == 0, "{row:?}");
        assert!(row.median_m.expect("median") < 0.005, "{row:?}");
        assert_eq!(row.uncertainty_n, row.n, "{row:?}");
    }
    assert_eq!(
        rise.rows[4].after_bounce, rise.crossed,
        "{:?}",
        rise.rows[4]
    );
    // A bad plane is refused before anything is sent.
    let bad = ReplayOptions {
        intercepts: vec![v1::InterceptPlane {
            normal: None,
            ..opts.intercepts[0]
        }],
        ..opts.clone()
    };
    match replay(&dataset, &bad).await {
        Err(ReplayError::BadIntercept(e)) => assert!(e.contains("normal"), "{e}"),
        other => panic!("expected BadIntercept, got {other:?}"),
    }
    server.stop().await.expect("clean stop");
}

/// Streamed through its bounce, a trajectory's prediction is of the flight after the bounce once
/// the points show it (`segment_points`), fitted to those points alone: the rise after the bounce
/// (through the height the recorded ball reaches 15 ms after its seventh frame after the contact)
/// is then found within millimetres from those seven frames, as a crossing after the bounce,
/// and the plane asking for the flight before the bounce has none; while the flight after the
/// bounce warms up, the answer is the flight after it as the last prediction before the bounce
/// said. The unary Predict of the same points says the same.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn after_an_observed_bounce_the_flight_after_it_is_predicted_from_its_own_points() {
    let reg = registry();
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let sim = SimulateOptions {
        after_contact_s: Some(0.4),
        ..SimulateOptions::clean("table_tennis", 6, 13)
    };
    let radius = ball_spec("table_tennis").expect("catalogue").radius;
    let mut checked = 0;
    for (k, f) in simulate_flights(&sim).expect("simulate").iter().enumerate() {
        let pts = &f.points;
        let Some(contact) = pts.windows(2).position(|w| w[1].z > w[0].z && w[0].z < 0.1) else {
            continue;
        };
        // Seven frames after the contact (35 ms at 200 Hz) observed; the plane is the height the
        // ball rises through three frames later, while it still rises steeply.
        let end = contact + 8;
        let (Some(a), Some(b)) = (pts.get(end + 2), pts.get(end + 3)) else {
            continue;
        };
        if (b.z - a.z) / (b.t - a.t) < 1.0 {
            eprintln!("shot {k}: rises too slowly there");
            continue;
        }
        let height = 0.5 * (a.z + b.z);
        let planes = vec![
            plane(
                [0.0, 0.0, height],
                [0.0, 0.0, 1.0],
                false,
                v1::InterceptPhase::AfterBounce,
            ),
            plane(
                [0.0, 0.0, height],
                [0.0, 0.0, -1.0],
                false,
                v1::InterceptPhase::BeforeBounce,
            ),
        ];
        let truth = recorded_crossing(pts, [0.0, 0.0, height], [0.0, 0.0, 1.0], pts[contact].t)
            .expect("the recorded rise");
        let requests = shot_requests(&format!("through{k}"), &pts[..end], radius, &planes);
        let responses = exchange(&server, requests).await;
        // Before the contact: one flight (the point before the contact, near it, waits out of
        // the fit).
        let before = prediction(&responses[contact - 1]);
        assert_eq!(
            before.segment_points + before.points_waiting,
            before.points_used,
            "{before:?}"
        );
        let earlier = prediction(&responses[contact - 4]);
        assert_eq!(earlier.segment_points, earlier.points_used, "{earlier:?}");
        // While the flight after the bounce warms up, the flight after the bounce as the
        // prediction before it said: samples, its second landing, the rise after the bounce.
        let warming: Vec<&v1::Prediction> = responses
            .iter()
            .map(prediction)
            .filter(|p| (1..6).contains(&p.segment_points) && p.segment_points < p.points_used)
            .collect();
        assert!(
            !warming.is_empty(),
            "shot {k}: no update warming up after the bounce"
        );
        for w in &warming {
            assert_eq!(w.status, v1::PredictionStatus::Ok as i32, "{w:?}");
            assert!(!w.samples.is_empty() && w.landing.is_some(), "{w:?}");
            let rise = &w.intercepts[0];
            assert!(rise.point.is_some() && rise.after_bounce, "{rise:?}");
            // With the spread of the rebound the prediction before the bounce stated.
            let spread = rise.uncertainty.as_ref().expect("the rebound's spread");
            assert!(spread.time_std_s > 0.0 && spread.cov[0] > 0.0, "{spread:?}");
        }
        let p = prediction(responses.last().expect("answers"));
        assert_eq!(p.points_used as usize, end);
        assert!(
            p.segment_points >= 6 && (p.segment_points as usize) < end - contact + 1,
            "shot {k}: {} points since the bounce of {end}",
            p.segment_points
        );
        let rise = &p.intercepts[0];
        let hit = rise.point.as_ref().expect("the rise after the bounce");
        assert!(rise.after_bounce, "{rise:?}");
        let error = distance(hit, &truth);
        assert!(
            error < 0.005,
            "shot {k}: {error} m off: {rise:?} vs {truth:?}"
        );
        assert!(p.intercepts[1].point.is_none(), "{:?}", p.intercepts[1]);
        // The unary Predict of the same points: the same flight, the same crossing.
        let mut client = server.client().await;
        let one = client
            .predict(shot_predict_request(&pts[..end], radius, &planes))
            .await
            .expect("predict")
            .prediction
            .expect("prediction");
        assert_eq!(
            (one.points_used, one.segment_points),
            (p.points_used, p.segment_points)
        );
        let q = one.intercepts[0].point.expect("the rise");
        assert!(distance(&q, &truth) < 0.005, "{q:?}");
        checked += 1;
    }
    assert!(checked >= 3, "{checked} shots checked");
    server.stop().await.expect("clean stop");
}

/// Every update from a few frames before the contact to the flight after it answers where the ball
/// rises after the bounce, whichever way the frames fall about the contact: a frame at it, the
/// contact halfway between two frames (neither three frames show the bounce: the four do), just
/// after one, and the first frame after it lost (which then comes well above the flight before, and
/// is still no false detection). The points next to the contact, which may be on
/// either side of it, wait out of the fit (`segment_points` one or two less than the flight's) and
/// the answer is the prediction without them; a fit through them found no rise at all. Clean
/// simulated shots at 200 Hz, cut from a 2000 Hz simulation.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_update_through_the_contact_answers_the_rise_after_it() {
    let reg = registry();
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let sim = SimulateOptions {
        rate_hz: 2000.0,
        after_contact_s: Some(0.3),
        ..SimulateOptions::clean("table_tennis", 3, 29)
    };
    let radius = ball_spec("table_tennis").expect("catalogue").radius;
    let (mut checked, mut held, mut worst) = (0, 0, 0.0_f64);
    let mut client = server.client().await;
    for (k, f) in simulate_flights(&sim).expect("simulate").iter().enumerate() {
        let dense = &f.points;
        let Some(contact) = dense
            .windows(2)
            .position(|w| w[1].z > w[0].z && w[0].z < 0.1)
        else {
            continue;
        };
        // The height the ball rises through 60 ms after the contact.
        let Some(rise_at) = dense.get(contact + 120) else {
            continue;
        };
        let height = rise_at.z;
        let planes = vec![plane(
            [0.0, 0.0, height],
            [0.0, 0.0, 1.0],
            false,
            v1::InterceptPhase::AfterBounce,
        )];
        let truth = recorded_crossing(dense, [0.0, 0.0, height], [0.0, 0.0, 1.0], dense[contact].t)
            .expect("the recorded rise");
        // Frames every 10 dense points: at the contact (0), 1.5 ms and 2.5 ms (halfway) after a
        // frame, 3.5 ms after one; then the frame at 2.5 ms again with the first one after the
        // contact lost.
        for (phase, lose_first_after) in [(0, false), (3, false), (5, false), (7, false), (5, true)]
        {
            let frames: Vec<Point> = dense
                .iter()
                .enumerate()
                .filter(|(j, _)| (j + phase) % 10 == contact % 10)
                .filter(|(j, _)| !(lose_first_after && *j > contact && *j <= contact + 10))
                .map(|(_, p)| *p)
                .filter(|p| p.t < dense[contact].t + 0.045)
                .collect();
            let name = format!("contact{k}-{phase}-{lose_first_after}");
            let responses = exchange(&server, shot_requests(&name, &frames, radius, &planes)).await;
            for (p, r) in frames.iter().zip(&responses) {
                if p.t < dense[contact].t - 0.02 {
                    continue;
                }
                let answer = prediction(r);
                // The first frame up again after the contact is no false detection, even a frame
                // late.
                assert!(
                    !answer.point_rejected,
                    "{name}: the point at {:.1} ms from the contact rejected: {}",
                    1e3 * (p.t - dense[contact].t),
                    answer.rejection_reason
                );
                let rise = &answer.intercepts[0];
                let hit = rise.point.as_ref().unwrap_or_else(|| {
                    panic!(
                        "{name}: no rise answered at {:.4} s ({:.1} ms from the contact, {} of {} points fitted): {answer:?}",
                        p.t,
                        1e3 * (p.t - dense[contact].t),
                        answer.segment_points,
                        answer.points_used
                    )
                });
                assert!(rise.after_bounce, "{rise:?}");
                let error = distance(hit, &truth);
                worst = worst.max(error);
                assert!(
                    error < 0.01,
                    "{name}: the rise {error} m off at {:.1} ms from the contact",
                    1e3 * (p.t - dense[contact].t)
                );
                if answer.points_waiting > 0 {
                    assert!(answer.points_waiting <= 2, "{answer:?}");
                    held += 1;
                }
                // The unary Predict of the points so far says the same: the same points fitted
                // and waiting, the same rise (its fits start cold: within 1 mm).
                let upto = frames.iter().position(|q| q.t == p.t).expect("a frame") + 1;
                let one = client
                    .predict(shot_predict_request(&frames[..upto], radius, &planes))
                    .await
                    .expect("predict")
                    .prediction
                    .expect("prediction");
                assert_eq!(
                    (
                        one.points_used,
                        one.segment_points,
                        one.points_waiting,
                        one.point_rejected
                    ),
                    (
                        answer.points_used,
                        answer.segment_points,
                        answer.points_waiting,
                        answer.point_rejected
                    ),
                    "{name}: Predict and Track at {:.1} ms from the contact",
                    1e3 * (p.t - dense[contact].t)
                );
                let q = one.intercepts[0]
                    .point
                    .as_ref()
                    .expect("the rise, by Predict");
                let apart = distance(q, &Point::new(hit.t, hit.x, hit.y, hit.z));
                assert!(
                    apart < 0.001,
                    "{name}: Predict's rise {apart} m from Track's"
                );
            }
            checked += 1;
        }
    }
    eprintln!(
        "{checked} cuts checked, {held} answers with points waiting, the rise within {worst} m"
    );
    assert!(checked >= 10, "{checked} cuts checked");
    assert!(
        held >= checked,
        "{held} answers held points near the contact"
    );
    server.stop().await.expect("clean stop");
}

/// After a bounce the carried flight (the prediction before the bounce, continued through it)
/// answers until the fit of the points after the bounce states the position 0.3 s ahead no less
/// surely (`Prediction.carried_through_bounce`); from then on the fit answers, for the rest of the
/// flight. Noisy simulated shots (2 mm) on the test model, whose bounce is the simulator's own, so
/// that the carried flight is good: past the warm-up the carried flight answers at first and the fit
/// later, never the carried flight again; a carried answer has no samples after a next bounce and
/// lands at the carried second contact; the unary Predict of the same points says the same.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn after_a_bounce_the_carried_flight_answers_until_the_fit_knows_better() {
    let reg = registry();
    let server = TestServer::start_with(reg.path(), |_| {}).await;
    let sim = SimulateOptions {
        after_contact_s: Some(0.5),
        noise_mm: 2.0,
        ..SimulateOptions::clean("table_tennis", 6, 31)
    };
    let radius = ball_spec("table_tennis").expect("catalogue").radius;
    let mut client = server.client().await;
    let (mut carried_past_warm_up, mut handed_over) = (0, 0);
    for (k, f) in simulate_flights(&sim).expect("simulate").iter().enumerate() {
        let pts = &f.points;
        let responses = exchange(
            &server,
            shot_requests(&format!("carried{k}"), pts, radius, &[]),
        )
        .await;
        // The flight after the first bounce: its answers begin at one point (a second bounce
        // begins another flight, with a carried flight of its own).
        let start = |p: &v1::Prediction| p.points_used - p.segment_points - p.points_waiting;
        let first_start = responses
            .iter()
            .map(prediction)
            .map(start)
            .find(|s| *s > 0)
            .expect("a flight after the bounce");
        let after: Vec<v1::Prediction> = responses
            .iter()
            .map(|r| prediction(r).clone())
            .filter(|p| start(p) == first_start)
            .collect();
        // Past the warm-up (six points of the flight after the bounce).
        let fitted: Vec<&v1::Prediction> = after.iter().filter(|p| p.segment_points >= 6).collect();
        let first_fit = fitted.iter().position(|p| !p.carried_through_bounce);
        if let Some(i) = first_fit {
            handed_over += 1;
            assert!(
                fitted[i..].iter().all(|p| !p.carried_through_bounce),
                "shot {k}: the carried flight answered again after the fit"
            );
        }
        let carried: Vec<&&v1::Prediction> = fitted
            .iter()
            .take(first_fit.unwrap_or(fitted.len()))
            .collect();
        if !carried.is_empty() {
            carried_past_warm_up += 1;
        }
        for p in &carried {
            assert_eq!(p.status, v1::PredictionStatus::Ok as i32, "{p:?}");
            assert!(p.bounce_samples.is_empty() && p.bounce.is_none(), "{p:?}");
            assert!(!p.samples.is_empty(), "{p:?}");
        }
        // The unary Predict of the points of the first carried answer past the warm-up: carried too.
        if let Some(p) = carried.first() {
            let n = responses
                .iter()
                .position(|r| prediction(r).points_used == p.points_used)
                .expect("that answer")
                + 1;
            let one = client
                .predict(shot_predict_request(&pts[..n], radius, &[]))
                .await
                .expect("predict")
                .prediction
                .expect("prediction");
            assert!(one.carried_through_bounce, "shot {k}: {one:?}");
            // Its carried flight is a cold prediction of the points before the bounce, the
            // stream's the warm-started one it kept there: the same flight within a few
            // centimetres (up to 1.6 cm on these shots).
            let (a, b) = (&one.samples[0], &p.samples[0]);
            assert!((a.t - b.t).abs() < 1e-9, "shot {k}: {a:?} {b:?}");
            let d = ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2)).sqrt();
            assert!(d < 0.05, "shot {k}: {d} m apart");
        }
        // Before the bounce, never.
        assert!(
            responses
                .iter()
                .map(prediction)
                .filter(|p| p.segment_points == p.points_used)
                .all(|p| !p.carried_through_bounce),
            "shot {k}"
        );
    }
    assert!(
        carried_past_warm_up >= 3,
        "{carried_past_warm_up} shots carried past the warm-up"
    );
    assert!(
        handed_over >= 3,
        "{handed_over} shots handed over to the fit"
    );
    server.stop().await.expect("clean stop");
}
