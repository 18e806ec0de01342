//! A warm streaming update of the physics predictor allocates nothing: a counting global allocator
//! around every update of a second pass over a flight, after a first pass has grown `out.samples`.
//! (Its own test binary; the allocator counts only the measuring thread, `thread_alloc`.)
use balltraj_predictor::physics::balls::TABLE_TENNIS;
use balltraj_predictor::physics::fit::{PhysicsParams, PhysicsWarm, predict_physics_lm};
use balltraj_predictor::physics::{BallState, rk4_step};
use balltraj_predictor::{Point, PredictOptions, Prediction};
use nalgebra::Vector3;
use thread_alloc::{ThreadCounting, count_allocations};

mod thread_alloc;

#[global_allocator]
static GLOBAL: ThreadCounting = ThreadCounting;

#[test]
fn warm_physics_updates_do_not_allocate() {
    let aero = TABLE_TENNIS.aero();
    let mut s = BallState {
        pos: Vector3::new(0.0, 0.0, 1.0),
        vel: Vector3::new(5.0, 1.0, 5.0),
        spin: Vector3::new(20.0, 300.0, 40.0),
    };
    // 250 points at 300 Hz with 1 mm jitter: longer than the fit window, so the windowed path runs.
    let mut pts = Vec::new();
    for i in 0..250 {
        let j = ((i * 7919) % 13) as f64 / 13.0 - 0.5;
        pts.push(Point::new(
            i as f64 / 300.0,
            s.pos.x + 1e-3 * j,
            s.pos.y,
            s.pos.z - 1e-3 * j,
        ));
        for _ in 0..10 {
            s = rk4_step(&aero, &s, 1.0 / 3000.0);
        }
    }
    let params = PhysicsParams::with_drag(aero.drag_k);
    let opts = PredictOptions {
        landing_z: -1.0,
        ..PredictOptions::default()
    };
    let mut warm = PhysicsWarm::default();
    let mut out = Prediction::default();
    for n in 1..=pts.len() {
        predict_physics_lm(&params, &pts[..n], &opts, &mut warm, &mut out).expect("first pass");
    }
    warm.reset();
    let mut worst = (0, 0);
    for n in 1..=pts.len() {
        let (r, count) = count_allocations(|| {
            predict_physics_lm(&params, &pts[..n], &opts, &mut warm, &mut out)
        });
        assert!(r.is_ok(), "n={n}: {r:?}");
        if count > worst.1 {
            worst = (n, count);
        }
    }
    assert!(!out.samples.is_empty());
    assert_eq!(worst.1, 0, "{} allocations at n={}", worst.1, worst.0);
}
