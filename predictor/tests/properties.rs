//! Property tests: invariance under rotation/translation, and no panic or NaN on arbitrary input.
mod common;

use balltraj_predictor::{
    Method, Point, PredictError, PredictOptions, Prediction, PredictionStatus, WarmStart, predict,
};
use common::*;
use proptest::prelude::*;

fn model() -> balltraj_predictor::model::SeedModel {
    let cf = ClosedForm::table_tennis(0.0, 0.2);
    let mut m = model_with_targets(&cf, [-3.0, 0.01, -4.0]);
    // auto blends every method and scores its forecasts (the composed path, not one method's answer).
    m.auto.sharpness = 2.0;
    m.auto.ewma_weight = 0.1;
    m
}

fn all_finite(out: &Prediction) -> bool {
    out.samples
        .iter()
        .all(|p| p.t.is_finite() && p.x.is_finite() && p.y.is_finite() && p.z.is_finite())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Rotating about z and translating (space and time) the input rotates and translates the output.
    #[test]
    fn predictions_rotate_and_translate_with_the_input(
        heading in -3.1f64..3.1,
        dx in -50.0f64..50.0, dy in -50.0f64..50.0, dz in -5.0f64..5.0,
        dt in -1e3f64..1e6,
        n in 8usize..45,
        lateral in -0.05f64..0.05,
        method_ix in 0usize..5,
    ) {
        let method = [Method::SeedMlp, Method::SeedFit, Method::Physics, Method::Auto, Method::Parabola][method_ix];
        let cf = ClosedForm::table_tennis(lateral, 0.1);
        let base = closed_form_points(&cf, &Placement::IDENTITY, 200.0, n);
        let place = Placement { heading, offset: [dx, dy, dz], t0: dt };
        let moved: Vec<Point> = base.iter().map(|p| place.place(p.t, [p.x, p.y, p.z])).collect();
        let m = model();
        let o1 = PredictOptions { method, landing_z: 0.0, step: 0.005, horizon: 1.0, ..PredictOptions::default() };
        let o2 = PredictOptions { landing_z: dz, ..o1 };
        let (mut a, mut b) = (Prediction::default(), Prediction::default());
        predict(&m, &base, &o1, &mut WarmStart::default(), &mut a).unwrap();
        predict(&m, &moved, &o2, &mut WarmStart::default(), &mut b).unwrap();
        prop_assert_eq!(a.status, b.status);
        prop_assert_eq!(a.samples.len(), b.samples.len());
        for (p, q) in a.samples.iter().zip(&b.samples) {
            let want = place.place(p.t, [p.x, p.y, p.z]);
            let d = (want.x - q.x).abs().max((want.y - q.y).abs()).max((want.z - q.z).abs());
            // Exact up to rounding, except that the error correction stops at the first iterate whose
            // check error is below CORRECTION_TOL (0.1 mm): rounding of the moved input can stop it one
            // iterate earlier or later, which moves the extrapolation by a few tolerances at most.
            let bound = if matches!(method, Method::SeedMlp | Method::Auto) { 10.0 * balltraj_predictor::seed::CORRECTION_TOL } else { 1e-5 };
            prop_assert!(d < bound, "moved prediction off by {} m", d);
            prop_assert!((want.t - q.t).abs() < 1e-6 * (1.0 + dt.abs()) );
        }
        prop_assert_eq!(a.landing.is_some(), b.landing.is_some());
    }

    /// Arbitrary points: a typed error or a finite prediction, never a panic or NaN.
    #[test]
    fn arbitrary_points_never_panic_or_give_nan(
        raw in prop::collection::vec((-1e3f64..1e3, -1e3f64..1e3, -1e3f64..1e3, 0.0f64..0.1), 0..40),
        big in prop::bool::ANY,
        method_ix in 0usize..5,
    ) {
        let method = [Method::SeedMlp, Method::SeedFit, Method::Physics, Method::Auto, Method::Parabola][method_ix];
        let scale = if big { 1e12 } else { 1.0 };
        let mut t = 0.0;
        let pts: Vec<Point> = raw.iter().map(|&(x, y, z, dt)| { t += dt; Point::new(t * scale, x * scale, y * scale, z) }).collect();
        let mut out = Prediction::default();
        let opts = PredictOptions { method, ..PredictOptions::default() };
        match predict(&model(), &pts, &opts, &mut WarmStart::default(), &mut out) {
            Ok(()) => prop_assert!(all_finite(&out)),
            Err(_) => prop_assert!(out.samples.is_empty()),
        }
    }
}

fn run(points: &[Point]) -> (Result<(), PredictError>, Prediction) {
    let mut out = Prediction::default();
    let r = predict(
        &model(),
        points,
        &PredictOptions::default(),
        &mut WarmStart::default(),
        &mut out,
    );
    (r, out)
}

fn good(n: usize) -> Vec<Point> {
    closed_form_points(
        &ClosedForm::table_tennis(0.0, 0.1),
        &Placement::IDENTITY,
        200.0,
        n,
    )
}

#[test]
fn too_few_points_warm_up_without_samples() {
    for n in 0..balltraj_predictor::seed::MIN_POINTS {
        let (r, out) = run(&good(n));
        assert_eq!(r, Ok(()));
        assert_eq!(out.status, PredictionStatus::WarmingUp, "n={n}");
        assert!(out.samples.is_empty() && out.landing.is_none());
    }
}

#[test]
fn bad_points_give_typed_errors() {
    let mut dup = good(10);
    dup[5].t = dup[4].t;
    assert!(matches!(
        run(&dup).0,
        Err(PredictError::TimeNotIncreasing { index: 5, .. })
    ));
    let mut dec = good(10);
    dec[7].t = dec[6].t - 0.001;
    assert!(matches!(
        run(&dec).0,
        Err(PredictError::TimeNotIncreasing { index: 7, .. })
    ));
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let mut p = good(10);
        p[3].z = bad;
        assert!(
            matches!(run(&p).0, Err(PredictError::NonFinite { index: 3, .. })),
            "{bad}"
        );
    }
    let same: Vec<Point> = (0..10)
        .map(|i| Point::new(i as f64 * 0.005, 1.0, 2.0, 3.0))
        .collect();
    assert!(matches!(run(&same).0, Err(PredictError::Degenerate(_))));
    let huge: Vec<Point> = (0..10)
        .map(|i| Point::new(i as f64, 1e12 * i as f64, 0.0, 0.0))
        .collect();
    assert!(matches!(run(&huge).0, Err(PredictError::Degenerate(_))));
}

#[test]
fn invalid_options_are_rejected() {
    let pts = good(10);
    for opts in [
        PredictOptions {
            step: 0.0,
            ..PredictOptions::default()
        },
        PredictOptions {
            step: f64::NAN,
            ..PredictOptions::default()
        },
        PredictOptions {
            horizon: -1.0,
            ..PredictOptions::default()
        },
        PredictOptions {
            horizon: 1e9,
            step: 1e-6,
            ..PredictOptions::default()
        },
        PredictOptions {
            landing_z: f64::INFINITY,
            ..PredictOptions::default()
        },
    ] {
        let mut out = Prediction::default();
        let r = predict(&model(), &pts, &opts, &mut WarmStart::default(), &mut out);
        assert!(
            matches!(r, Err(PredictError::InvalidOptions(_))),
            "{opts:?}: {r:?}"
        );
    }
}

#[test]
fn a_vertical_drop_predicts_a_vertical_fall() {
    // No horizontal motion at all: heading falls back to 0, the prediction stays above the point.
    let pts: Vec<Point> = (0..30)
        .map(|i| {
            let t = i as f64 / 200.0;
            Point::new(100.0 + t, 2.0, -1.0, 3.0 - 4.9 * t * t)
        })
        .collect();
    for method in [Method::SeedMlp, Method::SeedFit, Method::Physics] {
        let mut out = Prediction::default();
        let opts = PredictOptions {
            method,
            ..PredictOptions::default()
        };
        predict(&model(), &pts, &opts, &mut WarmStart::default(), &mut out).unwrap();
        assert!(all_finite(&out));
        assert_eq!(out.constants.heading, 0.0);
        for p in &out.samples {
            assert!((p.y + 1.0).abs() < 0.05, "{method:?}: y drifted to {}", p.y);
        }
        assert!(
            out.samples.last().is_some_and(|p| p.z < 3.0 - 4.9 * 0.0225),
            "{method:?}: it falls"
        );
    }
}

/// A gap of any length inside the points (a Predict request takes them as given): every method
/// answers at once, with a typed error or a finite prediction. The physics fit integrates only over
/// the latest `MAX_FIT_SPAN_S` (it once integrated across a gap of 1e300 s, for hours).
#[test]
fn a_huge_time_gap_is_answered_at_once() {
    let before = good(30);
    for gap in [30.0, 1e6, 1e300] {
        // The flight goes on after the gap, on the same path.
        let mut pts = before[..15].to_vec();
        pts.extend(
            before[15..]
                .iter()
                .map(|p| Point::new(p.t + gap, p.x, p.y, p.z)),
        );
        for method in [
            Method::Physics,
            Method::Auto,
            Method::SeedMlp,
            Method::Parabola,
        ] {
            let mut out = Prediction::default();
            let opts = PredictOptions {
                method,
                ..PredictOptions::default()
            };
            match predict(&model(), &pts, &opts, &mut WarmStart::default(), &mut out) {
                Ok(()) => assert!(all_finite(&out), "{method:?} after a {gap} s gap"),
                Err(_) => assert!(out.samples.is_empty(), "{method:?} after a {gap} s gap"),
            }
        }
    }
}
