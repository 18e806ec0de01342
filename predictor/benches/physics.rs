//! One physics-predictor update (`physics::fit::predict_physics_lm`: drag + Magnus, Levenberg-Marquardt
//! on the state and Magnus vector) at 20, 60, 150 and 300 observed points, cold (a fresh trajectory) and
//! streaming (warm-started from the previous update of the same trajectory). Target (issue 6): at most
//! 100 microseconds per streaming update at 60 points.
//! Run: `cargo bench -p balltraj-predictor --bench physics -- --warm-up-time 1 --measurement-time 3`.
use balltraj_predictor::physics::balls::TABLE_TENNIS;
use balltraj_predictor::physics::fit::{PhysicsParams, PhysicsWarm, predict_physics_lm};
use balltraj_predictor::physics::{BallState, rk4_step};
use balltraj_predictor::{Point, PredictOptions, Prediction};
use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;

/// A 1.4 s table-tennis lob with topspin at 220 Hz (catalogue drag and Magnus) with 1 mm of
/// deterministic jitter, on a camera clock.
fn flight() -> Vec<Point> {
    let aero = TABLE_TENNIS.aero();
    let mut s = BallState {
        pos: Vector3::new(0.0, 0.0, 1.0),
        vel: Vector3::new(5.0, 1.0, 6.0),
        spin: Vector3::new(20.0, 300.0, 40.0),
    };
    let mut pts = Vec::new();
    let dt = 1.0 / 220.0;
    for i in 0..300 {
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
    let aero = TABLE_TENNIS.aero();
    // Every observed point fitted (up to 150): n is the fitted count. With the default window (25)
    // an update costs what n = 25 costs, however long the stream.
    let params = PhysicsParams {
        spin_decay: aero.spin_decay,
        window: 150,
        ..PhysicsParams::with_drag(aero.drag_k)
    };
    let opts = PredictOptions {
        landing_z: -1.0,
        ..PredictOptions::default()
    };
    let mut group = c.benchmark_group("physics");
    for n in [20usize, 60, 150, 300] {
        let mut out = Prediction::default();
        group.bench_function(format!("cold/{n}"), |b| {
            b.iter(|| {
                let mut warm = PhysicsWarm::default();
                predict_physics_lm(&params, &pts[..n], &opts, &mut warm, &mut out).expect("cold")
            })
        });
        // The warm start after updates 1..n-1 of the same trajectory.
        let mut warm = PhysicsWarm::default();
        for k in 1..n {
            predict_physics_lm(&params, &pts[..k], &opts, &mut warm, &mut out).expect("stream");
        }
        let mut probe = warm;
        predict_physics_lm(&params, &pts[..n], &opts, &mut probe, &mut out).expect("probe");
        eprintln!(
            "n = {n}: streaming update takes {} model evaluations, {} samples",
            probe.evaluations(),
            out.samples.len()
        );
        group.bench_function(format!("streaming/{n}"), |b| {
            b.iter_batched_ref(
                || warm,
                |w| predict_physics_lm(&params, &pts[..n], &opts, w, &mut out).expect("streaming"),
                BatchSize::SmallInput,
            )
        });
        // The fit alone: a 10 ms horizon leaves two samples to integrate.
        let short = PredictOptions {
            horizon: 0.01,
            ..opts
        };
        group.bench_function(format!("streaming-fit-only/{n}"), |b| {
            b.iter_batched_ref(
                || warm,
                |w| predict_physics_lm(&params, &pts[..n], &short, w, &mut out).expect("fit"),
                BatchSize::SmallInput,
            )
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
