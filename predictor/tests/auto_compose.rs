//! `Method::Auto` through `predict`: with a prior that makes one method best horizontally and another
//! vertically, the answer takes x, y from the first and z from the second, and lands where the second
//! says the ball comes down.
mod common;

use balltraj_predictor::auto::{LOOKAHEADS, METHODS};
use balltraj_predictor::{Method, PredictOptions, Prediction, WarmStart, predict};
use common::*;

/// The test flight and a model for it whose auto answers by its prior alone, the best method only.
fn flight_and_model() -> (ClosedForm, balltraj_predictor::model::SeedModel) {
    let cf = ClosedForm::table_tennis(0.03, 0.2);
    let mut model = model_with_targets(&cf, [-3.0, 0.01, -4.0]);
    model.auto.sharpness = 1000.0;
    model.auto.ewma_weight = 0.0;
    (cf, model)
}

/// Auto's, the parabola's and seed_fit's predictions from the flight's first 40 points.
fn auto_parabola_seed_fit(
    model: &balltraj_predictor::model::SeedModel,
    cf: &ClosedForm,
) -> (Prediction, Prediction, Prediction) {
    let pts = closed_form_points(cf, &Placement::IDENTITY, 200.0, 40);
    let run = |method| {
        let opts = PredictOptions {
            method,
            ..PredictOptions::default()
        };
        let mut out = Prediction::default();
        predict(model, &pts, &opts, &mut WarmStart::default(), &mut out).expect("predict");
        out
    };
    (
        run(Method::Auto),
        run(Method::Parabola),
        run(Method::SeedFit),
    )
}

#[test]
fn auto_takes_each_axis_group_from_the_method_with_the_lowest_prior_error() {
    let (cf, mut model) = flight_and_model();
    // Rows: seed, seed_free, physics, parabola.
    let mut h = [[0.02; LOOKAHEADS]; METHODS];
    h[3] = [0.01; LOOKAHEADS];
    let mut v = [[0.02; LOOKAHEADS]; METHODS];
    v[1] = [0.01; LOOKAHEADS];
    model.auto.prior_horizontal_m = h;
    model.auto.prior_vertical_m = v;
    let (auto, parabola, seed_fit) = auto_parabola_seed_fit(&model, &cf);
    assert_eq!(auto.method, Method::Parabola, "the most horizontal weight");
    let lz = seed_fit.landing.expect("seed-fit lands").time_to_landing;
    let la = auto.landing.expect("auto lands");
    assert!(
        (la.time_to_landing - lz).abs() < 1e-5,
        "{} vs {lz}",
        la.time_to_landing
    );
    let regular = auto.samples.len() - 1; // the landing is last
    // Past the parabola's own landing its flight is extrapolated; compare before it.
    let both = regular.min(parabola.samples.len() - 1);
    assert!(both > 20);
    for (j, a) in auto.samples[..both].iter().enumerate() {
        let (p, s) = (parabola.samples[j], seed_fit.samples[j]);
        assert!((a.t - s.t).abs() < 1e-12);
        assert!(
            (a.x - p.x).abs() < 1e-9 && (a.y - p.y).abs() < 1e-9 && (a.z - s.z).abs() < 1e-9,
            "sample {j}: {a:?} vs parabola {p:?}, seed-fit {s:?}"
        );
    }
    // The two differ, so the composition is not one of them.
    assert!(
        (parabola.samples[both / 2].z - seed_fit.samples[both / 2].z).abs() > 1e-6,
        "a test that cannot fail"
    );
}

/// Fixed (stacking) weights override the prior rule: with the priors of the test above but fixed
/// weights 0.5 parabola / 0.5 seed_free on x, y and seed_free alone on z, auto's x, y are the mean
/// of the two methods' and its z is seed_free's.
#[test]
fn fixed_weights_blend_the_methods_they_name_whatever_the_priors_say() {
    let (cf, mut model) = flight_and_model();
    let mut h = [[0.02; LOOKAHEADS]; METHODS];
    h[3] = [0.01; LOOKAHEADS];
    model.auto.prior_horizontal_m = h;
    model.auto.prior_vertical_m = h;
    let mut wh = [[0.0; LOOKAHEADS]; METHODS];
    let mut wv = [[0.0; LOOKAHEADS]; METHODS];
    for k in 0..LOOKAHEADS {
        wh[1][k] = 0.5;
        wh[3][k] = 0.5;
        wv[1][k] = 1.0;
    }
    model.auto.fixed_weights = Some([wh, wv]);
    let (auto, parabola, seed_fit) = auto_parabola_seed_fit(&model, &cf);
    let regular = auto.samples.len() - 1;
    let both = regular
        .min(parabola.samples.len() - 1)
        .min(seed_fit.samples.len() - 1);
    assert!(both > 20);
    for (j, a) in auto.samples[..both].iter().enumerate() {
        let (p, s) = (parabola.samples[j], seed_fit.samples[j]);
        let (mx, my) = (0.5 * (p.x + s.x), 0.5 * (p.y + s.y));
        assert!(
            (a.x - mx).abs() < 1e-9 && (a.y - my).abs() < 1e-9 && (a.z - s.z).abs() < 1e-9,
            "sample {j}: {a:?} vs parabola {p:?}, seed-fit {s:?}"
        );
    }
    // The prior rule alone would have answered the parabola's x: the blend differs from it.
    assert!((auto.samples[both / 2].x - parabola.samples[both / 2].x).abs() > 1e-9);
}
