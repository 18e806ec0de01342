//! The served bounce of the shipped table-tennis model (`models/table_tennis/1`: its tilted surface,
//! `[bounce]` and learned `[bounce.map]`) on a simulated table-tennis shot observed at 125 Hz:
//! - `bounce/finish/<method>`: `BounceSetup::finish` after an update of 20 points (the
//!   bounce-crossing protocol's `--observe 20`): the first landing put on the surface, the bounce and
//!   the post-bounce flight to the second contact;
//! - `bounce/intercepts/<method>/<planes>`: `Intercepts::update` after that update, for 2 and 4
//!   planes (a strike plane before the bounce, the rise through 0.25 m after it);
//! - `bounce/continue/<method>`: `continue_through_bounce` alone (the bounce and the flight after it);
//! - `bounce/predict/<method>/{lowered,plane}`: the update itself, run with `BounceSetup::run_options`
//!   (the landing lowered below the tilted plane) and, for comparison, with the landing at the
//!   plane's height under the latest point (what the lowering costs).
//!
//! Run: `cargo bench -p balltraj-predictor --bench bounce -- --warm-up-time 1 --measurement-time 3`.
use balltraj_predictor::bounce_predict::TablePlane;
use balltraj_predictor::intercept::{InterceptPlane, Intercepts, Phase};
use balltraj_predictor::model::SeedModel;
use balltraj_predictor::physics::balls::TABLE_TENNIS;
use balltraj_predictor::physics::{BallState, rk4_step};
use balltraj_predictor::rebound::{
    BounceSetup, Continuation, ContinuationInput, continue_through_bounce,
};
use balltraj_predictor::{Method, Point, PredictOptions, Prediction, WarmStart, predict};
use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;

/// The shipped table-tennis model, read from the repository's registry.
fn shipped_model() -> SeedModel {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/table_tennis/1");
    let toml = std::fs::read_to_string(format!("{dir}/model.toml")).expect("model.toml");
    let weights = std::fs::read(format!("{dir}/weights.safetensors")).expect("weights");
    SeedModel::from_parts(&toml, &weights).expect("shipped model")
}

/// A topspin shot across the table in the data set's frame (tt-aarinkhadpe: served from y = -1.4 m
/// towards +y at about 4.6 m/s), catalogue drag and Magnus, 125 Hz, 1 mm of deterministic jitter.
fn shot() -> Vec<Point> {
    let aero = TABLE_TENNIS.aero();
    let mut s = BallState {
        pos: Vector3::new(-0.16, -1.36, 0.395),
        vel: Vector3::new(0.4, 4.6, 1.1),
        spin: Vector3::new(-60.0, 5.0, 3.0),
    };
    let dt = 1.0 / 125.0;
    let mut pts = Vec::new();
    for i in 0..40 {
        let j = ((i * 7919) % 13) as f64 / 13.0 - 0.5;
        pts.push(Point::new(
            1383.7 + i as f64 * dt,
            s.pos.x + 1e-3 * j,
            s.pos.y - 1e-3 * j,
            s.pos.z + 1e-3 * j,
        ));
        for _ in 0..20 {
            s = rk4_step(&aero, &s, dt / 20.0);
        }
    }
    pts
}

fn bench(c: &mut Criterion) {
    let model = shipped_model();
    let bounce = model.bounce.expect("the shipped model has a [bounce]");
    let surface = bounce.surface.expect("and a surface").plane();
    assert!(bounce.map.is_some(), "and a bounce map");
    let setup = BounceSetup {
        surface: Some(surface),
        bounce: Some(bounce),
        gravity: model.frame_gravity(),
        own_surface: true,
    };
    let pts = shot();
    let n = 20;
    let mut group = c.benchmark_group("bounce");
    for (method, label) in [(Method::Physics, "physics"), (Method::Auto, "auto")] {
        let opts = PredictOptions {
            method,
            landing_z: model.default_landing_z,
            ..PredictOptions::default()
        };
        let capacity = (opts.horizon / opts.step) as usize + 3;
        // Stream the shot's first n points as a session does.
        let mut warm = WarmStart::default();
        let mut pred = Prediction {
            samples: Vec::with_capacity(capacity),
            ..Prediction::default()
        };
        let run = setup.run_options(&opts, &pts[..n]);
        for k in 1..=n {
            let _ = predict(
                &model,
                &pts[..k],
                &setup.run_options(&opts, &pts[..k]),
                &mut warm,
                &mut pred,
            );
        }
        predict(&model, &pts[..n], &run, &mut warm, &mut pred).expect("prediction");
        let mut cont = Continuation::with_capacity(capacity);
        let mut landed = pred.clone();
        setup.finish(&model, &opts, &pts[..n], &warm, &mut landed, &mut cont);
        assert!(
            cont.second_landing.is_some(),
            "{label}: the shot must bounce and land again: {cont:?}"
        );
        group.bench_function(format!("finish/{label}"), |b| {
            b.iter_batched_ref(
                || pred.clone(),
                |p| setup.finish(&model, &opts, &pts[..n], &warm, p, &mut cont),
                BatchSize::SmallInput,
            )
        });
        // The intercepts of that update: a strike plane across the flight before the bounce and
        // the rise through 0.25 m after it (the bounce-crossing protocol's plane), then four planes.
        let mid = landed.samples[landed.samples.len() / 2];
        let strike = InterceptPlane::new(
            Vector3::new(mid.x, mid.y, mid.z),
            Vector3::y(),
            false,
            Phase::BeforeBounce,
        )
        .expect("plane");
        let rise = InterceptPlane::new(
            Vector3::new(0.0, 0.0, 0.25),
            Vector3::z(),
            false,
            Phase::AfterBounce,
        )
        .expect("plane");
        let done = cont.clone();
        for planes in [vec![strike, rise], vec![strike, rise, strike, rise]] {
            let mut intercepts = Intercepts::new(planes);
            intercepts.update(&model, method, &pts[..n], &landed, &done, &warm);
            assert!(
                intercepts
                    .found
                    .iter()
                    .all(|i| i.is_some_and(|i| i.uncertainty.is_some())),
                "{label}: every plane crossed, with its spread: {intercepts:?}"
            );
            group.bench_function(
                format!("intercepts/{label}/{}", intercepts.planes.len()),
                |b| b.iter(|| intercepts.update(&model, method, &pts[..n], &landed, &done, &warm)),
            );
        }
        // The continuation alone, from the landed prediction and the same inputs `finish` builds.
        let last = pts[n - 1];
        let sample_vel = Vector3::new(0.0, 4.0, -2.0);
        let input = ContinuationInput {
            params: &bounce,
            plane: &surface,
            last_t: last.t,
            step: opts.step,
            horizon: opts.horizon,
            sample_vel,
            fitted: warm.physics_flight(),
            // The rebound's spread as `finish` states it (part of the served cost).
            fitted_cov: landed
                .landing
                .and_then(|l| warm.state_covariance(&model, opts.method, l.point.t)),
            fitted_spin_decay: model.physics.spin_decay,
            magnus_prior: model.physics.magnus_prior_mean,
            gravity: Vector3::from(setup.gravity),
            corrections: &[],
            observed: balltraj_predictor::rebound_correction::Observed::NONE,
        };
        group.bench_function(format!("continue/{label}"), |b| {
            b.iter(|| continue_through_bounce(&input, &landed, &mut cont))
        });
        // What a session adds per update after a bounce until the fit of the flight after it
        // answers (server `fit_knows_better`): the fit's state covariance 0.3 s ahead.
        group.bench_function(format!("state-covariance-ahead/{label}"), |b| {
            b.iter(|| warm.state_covariance(&model, opts.method, last.t + 0.3))
        });
        // The same with the model's learned rebound correction (what it adds per update).
        let corrected = ContinuationInput {
            corrections: &model.rebound_correction,
            ..input
        };
        group.bench_function(format!("continue/{label}/corrected"), |b| {
            b.iter(|| continue_through_bounce(&corrected, &landed, &mut cont))
        });
        // And without the corrections' crossing-time parts (what the time shift adds).
        let untimed: Vec<_> = model
            .rebound_correction
            .iter()
            .cloned()
            .map(|mut c| {
                c.time_intercept = None;
                c.time_length = None;
                c.time_linear = None;
                c.time_max_s = None;
                c.time_alpha = None;
                c
            })
            .collect();
        let untimed_input = ContinuationInput {
            corrections: &untimed,
            ..input
        };
        group.bench_function(format!("continue/{label}/corrected-untimed"), |b| {
            b.iter(|| continue_through_bounce(&untimed_input, &landed, &mut cont))
        });
        // The update with the lowered landing, and with the landing at the plane under the latest
        // point (no crossing search below it: what the lowering adds).
        let level = PredictOptions {
            landing_z: TablePlane::z_at(&surface, last.x, last.y),
            ..opts
        };
        for (kind, o) in [("lowered", run), ("plane", level)] {
            group.bench_function(format!("predict/{label}/{kind}"), |b| {
                b.iter_batched_ref(
                    || warm.clone(),
                    |w| predict(&model, &pts[..n], &o, w, &mut pred).expect("prediction"),
                    BatchSize::SmallInput,
                )
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
