//! A warm streaming update allocates nothing (STYLE: one incoming point costs no allocation): a counting
//! global allocator around every update of a second pass over a flight, after a first pass has grown
//! the reused buffers (scratch, samples) to their size.
mod common;

use balltraj_predictor::model::SeedModel;
use balltraj_predictor::physics::Aero;
use balltraj_predictor::{Method, PredictOptions, Prediction, WarmStart, predict};
use common::*;
use thread_alloc::{ThreadCounting, count_allocations};

mod thread_alloc;

#[global_allocator]
static GLOBAL: ThreadCounting = ThreadCounting;

#[test]
fn warm_streaming_updates_do_not_allocate() {
    let aero = Aero {
        drag_k: 0.02,
        magnus_k: 0.0,
        spin_decay: 0.0,
    };
    // 572 points: longer than the fit window, so the windowed path is covered too.
    let (pts, _) = simulated_flight(&aero, [0.0, 0.0, 2.0], [20.0, 1.0, 9.0], 300.0);
    let cf = ClosedForm::table_tennis(0.0, 0.2);
    let mut model = SeedModel::with_constant_targets("alloc", cf.ball(), [-3.0, 0.01, -4.0]);
    // auto with every method blended and its forecasts scored (the most state it uses).
    model.auto.sharpness = 2.0;
    model.auto.ewma_weight = 0.1;
    for method in [
        Method::SeedMlp,
        Method::SeedFit,
        Method::Physics,
        Method::Parabola,
        Method::Auto,
    ] {
        let opts = PredictOptions {
            method,
            ..PredictOptions::default()
        };
        let mut warm = WarmStart::default();
        let mut out = Prediction::default();
        for n in 1..=pts.len() {
            predict(&model, &pts[..n], &opts, &mut warm, &mut out).expect("first pass");
        }
        warm.reset();
        let mut worst = (0, 0);
        for n in 1..=pts.len() {
            let (r, count) =
                count_allocations(|| predict(&model, &pts[..n], &opts, &mut warm, &mut out));
            assert!(r.is_ok(), "{method:?} n={n}: {r:?}");
            if count > worst.1 {
                worst = (n, count);
            }
        }
        assert_eq!(
            worst.1, 0,
            "{method:?}: {} allocations at n={}",
            worst.1, worst.0
        );
    }
}
