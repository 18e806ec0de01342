//! Exact recovery and error correction on flights generated from the seed closed forms.
mod common;

use balltraj_predictor::{
    Method, PredictOptions, Prediction, PredictionStatus, WarmStart, predict,
};
use common::*;

fn run(
    model: &balltraj_predictor::model::SeedModel,
    pts: &[balltraj_predictor::Point],
    method: Method,
) -> Prediction {
    let mut out = Prediction::default();
    let opts = PredictOptions {
        method,
        landing_z: -100.0,
        step: 0.005,
        horizon: 0.5,
        ..PredictOptions::default()
    };
    predict(model, pts, &opts, &mut WarmStart::default(), &mut out).expect("prediction");
    out
}

fn max_error(cf: &ClosedForm, place: &Placement, tau_latest: f64, out: &Prediction) -> f64 {
    out.samples
        .iter()
        .map(|p| {
            let tau = p.t - place.t0;
            let truth = place.place(tau, cf.eval(tau));
            let _ = tau_latest;
            ((p.x - truth.x).powi(2) + (p.y - truth.y).powi(2) + (p.z - truth.z).powi(2)).sqrt()
        })
        .fold(0.0, f64::max)
}

#[test]
fn seed_mlp_recovers_a_closed_form_flight_within_a_millimetre() {
    let n = 40;
    let rate = 200.0;
    let tau_latest = (n - 1) as f64 / rate;
    let place = Placement {
        heading: 0.7,
        offset: [3.0, -2.0, 0.5],
        t0: 1.7e9,
    };
    for lateral in [0.0, 0.05] {
        let cf = ClosedForm::table_tennis(lateral, tau_latest);
        let pts = closed_form_points(&cf, &place, rate, n);
        let model = model_with_targets(&cf, cf.targets_at(tau_latest));
        let out = run(&model, &pts, Method::SeedMlp);
        assert_eq!(out.status, PredictionStatus::Ok);
        assert_eq!(out.samples.len(), 100);
        let err = max_error(&cf, &place, tau_latest, &out);
        eprintln!(
            "lateral {lateral}: max error {err:e} m, constants {:?}",
            out.constants
        );
        assert!(
            err < 1e-3,
            "lateral {lateral}: max error {err} m over 0.5 s"
        );
    }
}

#[test]
fn seed_fit_recovers_a_closed_form_flight_within_a_millimetre() {
    let n = 60;
    let rate = 200.0;
    let tau_latest = (n - 1) as f64 / rate;
    let place = Placement {
        heading: -2.1,
        offset: [-1.0, 4.0, 0.2],
        t0: 35.0,
    };
    let cf = ClosedForm::table_tennis(0.0, tau_latest);
    let pts = closed_form_points(&cf, &place, rate, n);
    // SeedFit ignores the MLP: give it nonsense targets.
    let model = model_with_targets(&cf, [5.0, -3.0, 7.0]);
    let out = run(&model, &pts, Method::SeedFit);
    assert_eq!(out.status, PredictionStatus::Ok);
    let err = max_error(&cf, &place, tau_latest, &out);
    assert!(err < 1e-3, "max error {err} m over 0.5 s");
    let truth = cf.targets_at(tau_latest);
    assert!(
        (out.constants.c_x3 - truth[0]).abs() < 1e-3,
        "{} vs {}",
        out.constants.c_x3,
        truth[0]
    );
    assert!(
        (out.constants.c_z4 - truth[2]).abs() < 1e-3,
        "{} vs {}",
        out.constants.c_z4,
        truth[2]
    );
}

#[test]
fn error_correction_brings_perturbed_mlp_constants_back() {
    let n = 37;
    let rate = 200.0;
    let tau_latest = (n - 1) as f64 / rate;
    let place = Placement {
        heading: 1.2,
        offset: [0.5, 0.5, 0.0],
        t0: 12.0,
    };
    let cf = ClosedForm::table_tennis(0.0, tau_latest);
    let pts = closed_form_points(&cf, &place, rate, n);
    let truth = cf.targets_at(tau_latest);
    // Wrong by 0.5 m, 0.2 m and -0.8 m: the uncorrected prediction is off by centimetres.
    let perturbed = [truth[0] + 0.5, truth[1] + 0.2, truth[2] - 0.8];
    let model = model_with_targets(&cf, perturbed);
    let out = run(&model, &pts, Method::SeedMlp);
    assert_eq!(out.status, PredictionStatus::Ok);
    assert!(
        out.constants.correction_iterations >= 3,
        "iterations {}",
        out.constants.correction_iterations
    );
    let c = out.constants;
    for (got, want, name) in [
        (c.c_x3, truth[0], "c_x3"),
        (c.c_y4, truth[1], "c_y4"),
        (c.c_z4, truth[2], "c_z4"),
    ] {
        assert!(
            (got - want).abs() < 0.01,
            "{name}: corrected {got}, true {want}"
        );
    }
    let err = max_error(&cf, &place, tau_latest, &out);
    assert!(
        err < 2e-3,
        "corrected prediction max error {err} m over 0.5 s"
    );
}
