//! Spoiled model files: each shipped `model.toml`, and one of each catalogue ball's physics alone (no
//! weights), with one value replaced by an extreme or malformed
//! one, or one line removed. The registry must refuse such a file with an error, or, when it
//! validates, serve it: every method, with the bounce, on a simulated flight, without a panic and
//! with finite numbers (a model that validates is one the server will serve).
//!
//! `BALLTRAJ_FUZZ_CASES` sets the number of cases (default 64).
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::OnceLock;

use balltraj_client::simulate::{SimulateOptions, simulate_flights};
use balltraj_predictor::intercept::{InterceptPlane, Intercepts, Phase};
use balltraj_predictor::model::SeedModel;
use balltraj_predictor::rebound::Continuation;
use balltraj_predictor::{Method, Point, PredictOptions, Prediction, WarmStart};
use balltraj_server::session::{bounce_setup, predict_with_bounce};
use nalgebra::Vector3;
use proptest::prelude::*;

/// (ball, model.toml, weights) of every shipped model.
fn shipped() -> &'static [(String, String, Vec<u8>)] {
    static MODELS: OnceLock<Vec<(String, String, Vec<u8>)>> = OnceLock::new();
    MODELS.get_or_init(|| {
        let root = balltraj_tests::shipped_registry_dir();
        let mut out = Vec::new();
        for ball in std::fs::read_dir(&root).expect("models/") {
            let ball = ball.expect("entry").path();
            if !ball.is_dir() {
                continue;
            }
            for version in std::fs::read_dir(&ball).expect("versions") {
                let dir = version.expect("entry").path();
                let (Ok(toml), Ok(weights)) = (
                    std::fs::read_to_string(dir.join("model.toml")),
                    std::fs::read(dir.join("weights.safetensors")),
                ) else {
                    continue;
                };
                let name = ball.file_name().unwrap().to_string_lossy().to_string();
                out.push((name, toml, weights));
            }
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    })
}

/// (ball, model.toml, no weights) of a model of each catalogue ball's physics alone
/// (`physics_model`), and the shipped models: what the spoiled model.toml files start from.
fn model_files() -> &'static [(String, String, Vec<u8>)] {
    static MODELS: OnceLock<Vec<(String, String, Vec<u8>)>> = OnceLock::new();
    MODELS.get_or_init(|| {
        let mut out = shipped().to_vec();
        for spec in balltraj_predictor::physics::balls::CATALOGUE {
            let ball = balltraj_predictor::physics_model::BallPhysics::from_catalogue(&spec);
            let model = balltraj_predictor::physics_model::physics_model(&ball)
                .expect("every catalogue ball makes a model");
            let (toml, weights) = model.to_parts().expect("encodes");
            assert!(weights.is_empty());
            out.push((spec.ball_type.to_string(), toml, weights));
        }
        out
    })
}

fn flight(ball: &str) -> Vec<Point> {
    let opts = SimulateOptions {
        noise_mm: 2.0,
        after_contact_s: Some(1.0),
        ..SimulateOptions::clean(ball, 1, 3)
    };
    simulate_flights(&opts)
        .map(|f| f[0].points.clone())
        .unwrap_or_default()
}

const VALUES: [&str; 12] = [
    "0",
    "-1",
    "1e308",
    "-1e308",
    "nan",
    "inf",
    "-inf",
    "1e-308",
    "123456789",
    "\"x\"",
    "[]",
    "-0.5",
];

/// `toml` with its `line`-th value line spoiled by `how`.
fn spoil(toml: &str, line: usize, how: usize) -> Option<String> {
    let lines: Vec<&str> = toml.lines().collect();
    let values: Vec<usize> = lines
        .iter()
        .enumerate()
        .filter(|(_, l)| l.contains('=') && !l.trim_start().starts_with('#'))
        .map(|(i, _)| i)
        .collect();
    let at = *values.get(line % values.len().max(1))?;
    let mut out: Vec<String> = lines.iter().map(|l| (*l).to_owned()).collect();
    if how == VALUES.len() {
        out.remove(at);
    } else {
        let key = out[at].split('=').next().unwrap_or_default().to_owned();
        let old = out[at][key.len() + 1..].trim().to_owned();
        out[at] = if old.starts_with('[') && !old.starts_with("[[") && how.is_multiple_of(2) {
            // An array: one element spoiled.
            let inner = old.trim_start_matches('[').trim_end_matches(']');
            let mut items: Vec<&str> = inner.split(',').collect();
            let k = line % items.len().max(1);
            if let Some(item) = items.get_mut(k) {
                *item = VALUES[how];
            }
            format!("{key}= [{}]", items.join(","))
        } else {
            format!("{key}= {}", VALUES[how])
        };
    }
    Some(out.join("\n"))
}

/// Serves a model that validated: every method, with the bounce, on a simulated flight of its ball,
/// point by point. No panic, and every number of every prediction finite. `what` names the spoiling.
fn serve(ball: &str, model: &SeedModel, what: &str) -> Result<(), String> {
    let points = flight(ball);
    let bounce = bounce_setup(None, None, None, None, model)
        .map_err(|e| format!("{ball}, {what}: a validated model has no bounce setup: {e}"))?;
    for method in [
        Method::Auto,
        Method::SeedMlp,
        Method::SeedFit,
        Method::Physics,
        Method::Parabola,
    ] {
        let opts = PredictOptions {
            method,
            landing_z: model.default_landing_z,
            ..PredictOptions::default()
        };
        let mut warm = WarmStart::default();
        // A height on the rise (after the bounce where there is one), the plane halfway along the
        // flight, both ways.
        let mid = points[points.len() / 2];
        let planes = vec![
            InterceptPlane::new(
                Vector3::new(0.0, 0.0, 0.25),
                Vector3::z(),
                false,
                Phase::Any,
            )
            .map_err(|e| e.to_string())?,
            InterceptPlane::new(
                Vector3::new(mid.x, mid.y, mid.z),
                Vector3::new(1.0, 0.3, 0.0),
                true,
                Phase::BeforeBounce,
            )
            .map_err(|e| e.to_string())?,
        ];
        for n in (1..=points.len()).step_by(9) {
            let mut out = Prediction::default();
            let mut continuation = Continuation::default();
            let mut intercepts = Intercepts::new(planes.clone());
            let r = predict_with_bounce(
                model,
                &points[..n],
                &opts,
                &bounce,
                &mut warm,
                &mut out,
                &mut continuation,
                &mut intercepts,
            );
            if let Err(e) = &r
                && e.to_string().contains("panicked")
            {
                return Err(format!("{ball}, {what}, {method:?}, {n} points: {e}"));
            }
            if r.is_ok() {
                let debug = format!("{out:?} {continuation:?} {intercepts:?}");
                if balltraj_tests::non_finite_in(&debug) {
                    return Err(format!(
                        "{ball}, {what}, {method:?}, {n} points: a non-finite number in {debug}"
                    ));
                }
            }
        }
    }
    Ok(())
}

fn run(model_ix: usize, line: usize, how: usize) -> Result<(), String> {
    let (ball, toml, weights) = &model_files()[model_ix % model_files().len()];
    let Some(text) = spoil(toml, line, how) else {
        return Ok(());
    };
    let loaded = catch_unwind(AssertUnwindSafe(|| SeedModel::from_parts(&text, weights)))
        .map_err(|_| format!("{ball}: loading panicked on line {line} spoiled by {how}"))?;
    let model = match loaded {
        Ok(m) => m,
        Err(e) => {
            if std::env::var_os("BALLTRAJ_FUZZ_VERBOSE").is_some() {
                eprintln!("{ball}: refused: {e}");
            }
            return Ok(());
        }
    };
    if std::env::var_os("BALLTRAJ_FUZZ_VERBOSE").is_some() {
        eprintln!(
            "{ball}: served with line {line} spoiled by {:?}",
            VALUES.get(how)
        );
    }
    serve(
        ball,
        &model,
        &format!("line {line} spoiled by {:?}", VALUES.get(how)),
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: balltraj_tests::fuzz_cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn a_spoiled_model_file_is_refused_or_served_safely(
        model_ix in 0usize..64,
        line in 0usize..10_000,
        how in 0usize..=VALUES.len(),
    ) {
        if let Err(e) = run(model_ix, line, how) {
            prop_assert!(false, "{}", e);
        }
    }
}

const WEIGHT_VALUES: [f64; 10] = [
    0.0,
    -1.0,
    1e300,
    -1e300,
    1e-300,
    1e6,
    -1e6,
    1e150,
    f64::NAN,
    f64::INFINITY,
];

/// The ways `weights.safetensors` is spoiled beyond one value replaced: cut short, one byte
/// inverted, one tensor left out, one tensor stored as F32, one tensor's shape transposed, one
/// tensor a row short (another architecture's file).
const WEIGHT_SPOILS: usize = WEIGHT_VALUES.len() + 6;

/// `bytes` (a shipped `weights.safetensors`) spoiled by `how` at `tensor` / `at`.
fn spoil_weights(bytes: &[u8], tensor: usize, at: usize, how: usize) -> Vec<u8> {
    use safetensors::{Dtype, SafeTensors, tensor::TensorView};
    let cut = WEIGHT_VALUES.len();
    if how == cut {
        return bytes[..at % bytes.len()].to_vec();
    }
    if how == cut + 1 {
        let mut out = bytes.to_vec();
        out[at % bytes.len()] ^= 0xFF;
        return out;
    }
    let st = SafeTensors::deserialize(bytes).expect("the shipped weights load");
    let mut names: Vec<String> = st.names().into_iter().map(str::to_owned).collect();
    names.sort();
    let chosen = tensor % names.len();
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (i, name) in names.iter().enumerate() {
        let view = st.tensor(name).expect("listed tensor");
        let mut shape = view.shape().to_vec();
        let mut dtype = view.dtype();
        let mut data = view.data().to_vec();
        if i == chosen {
            match how {
                h if h < cut => {
                    let k = at % (data.len() / 8);
                    data[8 * k..8 * k + 8].copy_from_slice(&WEIGHT_VALUES[h].to_le_bytes());
                }
                h if h == cut + 2 => continue,
                h if h == cut + 3 => {
                    dtype = Dtype::F32;
                    data = data
                        .chunks_exact(8)
                        .flat_map(|c| {
                            let v = f64::from_le_bytes(c.try_into().expect("8 bytes"));
                            (v as f32).to_le_bytes()
                        })
                        .collect();
                }
                h if h == cut + 4 => shape.reverse(),
                _ => {
                    let row = data.len() / shape[0];
                    shape[0] -= 1;
                    data.truncate(data.len() - row);
                }
            }
        }
        tensors.push((name.clone(), dtype, shape, data));
    }
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(name, dtype, shape, data)| {
            let view = TensorView::new(*dtype, shape.clone(), data).expect("a consistent tensor");
            (name.clone(), view)
        })
        .collect();
    safetensors::serialize(views, None).expect("serializes")
}

fn run_weights(model_ix: usize, tensor: usize, at: usize, how: usize) -> Result<(), String> {
    let (ball, toml, weights) = &shipped()[model_ix % shipped().len()];
    let spoiled = spoil_weights(weights, tensor, at, how);
    let what = format!(
        "weights spoiled by {} (tensor {tensor}, at {at})",
        WEIGHT_VALUES
            .get(how)
            .map_or_else(|| format!("way {how}"), |v| format!("{v:e}"))
    );
    let loaded = catch_unwind(AssertUnwindSafe(|| SeedModel::from_parts(toml, &spoiled)))
        .map_err(|_| format!("{ball}: loading panicked with {what}"))?;
    match loaded {
        Ok(model) => {
            if std::env::var_os("BALLTRAJ_FUZZ_VERBOSE").is_some() {
                eprintln!("{ball}: served with {what}");
            }
            serve(ball, &model, &what)
        }
        Err(e) => {
            if std::env::var_os("BALLTRAJ_FUZZ_VERBOSE").is_some() {
                eprintln!("{ball}: refused {what}: {e}");
            }
            Ok(())
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: balltraj_tests::fuzz_cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn spoiled_weights_are_refused_or_served_safely(
        model_ix in 0usize..64,
        tensor in 0usize..64,
        at in 0usize..1_000_000,
        how in 0usize..WEIGHT_SPOILS,
    ) {
        if let Err(e) = run_weights(model_ix, tensor, at, how) {
            prop_assert!(false, "{}", e);
        }
    }
}
