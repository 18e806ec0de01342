//! The trainer end to end: recovery of known constants from noise-free synthetic flights, determinism,
//! the errors a user sees, and a written model loading in the registry and predicting.
use std::path::Path;

use balltraj_client::simulate::{SimulateOptions, simulate_dataset};
use balltraj_predictor::model::{BallConstants, SeedModel};
use balltraj_predictor::physics::{Aero, BallState, rk4_step};
use balltraj_predictor::{Point, PredictOptions, Prediction, PredictionStatus, WarmStart, predict};
use balltraj_server::Registry;
use balltraj_server::train::pipeline::{calibrate, fit_drag_k};
use balltraj_server::train::{Flight, TrainArgs, TrainError, TrainOptions, cli::run_train, train};
use clap::Parser;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const TRUE_C_Y2: f64 = -2.5;
const TRUE_C_Z3: f64 = -8.0;

/// A noise-free flight of seed Eqs. (6), (9), (11) with c_y2 = TRUE_C_Y2, c_z3 = TRUE_C_Z3 and the other
/// constants drawn, 0.6 s at 200 Hz, rotated to a random heading and placed anywhere. The lateral
/// velocity is zero at the last point, so the flight frame there is the generating frame.
fn closed_form_flight(rng: &mut ChaCha8Rng) -> Vec<Point> {
    let t_end = 0.6;
    let (cx1, cx2, cx3) = (
        rng.random_range(4.0..8.0),
        rng.random_range(0.5..1.0),
        rng.random_range(-2.0..2.0),
    );
    let cy1 = rng.random_range(0.3..0.6) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let cy3 = -cy1 * TRUE_C_Y2 * (TRUE_C_Y2 * t_end).exp();
    let cy4 = rng.random_range(-1.0..1.0);
    let (cz1, cz2, cz4) = (
        rng.random_range(3.0..6.0),
        rng.random_range(0.3..0.8),
        rng.random_range(0.5..1.5),
    );
    let heading: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let (ox, oy, t0) = (
        rng.random_range(-5.0..5.0),
        rng.random_range(-5.0..5.0),
        rng.random_range(0.0..1000.0),
    );
    let (s, c) = heading.sin_cos();
    (0..=120)
        .map(|i| {
            let t = i as f64 / 200.0;
            let x = cx1 * f64::ln(t + cx2) + cx3;
            let y = cy1 * (TRUE_C_Y2 * t).exp() + cy3 * t + cy4;
            let z = cz1 * f64::ln(t + cz2) + TRUE_C_Z3 * t + cz4;
            Point::new(t0 + t, ox + c * x - s * y, oy + s * x + c * y, z)
        })
        .collect()
}

fn flights(n: usize, seed: u64) -> Vec<Flight> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| {
            let points = closed_form_flight(&mut rng);
            Flight {
                id: format!("synthetic/{i}"),
                recording: points.clone(),
                points,
                surface_z: 0.0,
            }
        })
        .collect()
}

fn small_options(seed: u64) -> TrainOptions {
    let mut o = TrainOptions::new("test_ball", "1", seed);
    o.augment.copies = 1;
    o.augment.stride = 4;
    o.mlp.hidden = vec![16, 16];
    o.mlp.max_epochs = 40;
    o.mlp.patience = 10;
    o.mlp.learning_rate = 3e-3;
    o
}

#[test]
fn pooled_calibration_recovers_the_constants_of_noise_free_flights() {
    let fl = flights(8, 1);
    let pts: Vec<&[Point]> = fl.iter().map(|f| f.points.as_slice()).collect();
    let c = calibrate(&pts, None, None).expect("calibrates");
    assert!((c.c_y2 - TRUE_C_Y2).abs() < 0.05, "c_y2 = {}", c.c_y2);
    assert!((c.c_z3 - TRUE_C_Z3).abs() < 0.05, "c_z3 = {}", c.c_z3);
    // A fixed constant is used as given.
    let fixed = calibrate(&pts, Some(-1.0), None).expect("calibrates");
    assert_eq!(fixed.c_y2, -1.0);
}

#[test]
fn pooled_drag_fit_recovers_drag_k_of_drag_only_flights() {
    let aero = Aero {
        drag_k: 0.05,
        magnus_k: 0.0,
        spin_decay: 0.0,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let flights: Vec<Vec<Point>> = (0..6)
        .map(|_| {
            let mut s = BallState {
                pos: Vector3::new(0.0, 0.0, 1.0),
                vel: Vector3::new(
                    rng.random_range(8.0..20.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(1.0..6.0),
                ),
                spin: Vector3::zeros(),
            };
            let mut pts = Vec::new();
            for i in 0..100 {
                pts.push(Point::new(i as f64 * 0.005, s.pos.x, s.pos.y, s.pos.z));
                s = rk4_step(&aero, &s, 0.005);
            }
            pts
        })
        .collect();
    let refs: Vec<&[Point]> = flights.iter().map(|f| f.as_slice()).collect();
    let k = fit_drag_k(&refs);
    assert!((k - 0.05).abs() < 0.002, "drag_k = {k}");
}

#[test]
fn training_recovers_constants_and_learns_the_targets() {
    let mut opts = small_options(5);
    opts.mlp.max_epochs = 150;
    opts.mlp.patience = 30;
    let report = train(&flights(10, 3), &opts, &mut |_| {}).expect("trains");
    let c = report.model.constants;
    assert!((c.c_y2 - TRUE_C_Y2).abs() < 0.05, "c_y2 = {}", c.c_y2);
    assert!((c.c_z3 - TRUE_C_Z3).abs() < 0.05, "c_z3 = {}", c.c_z3);
    assert_eq!(
        (report.train_flights.len(), report.val_flights.len()),
        (8, 2)
    );
    assert_eq!(report.model.provenance.flights, 8);
    // On the held-out flights' states the MLP clearly beats predicting the training mean of every target
    // (which scores about one standard deviation; eight flights do not pin the mapping down further).
    let net = report
        .model
        .net
        .as_ref()
        .expect("a trained model has the seed network");
    for k in 0..3 {
        assert!(
            report.target_rmse[k] < 0.75 * net.target_norm.std[k],
            "target {k}: rmse {} vs std {}",
            report.target_rmse[k],
            net.target_norm.std[k]
        );
    }
    assert!(report.model.validation.target_rmse.is_some());
}

#[test]
fn same_data_and_seed_give_bit_identical_model_files() {
    let fl = flights(6, 4);
    let a = train(&fl, &small_options(9), &mut |_| {}).expect("trains");
    let b = train(&fl, &small_options(9), &mut |_| {}).expect("trains");
    let (ta, wa) = a.model.to_parts().expect("encodes");
    let (tb, wb) = b.model.to_parts().expect("encodes");
    assert_eq!(wa, wb, "weights differ");
    assert_eq!(ta, tb, "model.toml differs");
    let c = train(&fl, &small_options(10), &mut |_| {}).expect("trains");
    assert_ne!(c.model.net, a.model.net, "another seed gives other weights");
}

#[test]
fn too_few_flights_is_a_clear_error() {
    let err = train(&flights(3, 1), &small_options(1), &mut |_| {}).unwrap_err();
    assert!(
        matches!(
            err,
            TrainError::TooFewFlights {
                usable: 3,
                needed: 5,
                ..
            }
        ),
        "{err}"
    );
}

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: TrainArgs,
}

fn args(list: &[&str]) -> TrainArgs {
    let mut v = vec!["train", "--quiet"];
    v.extend_from_slice(list);
    Cli::try_parse_from(v).expect("arguments parse").args
}

fn write_dataset(dir: &Path, recordings: &[(&str, String)]) {
    std::fs::create_dir_all(dir.join("recordings")).expect("mkdir");
    std::fs::write(
        dir.join("dataset.toml"),
        "[dataset]\nname = \"toy\"\nball_type = \"tennis\"\n",
    )
    .expect("write");
    for (name, text) in recordings {
        std::fs::write(dir.join("recordings").join(name), text).expect("write");
    }
}

#[test]
fn data_that_does_not_parse_and_flights_without_a_pre_bounce_part_are_named() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let bad = tmp.path().join("bad");
    write_dataset(
        &bad,
        &[("a.csv", "t,x,y,z\n0,0,0,1\n0.1,0,oops,1\n".into())],
    );
    let out = tmp.path().join("models/tennis/1");
    let out_s = out.to_string_lossy().into_owned();
    let err = run_train(&args(&[
        "--ball",
        "tennis",
        "--data",
        &bad.to_string_lossy(),
        "--out",
        &out_s,
    ]))
    .unwrap_err();
    assert!(
        matches!(&err, TrainError::Data(m) if m.contains("a.csv")),
        "{err}"
    );

    // A ball that bounces at its third point: no pre-bounce flight to learn from.
    let early = tmp.path().join("early");
    let mut text = String::from("t,x,y,z\n");
    for i in 0..30 {
        let t = i as f64 * 0.01;
        let z = if i < 2 {
            0.05 - 0.04 * i as f64
        } else {
            0.01 + 2.0 * (t - 0.02) - 4.9 * (t - 0.02).powi(2)
        };
        text.push_str(&format!("{t},{},0,{z}\n", 5.0 * t));
    }
    write_dataset(&early, &[("b.csv", text)]);
    let err = run_train(&args(&[
        "--ball",
        "tennis",
        "--data",
        &early.to_string_lossy(),
        "--out",
        &out_s,
    ]))
    .unwrap_err();
    assert!(
        matches!(&err, TrainError::TooFewFlights { usable: 0, detail, .. } if detail.contains("toy/b")),
        "{err}"
    );

    // A data set of another ball type is refused.
    let err = run_train(&args(&[
        "--ball",
        "badminton",
        "--data",
        &early.to_string_lossy(),
        "--out",
        &out_s,
    ]))
    .unwrap_err();
    assert!(
        matches!(&err, TrainError::Args(m) if m.contains("tennis")),
        "{err}"
    );
    assert!(!out.exists(), "nothing written on failure");
}

#[test]
fn a_trained_model_loads_in_the_registry_and_predicts() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("sim");
    simulate_dataset(&SimulateOptions::clean("tennis", 14, 3), &data).expect("simulates");
    let out = tmp.path().join("models/tennis/1");
    let report = run_train(&args(&[
        "--ball",
        "tennis",
        "--data",
        &data.to_string_lossy(),
        "--out",
        &out.to_string_lossy(),
        "--seed",
        "2",
        "--copies",
        "1",
        "--stride",
        "6",
        "--hidden",
        "16,16",
        "--epochs",
        "30",
        "--created",
        "2026-01-02",
    ]))
    .expect("trains");
    assert!(out.join("model.toml").is_file() && out.join("weights.safetensors").is_file());

    let scan = Registry::load(&tmp.path().join("models")).expect("registry loads");
    assert!(scan.refused.is_empty(), "{:?}", scan.refused);
    let model: &SeedModel = scan.registry.resolve("tennis", "").expect("tennis model");
    assert_eq!(model.version, "1");
    assert_eq!(model.provenance.created, "2026-01-02");
    assert_eq!(model.constants, report.model.constants);
    let BallConstants { c_y2, c_z3 } = model.constants;
    assert!(
        c_y2 < 0.0 && c_z3 < 0.0,
        "calibrated constants {c_y2} {c_z3}"
    );

    // Predict a training flight from its first half: the landing comes out near where it landed.
    let rec = std::fs::read_to_string(data.join("recordings/sim_0000.csv")).expect("recording");
    let pts: Vec<Point> = rec
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().expect("number")).collect();
            Point::new(v[0], v[1], v[2], v[3])
        })
        .collect();
    let truth = balltraj_client::accuracy::first_bounce(&pts, model.default_landing_z)
        .expect("the flight bounces");
    let half = truth.last_index / 2;
    let opts = PredictOptions {
        landing_z: truth.p_l.z,
        ..PredictOptions::default()
    };
    let mut out_pred = Prediction::default();
    predict(
        model,
        &pts[..=half],
        &opts,
        &mut WarmStart::default(),
        &mut out_pred,
    )
    .expect("predicts");
    assert_ne!(out_pred.status, PredictionStatus::WarmingUp);
    let landing = out_pred.landing.expect("a landing");
    let err = (landing.point.x - truth.p_l.x).hypot(landing.point.y - truth.p_l.y);
    assert!(err < 1.0, "landing error {err} m from half the flight");
}
