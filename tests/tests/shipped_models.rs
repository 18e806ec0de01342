//! The shipped registry (`models/`): every model loads and validates, and the shipped throw model,
//! streamed point by point with warm starts as a session runs it, lands simulated throws where they
//! land (in-process, the same `predict` the server calls).

use balltraj_client::accuracy::{first_bounce, query_index, score_prediction};
use balltraj_client::simulate::{SimulateOptions, simulate_flights};
use balltraj_predictor::model::SeedModel;
use balltraj_predictor::physics::balls::ball_spec;
use balltraj_predictor::{Method, PredictOptions};

fn load(ball: &str, version: &str) -> SeedModel {
    let dir = balltraj_tests::shipped_registry_dir()
        .join(ball)
        .join(version);
    let toml = std::fs::read_to_string(dir.join("model.toml")).expect("model.toml is shipped");
    // A model of a ball's physics alone has no weights file (one a user wrote with
    // `balltraj-server physics-model` into models/ loads here too).
    let weights = std::fs::read(dir.join("weights.safetensors")).unwrap_or_default();
    SeedModel::from_parts(&toml, &weights).expect("shipped model validates")
}

#[test]
fn every_shipped_model_loads_with_its_provenance() {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(balltraj_tests::shipped_registry_dir()).expect("models/ exists")
    {
        let entry = entry.expect("dir entry");
        if !entry.file_type().expect("file type").is_dir() {
            continue;
        }
        let ball = entry.file_name().to_string_lossy().to_string();
        for version in std::fs::read_dir(entry.path()).expect("versions") {
            let version = version
                .expect("dir entry")
                .file_name()
                .to_string_lossy()
                .to_string();
            let model = load(&ball, &version);
            assert_eq!(model.ball_type, ball);
            assert_eq!(model.version, version);
            assert!(
                !model.provenance.trained_on.is_empty(),
                "{ball}/{version} must say what it was trained on"
            );
            // Every shipped model states its ellipses as measured on its training crossings; the
            // 90 % one is the Gaussian's to within a few percent (the scale was fitted there).
            let (table, measured) = model.physics.ellipse_mahalanobis2_for(false);
            assert!(measured, "{ball}/{version} has no measured ellipses");
            let gaussian = balltraj_predictor::model::gaussian_ellipse_mahalanobis2();
            assert!(
                (table[2] / gaussian[2] - 1.0).abs() < 0.03,
                "{ball}: {table:?}"
            );
            if model.physics.uncertainty_scale_after_bounce.is_some() {
                let (after, measured) = model.physics.ellipse_mahalanobis2_for(true);
                assert!(measured, "{ball}/{version}: no ellipses after the bounce");
                assert!(
                    (after[2] / gaussian[2] - 1.0).abs() < 0.03,
                    "{ball}: {after:?}"
                );
            }
            // Every shipped model's stated time spread was calibrated on its training crossings:
            // a time model error (a velocity error along the plane's normal) and, where its fits
            // after a bounce have a scale of their own, a time scale after the bounce too.
            assert!(
                model.physics.time_model_error > 0.0 && model.physics.time_uncertainty_scale != 1.0,
                "{ball}/{version}: the time spread is not calibrated"
            );
            assert_eq!(
                model.physics.uncertainty_scale_after_bounce.is_some(),
                model.physics.time_uncertainty_scale_after_bounce.is_some(),
                "{ball}/{version}"
            );
            // ... with its intervals at each level measured, the 90 % one a Gaussian's (the
            // scale was fitted there), before the bounce and where it has a scale after it.
            for after in [false, true] {
                let (t, measured) = model.physics.time_half_widths_for(after);
                let own_after = model.physics.time_uncertainty_scale_after_bounce.is_some();
                if !after || own_after {
                    assert!(
                        measured,
                        "{ball}/{version}: no time intervals (after {after})"
                    );
                    assert!((t[2] / 1.644_853_6 - 1.0).abs() < 0.01, "{ball}: {t:?}");
                }
            }
            // A ball that rises back after its bounce states the carried flight's ellipses too.
            if ["table_tennis", "tennis", "pickleball", "volleyball"].contains(&ball.as_str()) {
                let t = model
                    .bounce
                    .and_then(|b| b.rebound_ellipse_mahalanobis2)
                    .unwrap_or_else(|| panic!("{ball}/{version}: no carried ellipses"));
                assert!((t[2] / gaussian[2] - 1.0).abs() < 0.03, "{ball}: {t:?}");
            }
            found.push(ball.clone());
        }
    }
    found.sort();
    for ball in [
        "badminton",
        "pickleball",
        "table_tennis",
        "tennis",
        "throw",
        "volleyball",
    ] {
        assert!(found.iter().any(|b| b == ball), "models/{ball} is missing");
    }
}

#[test]
fn shipped_throw_model_streams_simulated_throws_to_their_landing() {
    let model = load("throw", "1");
    let surface = ball_spec("throw")
        .expect("throw ball in the catalogue")
        .radius;
    let opts = SimulateOptions {
        rate_hz: 300.0,
        noise_mm: 0.5,
        drop_prob: 0.01,
        ..SimulateOptions::clean("throw", 8, 7)
    };
    let flights = simulate_flights(&opts).expect("simulate throws");
    let mut errors_100ms = Vec::new();
    for flight in &flights {
        let Some(truth) = first_bounce(&flight.points, surface) else {
            continue;
        };
        let Some(ask) = query_index(&flight.points, &truth, 0.1) else {
            continue;
        };
        let options = PredictOptions {
            method: Method::SeedMlp,
            landing_z: truth.p_l.z,
            ..Default::default()
        };
        let out = balltraj_tests::streamed(&model, &flight.points[..=ask], &options);
        let score = score_prediction(&out, &truth);
        errors_100ms.push(score.horizontal.unwrap_or(f64::INFINITY));
    }
    assert!(
        errors_100ms.len() >= 6,
        "most simulated throws bounce: {}",
        errors_100ms.len()
    );
    errors_100ms.sort_by(f64::total_cmp);
    let median = errors_100ms[errors_100ms.len() / 2];
    // Measured: 1.0 mm median (0.5 mm camera noise); real held-out throws give about 4 mm at 100 ms
    // (models/README.md). 1 cm leaves room for the simulated throws differing from the real ones the
    // model learned from, and fails on a wrong warm start or correction (those cost centimetres).
    assert!(
        median < 0.01,
        "median landing error 100 ms before landing: {median} m ({errors_100ms:?})"
    );
}

#[test]
fn shipped_bounce_models_are_the_fitted_and_the_published_ones() {
    use balltraj_predictor::model::BounceParams;
    // Table tennis: fitted on its training folds, with the tilted table plane as default surface.
    let tt = load("table_tennis", "1")
        .bounce
        .expect("table_tennis/1 has a bounce model");
    assert_eq!((tt.restitution, tt.friction), (0.925, 0.09));
    let s = tt.surface.expect("the fitted table plane");
    assert!(s.z0 > 0.0 && s.slope_x < 0.0 && s.slope_y < 0.0, "{s:?}");
    // And the bounce map learned on the same folds (`balltraj bounce-map`), validated on load.
    assert!(
        tt.map.is_some(),
        "table_tennis/1 has its learned [bounce.map]"
    );
    // The simulated balls: the simulator's published constants, level surface.
    for ball in ["badminton", "tennis", "pickleball", "volleyball"] {
        let spec = ball_spec(ball).expect("catalogue");
        let b = load(ball, "1").bounce.expect("bounce model");
        let published = BounceParams::from_spec(&spec);
        assert_eq!(b.restitution, published.restitution, "{ball}");
        assert_eq!(b.friction, published.friction, "{ball}");
        assert!((b.magnus_k - published.magnus_k).abs() < 1e-12, "{ball}");
        assert!((b.drag_k - published.drag_k).abs() < 1e-12, "{ball}");
        assert_eq!(b.radius, published.radius, "{ball}");
        assert!(b.surface.is_none(), "{ball}");
        assert!(b.map.is_none(), "{ball}");
        // The stated spread after the bounce, learned on the training flights (`balltraj
        // rebound-spread`), where the ball rises again after its bounce (the shuttle does not).
        if ball != "badminton" {
            assert!(
                b.rebound_fit_scale > 0.0 && b.rebound_fit_scale < 1.0,
                "{ball}: {}",
                b.rebound_fit_scale
            );
            assert!(b.rebound_velocity_std.iter().all(|s| *s > 0.0), "{ball}");
        }
    }
    // Throws: the calibration did not support one (see models/README), so none.
    assert!(load("throw", "1").bounce.is_none());
}

/// The simulated balls' default method (auto, which their `[auto]` gives to physics) lands fresh
/// simulated flights 300 ms ahead within centimetres: their physics fit carries drag and spin priors
/// and a fit window calibrated on their simulated training flights. Measured medians: tennis 15 mm,
/// pickleball 9 mm, badminton 3 mm, volleyball 11 mm. With the models before that (auto was seed on tennis and
/// pickleball, physics with the drag held at the seed's drag-only calibration on badminton) tennis
/// gave 62 mm here, and the held-out simulated flights 26 mm (pickleball) and 218 mm (badminton).
#[test]
fn shipped_simulated_balls_land_fresh_simulated_flights_with_the_default_method() {
    let mut medians = Vec::new();
    for (ball, bound) in [
        ("tennis", 0.03),
        ("pickleball", 0.02),
        ("badminton", 0.01),
        ("volleyball", 0.03),
    ] {
        let model = load(ball, "1");
        assert!(model.physics.window > 25, "{ball}: {:?}", model.physics);
        let surface = model.default_landing_z;
        let opts = SimulateOptions {
            rate_hz: 200.0,
            noise_mm: 2.0,
            ..SimulateOptions::clean(ball, 8, 23)
        };
        let flights = simulate_flights(&opts).expect("simulate");
        let mut errors = Vec::new();
        for flight in &flights {
            let Some(truth) = first_bounce(&flight.points, surface) else {
                continue;
            };
            let Some(ask) = query_index(&flight.points, &truth, 0.3) else {
                continue;
            };
            let options = PredictOptions {
                method: Method::Auto,
                landing_z: truth.p_l.z,
                ..Default::default()
            };
            let out = balltraj_tests::streamed(&model, &flight.points[..=ask], &options);
            let score = score_prediction(&out, &truth);
            errors.push(score.horizontal.unwrap_or(f64::INFINITY));
        }
        assert!(errors.len() >= 6, "{ball}: {} flights scored", errors.len());
        errors.sort_by(f64::total_cmp);
        let median = errors[errors.len() / 2];
        medians.push((ball, median, bound, errors));
    }
    for (ball, median, bound, errors) in &medians {
        assert!(
            median < bound,
            "{ball}: median landing error 300 ms ahead {median} m ({errors:?})"
        );
    }
}

/// A carried flight's table of ellipses that does not rise, or holds a value out of range, is
/// refused, naming the field.
#[test]
fn a_bad_table_of_the_carried_flights_ellipses_is_refused() {
    let dir = balltraj_tests::shipped_registry_dir().join("table_tennis/1");
    let toml = std::fs::read_to_string(dir.join("model.toml")).expect("model.toml");
    let weights = std::fs::read(dir.join("weights.safetensors")).expect("weights");
    let line = toml
        .lines()
        .find(|l| l.starts_with("rebound_ellipse_mahalanobis2 = "))
        .expect("the table is shipped");
    for bad in [
        "rebound_ellipse_mahalanobis2 = [1.0, 2.0, 2.0, 5.0, 9.0]",
        "rebound_ellipse_mahalanobis2 = [-1.0, 2.0, 3.0, 5.0, 9.0]",
        "rebound_ellipse_mahalanobis2 = [1.0, 2.0, 3.0, 5.0, inf]",
    ] {
        match SeedModel::from_parts(&toml.replace(line, bad), &weights) {
            Err(balltraj_predictor::model::ModelError::Invalid { field, .. }) => {
                assert_eq!(field, "bounce.rebound_ellipse_mahalanobis2", "{bad}")
            }
            other => panic!("{bad}: expected a refusal naming the field, got {other:?}"),
        }
    }
}
