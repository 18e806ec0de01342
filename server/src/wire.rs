//! Conversions between the wire types (`balltraj_proto::v1`) and the predictor's plain types.
//! Validation that needs no session state (finiteness, option ranges) lives here too, so that the
//! Track stream and the one-shot Predict call judge a request the same way.
use balltraj_predictor::model::SeedModel;
use balltraj_predictor::{Method, PredictOptions, Prediction, PredictionStatus};
use balltraj_proto::v1;

use crate::config::sample_count;
use crate::registry::LoadedModel;
use crate::session::SessionError;

/// A wire point as a predictor point, refusing NaN and infinities.
pub fn point_from_wire(p: &v1::Point) -> Result<balltraj_predictor::Point, SessionError> {
    for (field, value) in [("t", p.t), ("x", p.x), ("y", p.y), ("z", p.z)] {
        if !value.is_finite() {
            return Err(SessionError::NonFinite { field, value });
        }
    }
    Ok(balltraj_predictor::Point::new(p.t, p.x, p.y, p.z))
}

/// Server-side defaults and bounds of prediction options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OptionDefaults {
    pub step: f64,
    pub horizon: f64,
    pub max_samples: usize,
}

/// The options of a trajectory (or a Predict call) from its wire fields, with defaults filled in.
pub fn options_from_wire(
    options: Option<&v1::PredictionOptions>,
    landing_z: Option<f64>,
    model: &SeedModel,
    defaults: &OptionDefaults,
) -> Result<PredictOptions, SessionError> {
    let landing_z = landing_z.unwrap_or(model.default_landing_z);
    if !landing_z.is_finite() {
        return Err(SessionError::NonFinite {
            field: "landing_z",
            value: landing_z,
        });
    }
    let step = options.and_then(|o| o.step_s).unwrap_or(defaults.step);
    let horizon = options
        .and_then(|o| o.horizon_s)
        .unwrap_or(defaults.horizon);
    for (field, value) in [("options.step_s", step), ("options.horizon_s", horizon)] {
        if !(value.is_finite() && value > 0.0) {
            return Err(SessionError::NonFinite { field, value });
        }
    }
    let samples = sample_count(horizon, step);
    if samples > defaults.max_samples {
        return Err(SessionError::InvalidArgument(format!(
            "options ask for {samples} samples (horizon {horizon} s / step {step} s), more than the server's --max-samples {}",
            defaults.max_samples
        )));
    }
    let raw_method = options.map_or(0, |o| o.method);
    let method = match v1::Method::try_from(raw_method) {
        Ok(v1::Method::Unspecified | v1::Method::SeedMlp) => Method::SeedMlp,
        Ok(v1::Method::SeedFit) => Method::SeedFit,
        Ok(v1::Method::Physics) => Method::Physics,
        Err(_) => {
            return Err(SessionError::InvalidArgument(format!(
                "unknown method {raw_method}"
            )));
        }
    };
    Ok(PredictOptions {
        method,
        landing_z,
        step,
        horizon,
    })
}

fn wire_point(p: &balltraj_predictor::Point) -> v1::Point {
    v1::Point {
        t: p.t,
        x: p.x,
        y: p.y,
        z: p.z,
    }
}

/// A predictor prediction as a wire prediction.
pub fn prediction_to_wire(
    p: &Prediction,
    model: &SeedModel,
    opts: &PredictOptions,
    compute_us: u32,
) -> v1::Prediction {
    let status = match p.status {
        PredictionStatus::Ok => v1::PredictionStatus::Ok,
        PredictionStatus::WarmingUp => v1::PredictionStatus::WarmingUp,
        PredictionStatus::NotConverged => v1::PredictionStatus::NotConverged,
    };
    let c = &p.constants;
    v1::Prediction {
        status: status as i32,
        points_used: u32::try_from(p.points_used).unwrap_or(u32::MAX),
        samples: p.samples.iter().map(wire_point).collect(),
        landing: p.landing.as_ref().map(|l| v1::Landing {
            point: Some(wire_point(&l.point)),
            time_to_landing_s: l.time_to_landing,
        }),
        method: p.method.as_str().to_owned(),
        ball_type: model.ball_type.clone(),
        model_version: model.version.clone(),
        constants: Some(v1::FittedConstants {
            c_x1: c.c_x1,
            c_x2: c.c_x2,
            c_x3: c.c_x3,
            c_y1: c.c_y1,
            c_y2: c.c_y2,
            c_y3: c.c_y3,
            c_y4: c.c_y4,
            c_z1: c.c_z1,
            c_z2: c.c_z2,
            c_z3: c.c_z3,
            c_z4: c.c_z4,
            heading_rad: c.heading,
            correction_iterations: c.correction_iterations,
            fit_rms_m: c.fit_rms,
        }),
        compute_us,
        landing_z: opts.landing_z,
        step_s: opts.step,
        point_rejected: false,
        rejection_reason: String::new(),
        clock_period_s: 0.0,
    }
}

/// What ListModels and Reload report about one loaded model.
pub fn model_info(loaded: &LoadedModel, is_default: bool) -> v1::ModelInfo {
    let m = &loaded.model;
    let mut layers: Vec<u32> = Vec::with_capacity(m.mlp.weights.len() + 1);
    if let Some(first) = m.mlp.weights.first() {
        layers.push(u32::try_from(first.ncols()).unwrap_or(u32::MAX));
    }
    layers.extend(
        m.mlp
            .weights
            .iter()
            .map(|w| u32::try_from(w.nrows()).unwrap_or(u32::MAX)),
    );
    v1::ModelInfo {
        ball_type: m.ball_type.clone(),
        version: m.version.clone(),
        is_default,
        c_y2: m.constants.c_y2,
        c_z3: m.constants.c_z3,
        default_landing_z: m.default_landing_z,
        layers,
        trained_on: m.provenance.trained_on.clone(),
        created: m.provenance.created.clone(),
        notes: m.provenance.notes.clone(),
        path: loaded.dir.display().to_string(),
    }
}

/// Microseconds of a duration, saturating.
pub fn micros(d: std::time::Duration) -> u32 {
    u32::try_from(d.as_micros()).unwrap_or(u32::MAX)
}
