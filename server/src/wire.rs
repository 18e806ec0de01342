//! Conversions between the wire types (`balltraj_proto::v1`) and the predictor's plain types.
//! Validation that needs no session state (finiteness, option ranges) lives here too, so that the
//! Track stream and the one-shot Predict call judge a request the same way.
use balltraj_predictor::bounce_predict::TablePlane;
use balltraj_predictor::intercept::{
    Intercept, InterceptError, InterceptPlane, Intercepts, MAX_INTERCEPT_PLANES, Phase,
};
use balltraj_predictor::model::{ELLIPSE_LEVELS, SeedModel};
use balltraj_predictor::rebound::{
    BounceContact, Continuation, ReboundUncertainty, validate_surface,
};
use balltraj_predictor::{Method, PredictOptions, Prediction, PredictionStatus};
use balltraj_proto::v1;
use nalgebra::Vector3;
use prost::bytes::BytesMut;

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

/// A wire surface as a plane, refusing non-finite values (NON_FINITE) and planes tilted more than 45
/// degrees or out of range (INVALID_ARGUMENT).
pub fn surface_from_wire(s: &v1::Surface) -> Result<TablePlane, SessionError> {
    let plane = TablePlane {
        a: s.z0,
        b: s.slope_x,
        c: s.slope_y,
    };
    match validate_surface(&plane) {
        Ok(()) => Ok(plane),
        Err(balltraj_predictor::rebound::SurfaceError::NonFinite { field, value }) => {
            Err(SessionError::NonFinite {
                field: match field {
                    "z0" => "surface.z0",
                    "slope_x" => "surface.slope_x",
                    _ => "surface.slope_y",
                },
                value,
            })
        }
        Err(e) => Err(SessionError::InvalidArgument(e.to_string())),
    }
}

/// Whether a trajectory's predictions go through the bounce: `options.bounce` when set (true for a
/// model without a bounce model is refused), else on exactly when the model has one.
pub fn bounce_from_wire(
    options: Option<&v1::PredictionOptions>,
    model: &SeedModel,
) -> Result<Option<balltraj_predictor::model::BounceParams>, SessionError> {
    match options.and_then(|o| o.bounce) {
        Some(false) => Ok(None),
        Some(true) if model.bounce.is_none() => Err(SessionError::InvalidArgument(format!(
            "options.bounce is true but model {}/{} has no bounce model ([bounce] in its model.toml)",
            model.ball_type, model.version
        ))),
        _ => Ok(model.bounce),
    }
}

/// The planes a trajectory (or a Predict call) asks to intercept (`options.intercepts`), validated:
/// at most [`MAX_INTERCEPT_PLANES`], each with a finite point and a finite normal of some length
/// (NON_FINITE, INVALID_ARGUMENT), a known phase, and no plane asking for the flight after the
/// bounce where `bounce_on` is false.
pub fn intercepts_from_wire(
    options: Option<&v1::PredictionOptions>,
    bounce_on: bool,
) -> Result<Vec<InterceptPlane>, SessionError> {
    let planes = options.map_or(&[][..], |o| o.intercepts.as_slice());
    if planes.len() > MAX_INTERCEPT_PLANES {
        return Err(SessionError::InvalidArgument(format!(
            "options.intercepts has {} planes, more than {MAX_INTERCEPT_PLANES}",
            planes.len()
        )));
    }
    planes
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let vector = |v: Option<&v1::Vector3>, field: &str| {
                v.map(|v| Vector3::new(v.x, v.y, v.z)).ok_or_else(|| {
                    SessionError::InvalidArgument(format!(
                        "options.intercepts[{i}] has no {field}"
                    ))
                })
            };
            let point = vector(p.point.as_ref(), "point")?;
            let normal = vector(p.normal.as_ref(), "normal")?;
            let phase = match v1::InterceptPhase::try_from(p.phase) {
                Ok(v1::InterceptPhase::Any) => Phase::Any,
                Ok(v1::InterceptPhase::BeforeBounce) => Phase::BeforeBounce,
                Ok(v1::InterceptPhase::AfterBounce) if bounce_on => Phase::AfterBounce,
                Ok(v1::InterceptPhase::AfterBounce) => {
                    return Err(SessionError::InvalidArgument(format!(
                        "options.intercepts[{i}] asks for the flight after the bounce, but the bounce is off for this trajectory (options.bounce, or a model without [bounce])"
                    )));
                }
                Err(_) => {
                    return Err(SessionError::InvalidArgument(format!(
                        "options.intercepts[{i}] has an unknown phase {}",
                        p.phase
                    )));
                }
            };
            InterceptPlane::new(point, normal, p.either_way, phase).map_err(|e| match e {
                InterceptError::NonFinite { field, x, y, z } => SessionError::NonFinite {
                    field: if field == "point" {
                        "options.intercepts.point"
                    } else {
                        "options.intercepts.normal"
                    },
                    value: [x, y, z]
                        .into_iter()
                        .find(|v| !v.is_finite())
                        .unwrap_or(f64::NAN),
                },
                other => SessionError::InvalidArgument(format!("options.intercepts[{i}]: {other}")),
            })
        })
        .collect()
}

fn wire_surface(p: &TablePlane) -> v1::Surface {
    v1::Surface {
        z0: p.a,
        slope_x: p.b,
        slope_y: p.c,
    }
}

fn wire_vector(v: &Vector3<f64>) -> v1::Vector3 {
    v1::Vector3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

/// Server-side defaults and bounds of prediction options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OptionDefaults {
    /// For METHOD_UNSPECIFIED.
    pub method: Method,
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
        Ok(v1::Method::Unspecified) => defaults.method,
        Ok(v1::Method::Auto) => Method::Auto,
        Ok(v1::Method::SeedMlp) => Method::SeedMlp,
        Ok(v1::Method::SeedFit) => Method::SeedFit,
        Ok(v1::Method::Physics) => Method::Physics,
        Ok(v1::Method::Parabola) => Method::Parabola,
        Err(_) => {
            return Err(SessionError::InvalidArgument(format!(
                "unknown method {raw_method}"
            )));
        }
    };
    // A model without the seed network (built from the ball's physics alone) cannot run seed: asked
    // for, that is refused; as the server's default, auto (its best method) serves instead.
    let method = if model.serves(method) {
        method
    } else if raw_method == v1::Method::Unspecified as i32 {
        Method::Auto
    } else {
        return Err(SessionError::InvalidArgument(model.no_seed_network()));
    };
    Ok(PredictOptions {
        method,
        landing_z,
        step,
        horizon,
        ..PredictOptions::default()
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

/// A predictor prediction (and its continuation through the bounce) as a wire prediction.
pub fn prediction_to_wire(
    p: &Prediction,
    bounce: &Continuation,
    intercepts: &Intercepts,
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
            uncertainty: l.uncertainty.map(|u| v1::LandingUncertainty {
                cov_xx_m2: u.cov_xy[0],
                cov_xy_m2: u.cov_xy[1],
                cov_yy_m2: u.cov_xy[2],
                time_std_s: u.time_std,
            }),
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
        bounce_samples: bounce.samples.iter().map(wire_point).collect(),
        second_landing: bounce.second_landing.as_ref().map(|l| v1::Landing {
            point: Some(wire_point(&l.point)),
            time_to_landing_s: l.time_to_landing,
            uncertainty: l.uncertainty.map(|u| v1::LandingUncertainty {
                cov_xx_m2: u.cov_xy[0],
                cov_xy_m2: u.cov_xy[1],
                cov_yy_m2: u.cov_xy[2],
                time_std_s: u.time_std,
            }),
        }),
        bounce: bounce.contact.as_ref().map(|c| v1::BounceContact {
            point: Some(wire_point(&c.point)),
            velocity_in: Some(wire_vector(&c.vel_in)),
            velocity_out: Some(wire_vector(&c.vel_out)),
            spin_in: Some(wire_vector(&c.spin_in)),
            spin_out: Some(wire_vector(&c.spin_out)),
            source: c.source.as_str().to_owned(),
            surface: Some(wire_surface(&c.plane)),
            uncertainty: c.uncertainty.as_ref().map(|u| v1::ReboundUncertainty {
                cov: u.cov.to_vec(),
                time_scale: u.time_scale,
            }),
        }),
        intercepts: intercepts
            .found
            .iter()
            .map(|i| {
                i.as_ref()
                    .map_or_else(v1::Intercept::default, wire_intercept)
            })
            .collect(),
        // All of them, unless the caller knows of a flight change (it sets this with the other
        // fields of the input conditioner).
        segment_points: u32::try_from(p.points_used).unwrap_or(u32::MAX),
        points_waiting: 0,
        carried_through_bounce: false,
    }
}

fn wire_intercept(i: &Intercept) -> v1::Intercept {
    v1::Intercept {
        point: Some(wire_point(&i.point)),
        time_to_intercept_s: i.time_to_intercept,
        velocity: Some(wire_vector(&i.velocity)),
        after_bounce: i.after_bounce,
        uncertainty: i.uncertainty.map(|u| v1::InterceptUncertainty {
            cov: u.cov.to_vec(),
            time_std_s: u.time_std,
        }),
    }
}

/// What ListModels and Reload report about one loaded model.
pub fn model_info(loaded: &LoadedModel, is_default: bool) -> v1::ModelInfo {
    let m = &loaded.model;
    // No layers for a model without the seed network.
    let layers: Vec<u32> = m.net.as_ref().map_or_else(Vec::new, |n| {
        n.mlp
            .widths()
            .into_iter()
            .map(|w| u32::try_from(w).unwrap_or(u32::MAX))
            .collect()
    });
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
        has_bounce: m.bounce.is_some(),
        has_mlp: m.net.is_some(),
        surface_kinds: m.surfaces.keys().cloned().collect(),
        ellipse_levels: {
            let (before, measured) = m.physics.ellipse_mahalanobis2_for(false);
            let (after, measured_after_bounce) = m.physics.ellipse_mahalanobis2_for(true);
            let carried_table = m.bounce.and_then(|b| b.rebound_ellipse_mahalanobis2);
            let carried = carried_table
                .unwrap_or_else(balltraj_predictor::model::gaussian_ellipse_mahalanobis2);
            let (time_before, time_measured) = m.physics.time_half_widths_for(false);
            let (time_after, time_measured_after_bounce) = m.physics.time_half_widths_for(true);
            ELLIPSE_LEVELS
                .iter()
                .enumerate()
                .map(|(i, &level)| v1::EllipseLevel {
                    level,
                    mahalanobis2: before[i],
                    mahalanobis2_after_bounce: after[i],
                    measured,
                    measured_after_bounce,
                    mahalanobis2_carried: carried[i],
                    measured_carried: carried_table.is_some(),
                    time_half_width: time_before[i],
                    time_half_width_after_bounce: time_after[i],
                    time_measured,
                    time_measured_after_bounce,
                })
                .collect()
        },
        default_surface: m
            .bounce
            .and_then(|b| b.surface)
            .map(|s| wire_surface(&s.plane())),
    }
}

/// Microseconds of a duration, saturating.
pub fn micros(d: std::time::Duration) -> u32 {
    u32::try_from(d.as_micros()).unwrap_or(u32::MAX)
}

/// The prediction fields of issue 6's robust input (outlier rejection, fitted frame clock), given to
/// [`encode_prediction_response`]; the default is "not rejected, raw timestamps".
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RobustFields<'a> {
    pub point_rejected: bool,
    pub rejection_reason: &'a str,
    pub clock_period_s: f64,
    /// `Prediction.segment_points`: the accepted points since the trajectory's latest flight
    /// change the prediction is fitted to (0: not given, as in an error's absence of a
    /// prediction).
    pub segment_points: u32,
    /// `Prediction.points_waiting`: the latest points waiting out of the fit next to a contact.
    pub points_waiting: u32,
    /// `Prediction.carried_through_bounce`: the answer is the flight the prediction before the
    /// bounce carried through it.
    pub carried_through_bounce: bool,
}

/// Appends one `TrackResponse` carrying a prediction to `out`, byte for byte what prost writes for
/// `TrackResponse { court_id, trajectory_id, seq, result: Prediction(prediction_to_wire(..)) }`
/// (the test `hand_encoding_is_prosts` checks), without building the message: no samples `Vec`, no
/// `String` per response. This is the Track stream's per-point path; keep it in step with
/// [`prediction_to_wire`] and the proto (fields in tag order, proto3 defaults skipped). False: the
/// hand-written sizes and writes disagreed (a bug) and prost encoded the response instead.
#[allow(clippy::too_many_arguments)]
pub fn encode_prediction_response(
    out: &mut BytesMut,
    court_id: &str,
    trajectory_id: &str,
    seq: u64,
    p: &Prediction,
    bounce: &Continuation,
    intercepts: &Intercepts,
    model: &SeedModel,
    opts: &PredictOptions,
    compute_us: u32,
    robust: RobustFields<'_>,
) -> bool {
    let status = match p.status {
        PredictionStatus::Ok => v1::PredictionStatus::Ok,
        PredictionStatus::WarmingUp => v1::PredictionStatus::WarmingUp,
        PredictionStatus::NotConverged => v1::PredictionStatus::NotConverged,
    } as i32 as u64;
    let points_used = u64::from(u32::try_from(p.points_used).unwrap_or(u32::MAX));
    let method = p.method.as_str();
    let c = &p.constants;
    let constants = [
        (1, c.c_x1),
        (2, c.c_x2),
        (3, c.c_x3),
        (4, c.c_y1),
        (5, c.c_y2),
        (6, c.c_y3),
        (7, c.c_y4),
        (8, c.c_z1),
        (9, c.c_z2),
        (10, c.c_z3),
        (11, c.c_z4),
        (12, c.heading),
    ];
    let constants_len = constants.iter().map(|&(_, v)| double_len(v)).sum::<usize>()
        + varint_field_len(u64::from(c.correction_iterations))
        + double_len(c.fit_rms);
    let landing_len = p.landing.as_ref().map(landing_body_len);
    let samples_len: usize = p.samples.iter().map(|s| message_len(point_len(s))).sum();
    let bounce_samples_len: usize = bounce
        .samples
        .iter()
        .map(|s| message_len(point_len(s)))
        .sum();
    let second_landing_len = bounce.second_landing.as_ref().map(landing_body_len);
    let contact_len = bounce.contact.as_ref().map(contact_len);
    let prediction_len = varint_field_len(status)
        + varint_field_len(points_used)
        + samples_len
        + landing_len.map_or(0, message_len)
        + str_len(method)
        + str_len(&model.ball_type)
        + str_len(&model.version)
        + message_len(constants_len)
        + varint_field_len(u64::from(compute_us))
        + double_len(opts.landing_z)
        + double_len(opts.step)
        + usize::from(robust.point_rejected) * 2
        + str_len(robust.rejection_reason)
        + double_len(robust.clock_period_s)
        + varint_field_len_at(19, u64::from(robust.segment_points))
        + varint_field_len_at(20, u64::from(robust.points_waiting))
        + varint_field_len_at(21, u64::from(robust.carried_through_bounce))
        + bounce_samples_len
        + second_landing_len.map_or(0, |l| message_len_at(16, l))
        + contact_len.map_or(0, |l| message_len_at(17, l))
        + intercepts
            .found
            .iter()
            .map(|i| message_len_at(18, intercept_len(i.as_ref())))
            .sum::<usize>();
    let total = str_len(court_id)
        + str_len(trajectory_id)
        + varint_field_len(seq)
        + message_len(prediction_len);
    let start = out.len();
    out.resize(start + total, 0);
    let Some(buf) = out.get_mut(start..) else {
        return false;
    };
    let mut w = Writer {
        buf,
        at: 0,
        overflowed: false,
    };
    w.str(1, court_id);
    w.str(2, trajectory_id);
    w.varint_field(3, seq);
    w.message_header(4, prediction_len);
    w.varint_field(1, status);
    w.varint_field(2, points_used);
    for s in &p.samples {
        w.point(3, s);
    }
    if let (Some(l), Some(len)) = (&p.landing, landing_len) {
        w.message_header(4, len);
        w.landing_body(l);
    }
    w.str(5, method);
    w.str(6, &model.ball_type);
    w.str(7, &model.version);
    w.message_header(8, constants_len);
    for (field, v) in constants {
        w.double(field, v);
    }
    w.varint_field(13, u64::from(c.correction_iterations));
    w.double(14, c.fit_rms);
    w.varint_field(9, u64::from(compute_us));
    w.double(10, opts.landing_z);
    w.double(11, opts.step);
    w.varint_field(12, u64::from(robust.point_rejected));
    w.str(13, robust.rejection_reason);
    w.double(14, robust.clock_period_s);
    for s in &bounce.samples {
        w.point(15, s);
    }
    if let (Some(l), Some(len)) = (&bounce.second_landing, second_landing_len) {
        w.message_header_at(16, len);
        w.landing_body(l);
    }
    if let (Some(c), Some(len)) = (&bounce.contact, contact_len) {
        w.message_header_at(17, len);
        w.point(1, &c.point);
        for (field, v) in [
            (2, &c.vel_in),
            (3, &c.vel_out),
            (4, &c.spin_in),
            (5, &c.spin_out),
        ] {
            w.message_header(field, vector_len(v));
            w.double(1, v.x);
            w.double(2, v.y);
            w.double(3, v.z);
        }
        w.str(6, c.source.as_str());
        w.message_header(7, plane_len(&c.plane));
        w.double(1, c.plane.a);
        w.double(2, c.plane.b);
        w.double(3, c.plane.c);
        if let Some(u) = &c.uncertainty {
            w.message_header(8, rebound_uncertainty_len(u));
            w.message_header(1, 8 * u.cov.len());
            for v in &u.cov {
                w.put(&v.to_le_bytes());
            }
            w.double(2, u.time_scale);
        }
    }
    for i in &intercepts.found {
        w.message_header_at(18, intercept_len(i.as_ref()));
        if let Some(i) = i {
            w.point(1, &i.point);
            w.double(2, i.time_to_intercept);
            w.message_header(3, vector_len(&i.velocity));
            w.double(1, i.velocity.x);
            w.double(2, i.velocity.y);
            w.double(3, i.velocity.z);
            w.varint_field(4, u64::from(i.after_bounce));
            if let Some(u) = &i.uncertainty {
                w.message_header(5, intercept_uncertainty_len(u));
                w.message_header(1, 8 * u.cov.len());
                for v in &u.cov {
                    w.put(&v.to_le_bytes());
                }
                w.double(2, u.time_std);
            }
        }
    }
    w.varint_field_at(19, u64::from(robust.segment_points));
    w.varint_field_at(20, u64::from(robust.points_waiting));
    w.varint_field_at(21, u64::from(robust.carried_through_bounce));
    let written = !w.overflowed && w.at == total;
    if !written {
        // The sizes above disagree with the writes (a bug, which the tests would catch): answer
        // correctly through prost instead of sending a corrupt message.
        out.truncate(start);
        let mut wire = prediction_to_wire(p, bounce, intercepts, model, opts, compute_us);
        wire.point_rejected = robust.point_rejected;
        wire.rejection_reason = robust.rejection_reason.to_owned();
        wire.clock_period_s = robust.clock_period_s;
        wire.segment_points = robust.segment_points;
        wire.points_waiting = robust.points_waiting;
        wire.carried_through_bounce = robust.carried_through_bounce;
        let response = v1::TrackResponse {
            court_id: court_id.to_owned(),
            trajectory_id: trajectory_id.to_owned(),
            seq,
            result: Some(v1::track_response::Result::Prediction(wire)),
        };
        // A BytesMut grows as needed, so encoding cannot run out of room.
        let _ = prost::Message::encode(&response, out);
    }
    written
}

// Proto3 wire format: what prost's generated code writes. Fields 1..=15 have one-byte keys (the
// `*_len` helpers below assume them); `message_len_at` / `message_header_at` take any field number.
const VARINT: u8 = 0;
const FIXED64: u8 = 1;
const LEN: u8 = 2;

fn key(field: u8, wire_type: u8) -> u8 {
    (field << 3) | wire_type
}

fn varint_len(v: u64) -> usize {
    prost::encoding::encoded_len_varint(v)
}

/// A proto3 scalar equal to its default is not written (prost compares doubles with `!= 0.0`, so
/// -0.0 is skipped too).
fn double_len(v: f64) -> usize {
    if v != 0.0 { 9 } else { 0 }
}

fn varint_field_len(v: u64) -> usize {
    if v != 0 { 1 + varint_len(v) } else { 0 }
}

/// A varint field of any field number (two-byte keys from field 16).
fn varint_field_len_at(field: u32, v: u64) -> usize {
    if v != 0 {
        varint_len(u64::from(field) << 3) + varint_len(v)
    } else {
        0
    }
}

fn str_len(s: &str) -> usize {
    if s.is_empty() {
        0
    } else {
        1 + varint_len(s.len() as u64) + s.len()
    }
}

/// Key, length and body of a present (Some) nested message, written even when its body is empty.
fn message_len(body: usize) -> usize {
    1 + varint_len(body as u64) + body
}

fn point_len(p: &balltraj_predictor::Point) -> usize {
    double_len(p.t) + double_len(p.x) + double_len(p.y) + double_len(p.z)
}

/// Key (of any field number), length and body of a present nested message.
fn message_len_at(field: u32, body: usize) -> usize {
    varint_len(u64::from(field) << 3) + varint_len(body as u64) + body
}

fn vector_len(v: &Vector3<f64>) -> usize {
    double_len(v.x) + double_len(v.y) + double_len(v.z)
}

fn plane_len(p: &TablePlane) -> usize {
    double_len(p.a) + double_len(p.b) + double_len(p.c)
}

/// Body of a `BounceContact`.
fn contact_len(c: &BounceContact) -> usize {
    message_len(point_len(&c.point))
        + [&c.vel_in, &c.vel_out, &c.spin_in, &c.spin_out]
            .iter()
            .map(|v| message_len(vector_len(v)))
            .sum::<usize>()
        + str_len(c.source.as_str())
        + message_len(plane_len(&c.plane))
        + c.uncertainty
            .as_ref()
            .map_or(0, |u| message_len(rebound_uncertainty_len(u)))
}

/// The packed `cov` field of a `ReboundUncertainty` (prost writes every value of a non-empty
/// packed field, zeros too) and its `time_scale`.
fn rebound_uncertainty_len(u: &ReboundUncertainty) -> usize {
    message_len(8 * u.cov.len()) + double_len(u.time_scale)
}

/// Body of an `Intercept` (an empty one where the plane is not crossed).
fn intercept_len(i: Option<&Intercept>) -> usize {
    i.map_or(0, |i| {
        message_len(point_len(&i.point))
            + double_len(i.time_to_intercept)
            + message_len(vector_len(&i.velocity))
            + usize::from(i.after_bounce) * 2
            + i.uncertainty
                .as_ref()
                .map_or(0, |u| message_len(intercept_uncertainty_len(u)))
    })
}

/// Body of an `InterceptUncertainty`: the packed `cov` (every value written) and the time's std.
fn intercept_uncertainty_len(u: &balltraj_predictor::intercept::InterceptUncertainty) -> usize {
    message_len(8 * u.cov.len()) + double_len(u.time_std)
}

/// Writes into a slice sized in advance. A write past its end is dropped and remembered (a sizing
/// bug), never a panic.
struct Writer<'a> {
    buf: &'a mut [u8],
    at: usize,
    overflowed: bool,
}

impl Writer<'_> {
    fn put(&mut self, bytes: &[u8]) {
        match self.buf.get_mut(self.at..self.at + bytes.len()) {
            Some(dst) => {
                dst.copy_from_slice(bytes);
                self.at += bytes.len();
            }
            None => self.overflowed = true,
        }
    }

    fn varint(&mut self, mut v: u64) {
        let mut bytes = [0u8; 10];
        let mut n = 0;
        // A u64 takes at most 10 bytes, so `get_mut` always finds its slot.
        while let Some(slot) = bytes.get_mut(n) {
            n += 1;
            if v < 0x80 {
                *slot = v as u8;
                break;
            }
            *slot = (v as u8) | 0x80;
            v >>= 7;
        }
        self.put(&bytes[..n.min(10)]);
    }

    fn double(&mut self, field: u8, v: f64) {
        if v != 0.0 {
            let mut bytes = [key(field, FIXED64), 0, 0, 0, 0, 0, 0, 0, 0];
            bytes[1..].copy_from_slice(&v.to_le_bytes());
            self.put(&bytes);
        }
    }

    fn varint_field(&mut self, field: u8, v: u64) {
        if v != 0 {
            self.put(&[key(field, VARINT)]);
            self.varint(v);
        }
    }

    fn varint_field_at(&mut self, field: u32, v: u64) {
        if v != 0 {
            self.varint((u64::from(field) << 3) | u64::from(VARINT));
            self.varint(v);
        }
    }

    fn str(&mut self, field: u8, s: &str) {
        if !s.is_empty() {
            self.put(&[key(field, LEN)]);
            self.varint(s.len() as u64);
            self.put(s.as_bytes());
        }
    }

    fn message_header(&mut self, field: u8, len: usize) {
        self.put(&[key(field, LEN)]);
        self.varint(len as u64);
    }

    /// A nested message's key (any field number) and length.
    fn message_header_at(&mut self, field: u32, len: usize) {
        self.varint((u64::from(field) << 3) | u64::from(LEN));
        self.varint(len as u64);
    }

    fn point(&mut self, field: u8, p: &balltraj_predictor::Point) {
        self.message_header(field, point_len(p));
        self.double(1, p.t);
        self.double(2, p.x);
        self.double(3, p.y);
        self.double(4, p.z);
    }

    /// A `Landing`'s fields (its header written by the caller: [`landing_body_len`] long).
    fn landing_body(&mut self, l: &balltraj_predictor::Landing) {
        self.point(1, &l.point);
        self.double(2, l.time_to_landing);
        if let Some(u) = &l.uncertainty {
            self.message_header(3, uncertainty_len(u));
            self.double(1, u.cov_xy[0]);
            self.double(2, u.cov_xy[1]);
            self.double(3, u.cov_xy[2]);
            self.double(4, u.time_std);
        }
    }
}

fn uncertainty_len(u: &balltraj_predictor::LandingUncertainty) -> usize {
    u.cov_xy.iter().map(|&v| double_len(v)).sum::<usize>() + double_len(u.time_std)
}

/// The length of a `Landing` message's fields (the first landing and the second alike).
fn landing_body_len(l: &balltraj_predictor::Landing) -> usize {
    message_len(point_len(&l.point))
        + double_len(l.time_to_landing)
        + l.uncertainty
            .as_ref()
            .map_or(0, |u| message_len(uncertainty_len(u)))
}

#[cfg(test)]
mod tests {
    use balltraj_predictor::model::{BallConstants, Mlp, Normalisation};
    use balltraj_predictor::{FittedConstants, Landing, Point};
    use prost::Message;

    use super::*;

    fn model(version: &str) -> SeedModel {
        let constants = BallConstants {
            c_y2: -0.6,
            c_z3: -8.0,
        };
        let norm = Normalisation {
            mean: vec![0.0; 3],
            std: vec![1.0; 3],
        };
        let mut m = SeedModel::for_tests(
            "table_tennis",
            constants,
            norm,
            Mlp::constant_output(&[4], [0.0; 3]),
        );
        m.version = version.to_owned();
        m
    }

    /// What prost writes for the response `prediction_to_wire` builds.
    #[allow(clippy::too_many_arguments)]
    fn prost_bytes(
        court: &str,
        trajectory: &str,
        seq: u64,
        p: &Prediction,
        bounce: &Continuation,
        intercepts: &Intercepts,
        model: &SeedModel,
        opts: &PredictOptions,
        compute_us: u32,
        robust: RobustFields<'_>,
    ) -> Vec<u8> {
        let mut wire = prediction_to_wire(p, bounce, intercepts, model, opts, compute_us);
        wire.point_rejected = robust.point_rejected;
        wire.rejection_reason = robust.rejection_reason.to_owned();
        wire.clock_period_s = robust.clock_period_s;
        wire.segment_points = robust.segment_points;
        wire.points_waiting = robust.points_waiting;
        wire.carried_through_bounce = robust.carried_through_bounce;
        v1::TrackResponse {
            court_id: court.to_owned(),
            trajectory_id: trajectory.to_owned(),
            seq,
            result: Some(v1::track_response::Result::Prediction(wire)),
        }
        .encode_to_vec()
    }

    /// Court, trajectory, seq, prediction, model version, options, compute_us, robust fields.
    type Case<'a> = (
        &'a str,
        &'a str,
        u64,
        &'a Prediction,
        &'a str,
        &'a PredictOptions,
        u32,
        RobustFields<'a>,
    );

    #[test]
    fn hand_encoding_is_prosts() {
        let full = Prediction {
            status: PredictionStatus::NotConverged,
            method: Method::SeedFit,
            points_used: 300,
            // Zeros (skipped fields), negative zero, values of every sign; 400 samples make the
            // prediction's length a three-byte varint.
            samples: (0..400)
                .map(|i| {
                    let t = f64::from(i) * 0.005;
                    Point::new(t, if i % 3 == 0 { 0.0 } else { -t }, -0.0, 1.5 - t)
                })
                .collect(),
            landing: Some(Landing {
                point: Point::new(0.8, 1.0, 0.0, 0.0),
                time_to_landing: 0.3,
                // A zero (skipped) and a negative covariance term.
                uncertainty: Some(balltraj_predictor::LandingUncertainty {
                    cov_xy: [1e-4, -3e-5, 0.0],
                    time_std: 1.5e-3,
                }),
            }),
            constants: FittedConstants {
                c_x1: 1.0,
                c_x2: 0.0,
                c_y2: -0.6,
                c_z4: 7.0,
                heading: -3.1,
                correction_iterations: 200,
                fit_rms: 1e-3,
                ..FittedConstants::default()
            },
        };
        let warming = Prediction {
            status: PredictionStatus::WarmingUp,
            points_used: 2,
            ..Prediction::default()
        };
        let landing_at_origin = Prediction {
            status: PredictionStatus::Ok,
            points_used: 1,
            samples: vec![Point::new(0.0, 0.0, 0.0, 0.0)],
            landing: Some(Landing {
                point: Point::new(0.0, 0.0, 0.0, 0.0),
                time_to_landing: 0.0,
                uncertainty: None,
            }),
            ..Prediction::default()
        };
        let long_id = "c".repeat(200);
        let opts = PredictOptions::default();
        let zero_opts = PredictOptions {
            landing_z: 0.0,
            ..PredictOptions::default()
        };
        let rejected = RobustFields {
            point_rejected: true,
            rejection_reason: "far_from_flight 0.8 m > 0.2 m",
            clock_period_s: 1.0 / 220.0,
            // A two-byte key and a two-byte value.
            segment_points: 300,
            points_waiting: 2,
            carried_through_bounce: true,
        };
        let cases: [Case; 6] = [
            (
                "court",
                "t1",
                7,
                &full,
                "v3",
                &opts,
                1234,
                RobustFields::default(),
            ),
            (
                "court",
                "t1",
                0,
                &warming,
                "",
                &opts,
                0,
                RobustFields::default(),
            ),
            (
                &long_id,
                &long_id,
                u64::MAX,
                &full,
                "bench",
                &zero_opts,
                u32::MAX,
                rejected,
            ),
            (
                "c",
                "t",
                1,
                &landing_at_origin,
                "v1",
                &zero_opts,
                5,
                rejected,
            ),
            (
                "",
                "",
                0,
                &Prediction::default(),
                "",
                &zero_opts,
                0,
                RobustFields::default(),
            ),
            ("c", "t", 300, &warming, "v1", &opts, 17, rejected),
        ];
        // The bounce fields: none; a full continuation (a three-byte-varint sample list, zeros and
        // negative zero, fields 16 and 17 with two-byte keys); a contact with no rebound.
        let contact = BounceContact {
            point: Point::new(0.8, 1.0, 0.0, 0.0),
            vel_in: Vector3::new(1.5, -0.0, -3.0),
            vel_out: Vector3::new(1.2, 0.0, 2.7),
            spin_in: Vector3::new(0.0, 0.0, 0.0),
            spin_out: Vector3::new(-120.0, 3.5, 1e-9),
            source: balltraj_predictor::rebound::ContactSource::PhysicsFit,
            plane: TablePlane {
                a: 0.04,
                b: -0.042,
                c: 0.0,
            },
            // Zeros and negative zero inside the packed covariance are written too.
            uncertainty: Some(ReboundUncertainty {
                cov: std::array::from_fn(|i| match i % 5 {
                    0 => 0.0,
                    1 => -0.0,
                    _ => 1e-4 * i as f64,
                }),
                time_scale: 0.9,
            }),
        };
        let full_bounce = Continuation {
            contact: Some(contact),
            samples: (0..300)
                .map(|i| {
                    let t = 0.8 + f64::from(i) * 0.005;
                    Point::new(t, 1.0 + t, if i % 4 == 0 { -0.0 } else { 0.1 }, 0.5 - t)
                })
                .collect(),
            second_landing: Some(Landing {
                point: Point::new(2.3, 2.0, 0.0, 0.04),
                time_to_landing: 1.8,
                uncertainty: Some(balltraj_predictor::LandingUncertainty {
                    cov_xy: [4e-4, -0.0, 9e-4],
                    time_std: 0.012,
                }),
            }),
            ..Continuation::default()
        };
        let contact_only = Continuation {
            contact: Some(BounceContact {
                source: balltraj_predictor::rebound::ContactSource::Samples,
                plane: TablePlane::level(0.0),
                uncertainty: None,
                ..contact
            }),
            ..Continuation::default()
        };
        let bounces = [Continuation::default(), full_bounce, contact_only];
        // The intercepts: none asked; a crossing with its spread (zeros and negative zero in the
        // packed covariance), one after the bounce without a spread, a plane not crossed (an empty
        // entry), and a crossing at the origin (every scalar skipped).
        let crossed = Intercept {
            point: Point::new(0.42, 1.1, -0.3, 0.25),
            time_to_intercept: 0.12,
            velocity: Vector3::new(4.0, -0.0, -1.5),
            after_bounce: false,
            uncertainty: Some(balltraj_predictor::intercept::InterceptUncertainty {
                cov: [1e-4, 0.0, -2e-5, -0.0, 3e-6, 4e-4],
                time_std: 2e-3,
            }),
        };
        let asked = Intercepts {
            planes: Vec::new(),
            bounced: false,
            found: vec![
                Some(crossed),
                Some(Intercept {
                    after_bounce: true,
                    uncertainty: None,
                    ..crossed
                }),
                None,
                Some(Intercept {
                    point: Point::default(),
                    time_to_intercept: 0.0,
                    velocity: Vector3::zeros(),
                    after_bounce: false,
                    uncertainty: None,
                }),
            ],
        };
        let intercept_sets = [Intercepts::default(), asked];
        for (k, intercepts) in intercept_sets.iter().enumerate() {
            for (b, bounce) in bounces.iter().enumerate() {
                for (i, (court, trajectory, seq, p, version, opts, us, robust)) in
                    cases.iter().copied().enumerate()
                {
                    let m = model(version);
                    let mut out = BytesMut::new();
                    out.extend_from_slice(b"kept");
                    let by_hand = encode_prediction_response(
                        &mut out, court, trajectory, seq, p, bounce, intercepts, &m, opts, us,
                        robust,
                    );
                    let at = format!("case {i}, bounce {b}, intercepts {k}");
                    assert!(by_hand, "{at}: fell back to prost");
                    let expected = prost_bytes(
                        court, trajectory, seq, p, bounce, intercepts, &m, opts, us, robust,
                    );
                    assert_eq!(&out[..4], b"kept", "{at}: appends");
                    assert_eq!(&out[4..], &expected[..], "{at}");
                }
            }
        }
    }
}
