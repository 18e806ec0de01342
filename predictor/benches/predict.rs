//! One prediction update at 20, 60 and 200 observed points: cold (a fresh trajectory) and streaming
//! (warm-started from the previous update of the same trajectory, as a session uses it).
//! Run: `cargo bench -p balltraj-predictor --bench predict -- --warm-up-time 1 --measurement-time 3`.
use balltraj_predictor::model::{BallConstants, Mlp, Normalisation, SeedModel};
use balltraj_predictor::physics::{Aero, BallState, rk4_step};
use balltraj_predictor::seed::{fit_flight, mlp_targets};
use balltraj_predictor::{Method, Point, PredictOptions, Prediction, WarmStart, predict};
use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;

/// A 1.1 s flight at 220 Hz (gravity + drag k = 0.1 /m) with 1 mm of deterministic jitter.
fn flight() -> Vec<Point> {
    let aero = Aero {
        drag_k: 0.1,
        magnus_k: 0.0,
        spin_decay: 0.0,
    };
    let mut s = BallState {
        pos: Vector3::new(0.0, 0.0, 1.0),
        vel: Vector3::new(8.0, 1.0, 5.0),
        spin: Vector3::zeros(),
    };
    let mut pts = Vec::new();
    let dt = 1.0 / 220.0;
    for i in 0..240 {
        let j = ((i * 7919) % 13) as f64 / 13.0 - 0.5;
        pts.push(Point::new(
            1.7e9 + i as f64 * dt,
            s.pos.x + 1e-3 * j,
            s.pos.y - 1e-3 * j,
            s.pos.z + 1e-3 * j,
        ));
        for _ in 0..10 {
            s = rk4_step(&aero, &s, dt / 10.0);
        }
    }
    pts
}

fn bench(c: &mut Criterion) {
    let pts = flight();
    let ball = BallConstants {
        c_y2: -0.5,
        c_z3: -30.0,
    };
    // A 12-64-64-3 MLP (the shipped shape) whose output is a plausible constant.
    let targets = mlp_targets(&fit_flight(&pts[..100], 99, &ball).expect("fit"));
    let mut model = SeedModel::for_tests(
        "bench",
        ball,
        Normalisation::identity(3),
        Mlp::constant_output(&[64, 64], targets),
    );
    // auto at its costliest: every method runs and is blended, and the flight's forecasts are scored
    // (a shipped model's pick-the-best prior runs only the methods it picks).
    model.auto.sharpness = 2.0;
    model.auto.ewma_weight = 0.1;
    // auto as the shipped table-tennis model configures it: the best method alone per look-ahead
    // (x, y: parabola up to 100 ms, physics to 300 ms, seed at 400 ms; z: physics), prior alone.
    let mut picked = model.clone();
    picked.auto.sharpness = 1000.0;
    picked.auto.ewma_weight = 0.0;
    picked.auto.prior_horizontal_m = [
        [0.03, 0.03, 0.03, 0.03, 0.01],
        [0.03; 5],
        [0.02, 0.02, 0.01, 0.01, 0.02],
        [0.01, 0.01, 0.03, 0.03, 0.03],
    ];
    picked.auto.prior_vertical_m = [[0.03; 5], [0.03; 5], [0.01; 5], [0.03; 5]];
    let mut group = c.benchmark_group("predict");
    for (method, label, model) in [
        (Method::SeedMlp, "seed-mlp", &model),
        (Method::SeedFit, "seed-fit", &model),
        (Method::Physics, "physics", &model),
        (Method::Parabola, "parabola", &model),
        (Method::Auto, "auto", &model),
        (Method::Auto, "auto-picked", &picked),
    ] {
        let opts = PredictOptions {
            method,
            ..PredictOptions::default()
        };
        for n in [20usize, 60, 64, 200] {
            let mut out = Prediction::default();
            group.bench_function(format!("{label}/cold/{n}"), |b| {
                b.iter(|| {
                    let mut warm = WarmStart::default();
                    predict(model, &pts[..n], &opts, &mut warm, &mut out).expect("cold")
                })
            });
            // The warm start after updates 1..n-1 of the same trajectory.
            let mut warm = WarmStart::default();
            for k in 1..n {
                predict(model, &pts[..k], &opts, &mut warm, &mut out).expect("stream");
            }
            group.bench_function(format!("{label}/streaming/{n}"), |b| {
                b.iter_batched_ref(
                    || warm.clone(),
                    |w| predict(model, &pts[..n], &opts, w, &mut out).expect("streaming"),
                    BatchSize::SmallInput,
                )
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
