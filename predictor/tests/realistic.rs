//! Simulated table-tennis flights (gravity + quadratic drag, RK4): every method lands near the truth.
mod common;

use balltraj_predictor::model::{BallConstants, SeedModel};
use balltraj_predictor::physics::Aero;
use balltraj_predictor::seed::{calibrate_ball_constants, fit_flight, mlp_targets};
use balltraj_predictor::{
    Method, Point, PredictOptions, Prediction, PredictionStatus, WarmStart, predict,
};
use common::*;

const AERO: Aero = Aero {
    drag_k: 0.1,
    magnus_k: 0.0,
    spin_decay: 0.0,
};

fn flight() -> (Vec<Point>, [f64; 3]) {
    simulated_flight(&AERO, [0.2, -0.3, 0.9], [7.5, 1.5, 2.0], 220.0)
}

/// Horizontal landing error with `remaining` seconds of flight left.
fn landing_error(model: &SeedModel, method: Method, remaining: f64) -> (f64, Prediction) {
    let (pts, land) = flight();
    let n = pts.iter().filter(|p| p.t <= land[0] - remaining).count();
    let mut out = Prediction::default();
    let opts = PredictOptions {
        method,
        landing_z: 0.0,
        step: 0.005,
        horizon: 2.0,
        ..PredictOptions::default()
    };
    predict(model, &pts[..n], &opts, &mut WarmStart::default(), &mut out).expect("prediction");
    let l = out.landing.expect("a landing");
    ((l.point.x - land[1]).hypot(l.point.y - land[2]), out)
}

/// c_y2 and c_z3 calibrated (pooled) on six other flights of the same ball.
fn ball() -> BallConstants {
    let flights: Vec<Vec<Point>> = (0..6)
        .map(|i| {
            let i = i as f64;
            simulated_flight(
                &AERO,
                [0.0, 0.0, 0.8],
                [6.0 + 0.5 * i, 0.5 * i - 1.0, 1.0 + 0.4 * i],
                220.0,
            )
            .0
        })
        .collect();
    let refs: Vec<&[Point]> = flights.iter().map(|f| f.as_slice()).collect();
    let c = calibrate_ball_constants(&refs, (-10.0, -0.05), (-60.0, -1.0)).expect("calibration");
    assert!(
        (-60.0..-5.0).contains(&c.c_z3),
        "calibrated c_z3 {}",
        c.c_z3
    );
    c
}

#[test]
fn physics_with_the_true_drag_lands_within_a_centimetre() {
    let mut model = SeedModel::with_constant_targets("tt", ball(), [0.0; 3]);
    model.drag_k = AERO.drag_k;
    let (err, out) = landing_error(&model, Method::Physics, 0.3);
    assert_eq!(out.status, PredictionStatus::Ok);
    assert!(err < 0.01, "physics landing error {err} m");
}

#[test]
fn seed_fit_and_seed_mlp_land_within_three_centimetres_with_calibrated_constants() {
    let (pts, land) = flight();
    let remaining = 0.2;
    let n = pts.iter().filter(|p| p.t <= land[0] - remaining).count();
    // An oracle MLP: the targets of the whole-flight fit at the latest point used.
    let fitted = fit_flight(&pts, n - 1, &ball()).expect("whole-flight fit");
    let model = SeedModel::with_constant_targets("tt", ball(), mlp_targets(&fitted));
    let (err_fit, _) = landing_error(&model, Method::SeedFit, remaining);
    let (err_mlp, out) = landing_error(&model, Method::SeedMlp, remaining);
    eprintln!(
        "landing error, {remaining} s left: seed-fit {err_fit:.4} m, seed-mlp {err_mlp:.4} m, {:?}",
        out.constants
    );
    assert!(err_fit < 0.03, "seed-fit landing error {err_fit} m");
    assert!(err_mlp < 0.03, "seed-mlp landing error {err_mlp} m");
    let l = out.landing.expect("landing");
    assert!(
        (l.time_to_landing - remaining).abs() < 0.01,
        "time to landing {}",
        l.time_to_landing
    );
    assert_eq!(out.samples.last().map(|p| p.z), Some(0.0));
}

#[test]
fn streaming_warm_start_matches_cold_predictions() {
    let (pts, _) = flight();
    let model = SeedModel::with_constant_targets("tt", ball(), {
        let f = fit_flight(&pts, 60, &ball()).expect("fit");
        mlp_targets(&f)
    });
    for method in [Method::SeedMlp, Method::SeedFit, Method::Physics] {
        let opts = PredictOptions {
            method,
            ..PredictOptions::default()
        };
        let mut warm = WarmStart::default();
        let mut streamed = Prediction::default();
        for n in 1..=pts.len() {
            predict(&model, &pts[..n], &opts, &mut warm, &mut streamed).expect("streamed");
            let mut cold = Prediction::default();
            predict(
                &model,
                &pts[..n],
                &opts,
                &mut WarmStart::default(),
                &mut cold,
            )
            .expect("cold");
            assert_eq!(streamed.status, cold.status, "{method:?} n={n}");
            // The sample list ends at the landing: when the landing falls within rounding of a step
            // boundary one list may hold one sample more. The landings themselves must agree.
            assert!(
                streamed.samples.len().abs_diff(cold.samples.len()) <= 1,
                "{method:?} n={n}: {} vs {} samples",
                streamed.samples.len(),
                cold.samples.len()
            );
            assert_eq!(
                streamed.landing.is_some(),
                cold.landing.is_some(),
                "{method:?} n={n}"
            );
            // Seed-mlp's error correction stops once the check error is within the fit's own noise
            // (seed::correction_tol): warm and cold starts may stop at different iterates, both within
            // tolerance, which the 0.5 to 1 s extrapolation amplifies to about a millimetre.
            let tol = if method == Method::SeedMlp {
                2e-3
            } else {
                1e-3
            };
            if let (Some(a), Some(b)) = (streamed.landing, cold.landing) {
                let d = (a.point.x - b.point.x)
                    .abs()
                    .max((a.point.y - b.point.y).abs());
                assert!(d < tol, "{method:?} n={n}: landings differ by {d} m");
                assert!(
                    (a.time_to_landing - b.time_to_landing).abs() < 1e-3,
                    "{method:?} n={n}"
                );
            }
            let d = streamed
                .samples
                .iter()
                .zip(&cold.samples)
                .map(|(a, b)| {
                    (a.x - b.x)
                        .abs()
                        .max((a.y - b.y).abs())
                        .max((a.z - b.z).abs())
                })
                .fold(0.0, f64::max);
            assert!(d < tol, "{method:?} n={n}: warm and cold differ by {d} m");
        }
    }
}

/// A 2 s throw at 300 Hz (572 points): the fits use the latest `FIT_WINDOW` points, which bounds the
/// cost of an update and lands closer than fitting all points (6.8 cm for seed-fit, 0.2 s left).
#[test]
fn a_long_throw_is_fitted_on_its_latest_points() {
    let aero = Aero {
        drag_k: 0.02,
        magnus_k: 0.0,
        spin_decay: 0.0,
    };
    let (pts, land) = simulated_flight(&aero, [0.0, 0.0, 2.0], [20.0, 1.0, 9.0], 300.0);
    assert_eq!(pts.len(), 572);
    let others: Vec<Vec<Point>> = (0..4)
        .map(|i| {
            let i = i as f64;
            simulated_flight(
                &aero,
                [0.0, 0.0, 2.0],
                [18.0 + i, 0.5 * i, 8.0 + 0.5 * i],
                300.0,
            )
            .0
        })
        .collect();
    let refs: Vec<&[Point]> = others.iter().map(|f| f.as_slice()).collect();
    let ball = calibrate_ball_constants(&refs, (-10.0, -0.05), (-60.0, -1.0)).expect("calibration");
    let n = pts.iter().filter(|p| p.t <= land[0] - 0.2).count();
    let fitted = fit_flight(&pts, n - 1, &ball).expect("whole-flight fit");
    let model = SeedModel::with_constant_targets("throw", ball, mlp_targets(&fitted));
    for (method, bound) in [(Method::SeedFit, 0.03), (Method::SeedMlp, 0.03)] {
        let mut out = Prediction::default();
        let opts = PredictOptions {
            method,
            landing_z: 0.0,
            step: 0.005,
            horizon: 3.0,
            ..PredictOptions::default()
        };
        predict(
            &model,
            &pts[..n],
            &opts,
            &mut WarmStart::default(),
            &mut out,
        )
        .expect("prediction");
        assert_eq!(out.points_used, n);
        let l = out.landing.expect("a landing");
        let err = (l.point.x - land[1]).hypot(l.point.y - land[2]);
        assert!(
            err < bound,
            "{method:?}: landing error {err} m with 0.2 s left"
        );
    }
}
