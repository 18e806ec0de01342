//! The served bounce adds no allocation to a warm streaming update (STYLE: one incoming point costs
//! no allocation). Its own test binary, as each allocation test has: the counting global allocator
//! counts only the measuring thread (`thread_alloc`), but one test per binary keeps it simple.
mod common;

use balltraj_predictor::model::SeedModel;
use balltraj_predictor::{Method, PredictOptions, Prediction, WarmStart, predict};
use common::*;
use thread_alloc::{ThreadCounting, count_allocations};

mod thread_alloc;

#[global_allocator]
static GLOBAL: ThreadCounting = ThreadCounting;

/// The served bounce (first landing on a tilted surface, continuation to the second landing) adds no
/// allocation either, once its buffer is sized for horizon / step + 3 samples (as a session sizes it).
#[test]
fn warm_streaming_updates_through_the_bounce_do_not_allocate() {
    use balltraj_predictor::bounce_predict::TablePlane;
    use balltraj_predictor::model::{BounceMap, BounceParams};
    use balltraj_predictor::physics::balls::TABLE_TENNIS;
    use balltraj_predictor::rebound::{BounceSetup, Continuation};
    let aero = TABLE_TENNIS.aero();
    let (pts, _) = simulated_flight(&aero, [0.0, -1.2, 0.4], [0.3, 4.0, 1.0], 125.0);
    let cf = ClosedForm::table_tennis(0.0, 0.2);
    let model = SeedModel::with_constant_targets("alloc", cf.ball(), [-3.0, 0.01, -4.0]);
    // The physical bounce, and a learned linear map (`[bounce.map]`) in its place.
    let mut rows = [[0.0; 7]; 6];
    (rows[0][0], rows[1][1], rows[2][2]) = (1.0, 0.8, -0.9);
    (rows[3][3], rows[4][4], rows[5][5]) = (1.0, 1.0, 1.0);
    let mapped = BounceParams {
        map: Some(BounceMap { rows }),
        ..BounceParams::from_spec(&TABLE_TENNIS)
    };
    for (bounce, method) in [BounceParams::from_spec(&TABLE_TENNIS), mapped]
        .into_iter()
        .flat_map(|b| [Method::SeedMlp, Method::Physics, Method::Auto].map(|m| (b, m)))
    {
        let setup = BounceSetup {
            surface: Some(TablePlane {
                a: 0.04,
                b: -0.04,
                c: -0.02,
            }),
            bounce: Some(bounce),
            // Tilted gravity (a level table seen by a tilted camera): the same no-allocation path.
            gravity: balltraj_predictor::rebound::gravity_of_frame(Some(&TablePlane {
                a: 0.04,
                b: -0.04,
                c: -0.02,
            })),
            own_surface: true,
        };
        let opts = PredictOptions {
            method,
            ..PredictOptions::default()
        };
        let capacity = (opts.horizon / opts.step) as usize + 3;
        let mut warm = WarmStart::default();
        let mut out = Prediction {
            samples: Vec::with_capacity(capacity),
            ..Prediction::default()
        };
        let mut cont = Continuation::with_capacity(capacity);
        let update =
            |n: usize, warm: &mut WarmStart, out: &mut Prediction, cont: &mut Continuation| {
                let run = setup.run_options(&opts, &pts[..n]);
                let r = predict(&model, &pts[..n], &run, warm, out);
                if r.is_ok() {
                    setup.finish(&model, &opts, &pts[..n], warm, out, cont);
                }
                r
            };
        for n in 1..=pts.len() {
            let _ = update(n, &mut warm, &mut out, &mut cont);
        }
        warm.reset();
        let (mut worst, mut continued) = ((0, 0), 0);
        for n in 1..=pts.len() {
            let (r, count) = count_allocations(|| update(n, &mut warm, &mut out, &mut cont));
            assert!(r.is_ok(), "{method:?} n={n}: {r:?}");
            continued += usize::from(cont.second_landing.is_some());
            if count > worst.1 {
                worst = (n, count);
            }
        }
        assert!(
            continued > 5,
            "{method:?}: only {continued} updates reached a second landing"
        );
        assert_eq!(cont.samples.capacity(), capacity);
        assert_eq!(
            worst.1,
            0,
            "{method:?} (map {}): {} allocations at n={}",
            bounce.map.is_some(),
            worst.1,
            worst.0
        );
    }
}
