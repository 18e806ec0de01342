//! `balltraj replay --protocol bounce-crossing`: the published table-tennis comparison of
//! tt-aarinkhadpe, served. Each recording sends only its first `--observe` points (the last with
//! `end`), the server's prediction after that point is followed through its bounce
//! (`Prediction.bounce_samples`) to where it rises through `--crossing-z`, and that point is compared
//! in 3D with where the recorded ball did. The truth is the data set's published crossing time
//! (`crossing_errors.csv`, as `crossing.rs` and the data set's README use it) when the data set has
//! one, else the recording's own first rising crossing after its first bounce (interpolated). A shot
//! with a truth whose prediction never crosses (no landing, no rebound, peaks below) is `missing`.
//! It owns no CLI parsing and prints nothing.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use balltraj_predictor::Point;
use balltraj_predictor::bounce_predict::{position_at, rising_crossing};
use balltraj_proto::v1::{self, PredictionOptions, track_response};
use nalgebra::Vector3;
use tokio::time::Instant;

use crate::accuracy::{CoverageSample, coverage_at, first_bounce, percentile};
use crate::client::{BalltrajClient, TrajectorySpec, from_wire, to_wire};
use crate::crossing::parse_crossing_errors;
use crate::intercept_score::{GAUSSIAN_HALF_WIDTH_50, GAUSSIAN_HALF_WIDTH_90, share_within};
use crate::recording::{Dataset, Recording};
use crate::replay::{
    ReplayError, ReplayOptions, ReplayReport, latency_of, method_name, new_histogram,
};

/// What the protocol does beyond the replay options.
#[derive(Debug, Clone, PartialEq)]
pub struct BounceCrossingOptions {
    /// Points sent of each recording.
    pub observe: usize,
    /// Height (world z, metres) whose rising crossing after the bounce is scored.
    pub crossing_z: f64,
    /// What surface each trajectory names.
    pub surface: SurfaceChoice,
}

/// The surface a bounce-crossing trajectory names on its first point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SurfaceChoice {
    /// None: the server's (the court's, else the model's default surface, else the model's
    /// default_landing_z).
    Server,
    /// The level plane at each recording's surface height (`surface.csv` / `dataset.toml`).
    Dataset,
    /// This plane for every recording.
    Plane(v1::Surface),
}

impl SurfaceChoice {
    /// The surface a trajectory of `rec` names (`None`: the server's).
    pub fn surface(self, rec: &Recording) -> Option<v1::Surface> {
        match self {
            SurfaceChoice::Server => None,
            SurfaceChoice::Dataset => Some(v1::Surface {
                z0: rec.surface_z,
                ..Default::default()
            }),
            SurfaceChoice::Plane(s) => Some(s),
        }
    }
}

/// One recording's outcome.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ShotCrossing {
    pub recording: String,
    /// 3D distance of the predicted crossing from the true one, metres; `None`: not scored.
    pub error_m: Option<f64>,
    /// Why it was not scored: "no_truth", "too_short", "error: ...", "no_landing", "no_rebound",
    /// "no_crossing".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// The horizontal crossing error's squared Mahalanobis distance in the spread the prediction
    /// stated there ([`crossing_spread`]), when it stated one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mahalanobis2: Option<f64>,
    /// When the prediction crosses against when the recorded ball did: truth minus prediction,
    /// seconds (positive: the prediction is early).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_error_s: Option<f64>,
    /// That error over the std of the crossing time the server's intercept of the plane stated
    /// (`InterceptUncertainty.time_std_s`, the truth's own time noise added), when it stated one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_z: Option<f64>,
}

/// The second landing's score ([`BounceCrossingScore::second_landing`]): the paper's metric for a
/// landing, applied to the second one. For each recording with a second bounce (a second upward
/// turn near the surface after the first, or the recording ending as it falls onto the surface:
/// [`recorded_second_landing`]), the truth is the last recorded point before it, and the prediction is where the served post-bounce samples
/// come down through that point's height after their apex; the error is horizontal. The stated
/// spread is `Prediction.second_landing.uncertainty`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SecondLandingScore {
    /// Recordings with a second bounce whose prediction came down again (scored).
    pub n: usize,
    pub median_m: Option<f64>,
    pub p90_m: Option<f64>,
    /// Recordings with a second bounce whose prediction did not come down through its height.
    pub missing: usize,
    /// Of the scored, those with a stated spread, and the fractions inside its 50 % and 90 %
    /// ellipses (with the truth's own noise, `--truth-noise-mm`).
    pub uncertainty_n: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_50: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_90: Option<f64>,
}

/// How near the surface a recording's last point must be, falling, to be the last point before a
/// second contact that ends it (the simulator ends a flight there), metres.
const SECOND_CONTACT_END_M: f64 = 0.04;

/// The recorded second bounce of `rec` after its first, as the truth of [`SecondLandingScore`]:
/// the last point before it. That is the point before a second upward turn near the surface
/// ([`first_bounce`] after the rebound's apex), or the recording's last point when the recording
/// ends falling within [`SECOND_CONTACT_END_M`] of the surface (a simulated flight ends at its
/// second contact).
pub fn recorded_second_landing(rec: &Recording) -> Option<Point> {
    let first = first_bounce(&rec.points, rec.surface_z)?;
    let rest = rec.points.get(first.bounce_index + 1..)?;
    // Up from the first bounce before the second can begin.
    let apex = rest
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.z.total_cmp(&b.1.z))
        .map(|(i, _)| i)?;
    let falling = rest.get(apex..)?;
    if let Some(second) = first_bounce(falling, rec.surface_z) {
        return Some(second.p_l);
    }
    match falling {
        [.., a, b] if b.z < a.z && b.z - rec.surface_z < SECOND_CONTACT_END_M => Some(*b),
        _ => None,
    }
}

/// Whether the first bounce of `rec` falls within its first `n` points (its contact is before the
/// `n`-th point): a prediction from them would start after the bounce.
pub fn bounced_within(rec: &Recording, n: usize) -> bool {
    first_bounce(&rec.points, rec.surface_z).is_some_and(|b| b.last_index + 1 < n)
}

/// Where the served post-bounce samples of `p` come down through `z` after their highest sample.
pub fn predicted_second_landing(p: &v1::Prediction, z: f64) -> Option<Point> {
    let samples: Vec<Point> = p.bounce_samples.iter().map(from_wire).collect();
    let apex = samples
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.z.total_cmp(&b.1.z))
        .map(|(i, _)| i)?;
    samples.get(apex..)?.windows(2).find_map(|w| {
        let (a, b) = (w[0], w[1]);
        (a.z > z && b.z <= z && b.t > a.t).then(|| {
            let f = (a.z - z) / (a.z - b.z);
            Point::new(
                a.t + (b.t - a.t) * f,
                a.x + (b.x - a.x) * f,
                a.y + (b.y - a.y) * f,
                z,
            )
        })
    })
}

/// The `bounce_crossing` object of the replay JSON.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BounceCrossingScore {
    /// Shots scored (with a truth and a predicted crossing).
    pub n: usize,
    pub median_m: Option<f64>,
    pub p90_m: Option<f64>,
    /// The crossing time's error (|truth - prediction|) over the same shots, median and 90th
    /// percentile, milliseconds; and the median of the signed error (truth minus prediction:
    /// positive, the prediction is early).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_median_ms: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_p90_ms: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_bias_ms: Option<f64>,
    /// Shots with a truth whose prediction never crossed (or failed).
    pub missing: usize,
    /// Recordings without a truth (no bounce, no crossing, or not in the published set): not counted.
    pub no_truth: usize,
    /// Recordings whose first bounce is seen within the observed points (a large `--observe`): not
    /// sent and not counted, since their prediction would start after the bounce.
    #[serde(default)]
    pub bounced_before: usize,
    pub observe: usize,
    pub crossing_z: f64,
    /// Where the truth came from: the published file's path, or "recordings".
    pub truth: String,
    /// Of the `n` scored shots, those whose prediction stated the rebound's spread
    /// (`BounceContact.uncertainty`), and the fractions of those whose true crossing fell inside the
    /// stated 50 % and 90 % ellipses on the crossing plane (with the truth's own noise,
    /// `--truth-noise-mm`, horizontally).
    #[serde(default)]
    pub uncertainty_n: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_50: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_90: Option<f64>,
    /// The fractions inside the model's own ellipses of the carried flight's spread at the levels
    /// 50, 75, 90, 95 and 99 % (`ModelInfo.ellipse_levels`, `mahalanobis2_carried`), where the
    /// server states them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_model: Option<[f64; 5]>,
    /// The second landing, where the recordings have one (the simulated ones; the real
    /// table-tennis recordings end before it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub second_landing: Option<SecondLandingScore>,
    /// The server's own answer for the scored plane: every shot asks for the rise through
    /// `crossing_z` after the bounce as an intercept plane (`PredictionOptions.intercepts`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intercept: Option<InterceptCheck>,
    pub shots: Vec<ShotCrossing>,
}

/// How the server's intercept of the scored plane (`Prediction.intercepts`) compares with the
/// crossing the protocol scores from the response's post-bounce samples.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct InterceptCheck {
    /// Scored shots whose last answer had the intercept.
    pub n: usize,
    /// The largest distance between the server's intercept and the scored crossing, metres (0:
    /// the server answers the crossing the protocol scores).
    pub max_offset_m: f64,
    /// Scored shots without the intercept, and shots with one that were not scored (both 0 when
    /// the server and the protocol agree on which shots cross).
    pub scored_without: usize,
    pub unscored_with: usize,
    /// Of the `n`, those with a stated spread (`Intercept.uncertainty`), and the fractions of their
    /// true crossings inside its 50 % and 90 % ellipses in the plane (with the truth's noise).
    pub uncertainty_n: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_50: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_90: Option<f64>,
    /// Of the `n`, those whose intercept stated a crossing time's spread, and the fractions of
    /// their true crossing times within its central 50 % and 90 % (0.674 and 1.645 std; the
    /// truth's noise along the normal over the speed through the plane added).
    #[serde(default)]
    pub time_n: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_within_50: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_within_90: Option<f64>,
}

/// The published crossing times of the data set, when it has `crossing_errors.csv` beside its
/// recordings (the data set's folder, or the folder above the one the recordings really live in:
/// a replay folder may hold links into the data set).
fn published_crossings(dataset: &Dataset) -> Option<(PathBuf, BTreeMap<String, Option<f64>>)> {
    let mut candidates = vec![dataset.dir.join("crossing_errors.csv")];
    if let Some(rec) = dataset.recordings().next()
        && let Ok(real) = std::fs::canonicalize(&rec.path)
        && let Some(up) = real.parent().and_then(Path::parent)
    {
        candidates.push(up.join("crossing_errors.csv"));
    }
    let path = candidates.into_iter().find(|p| p.is_file())?;
    let text = std::fs::read_to_string(&path).ok()?;
    let parsed = parse_crossing_errors(&path.display().to_string(), &text).ok()?;
    Some((
        path,
        parsed.into_iter().map(|(k, v)| (k, v.crossing_t)).collect(),
    ))
}

/// Where the recorded ball rises through `z` after its first bounce.
pub fn recorded_crossing(
    rec: &Recording,
    z: f64,
    published: Option<&BTreeMap<String, Option<f64>>>,
) -> Option<Vector3<f64>> {
    recorded_crossing_point(rec, z, published).map(|p| Vector3::new(p.x, p.y, p.z))
}

/// [`recorded_crossing`] with its time: the published crossing time, or the recording's own
/// (interpolated).
pub fn recorded_crossing_point(
    rec: &Recording,
    z: f64,
    published: Option<&BTreeMap<String, Option<f64>>>,
) -> Option<Point> {
    match published {
        Some(map) => {
            let id = rec.name.strip_suffix(".csv").unwrap_or(&rec.name);
            let t = (*map.get(id)?)?;
            position_at(&rec.points, t).map(|p| Point::new(t, p.x, p.y, p.z))
        }
        None => {
            let bounce = first_bounce(&rec.points, rec.surface_z)?;
            let after = rec.points[bounce.bounce_index].t;
            rising_crossing(&rec.points, z, after)
        }
    }
}

/// Where a served prediction's post-bounce samples rise through `z` (after the contact), or why not.
pub fn predicted_crossing(p: &v1::Prediction, z: f64) -> Result<Vector3<f64>, &'static str> {
    predicted_crossing_point(p, z).map(|c| Vector3::new(c.x, c.y, c.z))
}

/// [`predicted_crossing`] with its time (interpolated between the post-bounce samples).
pub fn predicted_crossing_point(p: &v1::Prediction, z: f64) -> Result<Point, &'static str> {
    if p.landing.is_none() {
        return Err("no_landing");
    }
    let samples: Vec<Point> = p.bounce_samples.iter().map(from_wire).collect();
    let Some(contact) = samples.first() else {
        return Err("no_rebound");
    };
    rising_crossing(&samples, z, contact.t).ok_or("no_crossing")
}

/// The horizontal spread (m^2: xx, xy, yy) a served prediction states for where its flight after
/// the bounce rises through `z` at `crossing` ([`predicted_crossing`]): its
/// `BounceContact.uncertainty` carried to the crossing's time and projected along the flight (the
/// velocity from the post-bounce samples either side of it) onto the plane. `None` when it states
/// none.
pub fn crossing_spread(p: &v1::Prediction, crossing: &Vector3<f64>, z: f64) -> Option<[f64; 3]> {
    let contact = p.bounce.as_ref()?;
    let u = contact.uncertainty.as_ref()?;
    let cov: [f64; 21] = u.cov.as_slice().try_into().ok()?;
    let t_c = contact.point.as_ref()?.t;
    let samples: Vec<Point> = p.bounce_samples.iter().map(from_wire).collect();
    let c = rising_crossing(&samples, z, samples.first()?.t)?;
    if (Vector3::new(c.x, c.y, c.z) - crossing).norm() > 1e-9 {
        return None;
    }
    balltraj_predictor::rebound::ReboundUncertainty {
        cov,
        time_scale: if u.time_scale > 0.0 {
            u.time_scale
        } else {
            1.0
        },
    }
    .level_crossing_spread(&samples, t_c, &c)
}

/// Runs the protocol on one Track stream, one recording after the other.
pub async fn replay_bounce_crossing(
    dataset: &Dataset,
    opts: &ReplayOptions,
    bc: &BounceCrossingOptions,
) -> Result<ReplayReport, ReplayError> {
    let ball_type = opts
        .ball
        .clone()
        .or_else(|| dataset.meta.ball_type.clone())
        .ok_or(ReplayError::NoBallType)?;
    let recordings: Vec<&Recording> = dataset.recordings().collect();
    if recordings.is_empty() {
        return Err(ReplayError::NoRecordings(dataset.files_failed()));
    }
    let published = published_crossings(dataset);
    let mut client = BalltrajClient::connect(&opts.server, opts.connect).await?;
    let ellipses = crate::replay::model_ellipses(&mut client, &ball_type).await;
    let (sender, mut stream) = client.track().await?;
    let started = Instant::now();
    let mut histogram = new_histogram();
    let mut compute = new_histogram();
    let mut report = ReplayReport::empty(
        ball_type.clone(),
        method_name(opts.method),
        1,
        recordings.len(),
        dataset.files_failed(),
    );
    let mut shots = Vec::with_capacity(recordings.len());
    let (mut errors, mut missing, mut no_truth) = (Vec::new(), 0usize, 0usize);
    let mut bounced_before = 0usize;
    let mut coverage: Vec<CoverageSample> = Vec::new();
    let (mut second_errors, mut second_missing) = (Vec::new(), 0usize);
    let mut second_coverage: Vec<CoverageSample> = Vec::new();
    let mut check = InterceptCheck {
        n: 0,
        max_offset_m: 0.0,
        scored_without: 0,
        unscored_with: 0,
        uncertainty_n: 0,
        within_50: None,
        within_90: None,
        time_n: 0,
        time_within_50: None,
        time_within_90: None,
    };
    let mut time_errors: Vec<f64> = Vec::new();
    let mut time_signed: Vec<f64> = Vec::new();
    let mut time_z: Vec<f64> = Vec::new();
    let mut intercept_coverage: Vec<CoverageSample> = Vec::new();
    'recordings: for (ri, rec) in recordings.iter().enumerate() {
        let truth_point =
            recorded_crossing_point(rec, bc.crossing_z, published.as_ref().map(|p| &p.1));
        let truth = truth_point.map(|p| Vector3::new(p.x, p.y, p.z));
        let mut shot = ShotCrossing {
            recording: rec.name.clone(),
            error_m: None,
            reason: None,
            mahalanobis2: None,
            time_error_s: None,
            time_z: None,
        };
        if truth.is_none() {
            no_truth += 1;
            report.recordings_without_bounce += 1;
            shot.reason = Some("no_truth".into());
        }
        let n = bc.observe.min(rec.points.len());
        if truth.is_some() && bounced_within(rec, n) {
            bounced_before += 1;
            shot.reason = Some("bounced_before".into());
            shots.push(shot);
            continue;
        }
        let spec = TrajectorySpec {
            court_id: "bounce-crossing".into(),
            trajectory_id: format!("{}#{ri}", rec.name),
            ball_type: ball_type.clone(),
            landing_z: None,
            model_version: String::new(),
            options: Some(PredictionOptions {
                method: opts.method as i32,
                bounce: Some(true),
                surface_kind: opts.surface_kind.clone().unwrap_or_default(),
                intercepts: vec![v1::InterceptPlane {
                    point: Some(v1::Vector3 {
                        x: 0.0,
                        y: 0.0,
                        z: bc.crossing_z,
                    }),
                    normal: Some(v1::Vector3 {
                        x: 0.0,
                        y: 0.0,
                        z: 1.0,
                    }),
                    either_way: false,
                    phase: v1::InterceptPhase::AfterBounce as i32,
                }],
                ..Default::default()
            }),
            surface: bc.surface.surface(rec),
        };
        let mut last: Option<v1::Prediction> = None;
        let mut failure: Option<String> = None;
        for (pi, p) in rec.points[..n].iter().enumerate() {
            let mut request = spec.request(pi as u64, to_wire(p));
            request.end = pi + 1 == n;
            let sent = Instant::now();
            if let Err(e) = sender.send(request).await {
                report.stream_errors.push(e.to_string());
                break 'recordings;
            }
            report.points_sent += 1;
            let response = match stream.next().await {
                Some(Ok(r)) => r,
                Some(Err(e)) => {
                    report.stream_errors.push(e.to_string());
                    break 'recordings;
                }
                None => {
                    report.stream_errors.push("stream closed".into());
                    break 'recordings;
                }
            };
            let _ = histogram.record(sent.elapsed().as_micros().clamp(1, 600_000_000) as u64);
            report.responses += 1;
            match response.result {
                Some(track_response::Result::Prediction(p)) => {
                    let _ = compute.record(u64::from(p.compute_us).max(1));
                    match v1::PredictionStatus::try_from(p.status) {
                        Ok(v1::PredictionStatus::WarmingUp) => report.predictions_warming_up += 1,
                        Ok(v1::PredictionStatus::NotConverged) => {
                            report.predictions_not_converged += 1
                        }
                        _ => report.predictions_ok += 1,
                    }
                    last = Some(p);
                    failure = None;
                }
                Some(track_response::Result::Error(e)) => {
                    report.point_errors += 1;
                    let code = v1::ErrorCode::try_from(e.code)
                        .map(|c| c.as_str_name())
                        .unwrap_or("UNKNOWN");
                    *report
                        .point_error_codes
                        .entry(code.to_string())
                        .or_default() += 1;
                    // The first error since the last prediction says why (later points of a
                    // trajectory whose first point was refused only repeat it).
                    if failure.is_none() {
                        failure = Some(format!("error: {code}: {}", e.message));
                    }
                    last = None;
                }
                _ => {}
            }
        }
        report.trajectories_closed += u64::from(n > 0);
        if let (Some(truth2), Some(p)) = (recorded_second_landing(rec), &last) {
            match predicted_second_landing(p, truth2.z) {
                Some(c) => {
                    let error = [truth2.x - c.x, truth2.y - c.y];
                    second_errors.push(error[0].hypot(error[1]));
                    if let Some(u) = p.second_landing.as_ref().and_then(|l| l.uncertainty) {
                        let s2 = opts.truth_noise_m * opts.truth_noise_m;
                        second_coverage.push(CoverageSample {
                            error,
                            stated: [u.cov_xx_m2, u.cov_xy_m2, u.cov_yy_m2],
                            truth: [s2, 0.0, s2],
                            time: None,
                        });
                    }
                }
                None => second_missing += 1,
            }
        }
        let intercept = last
            .as_ref()
            .and_then(|p| p.intercepts.first())
            .filter(|i| i.point.is_some());
        if let Some(truth) = truth {
            let outcome = match (&last, failure) {
                (_, Some(f)) => Err(f),
                (None, None) => Err("too_short".to_owned()),
                (Some(p), None) => predicted_crossing_point(p, bc.crossing_z)
                    .map(|c| {
                        let v = Vector3::new(c.x, c.y, c.z);
                        (v, c.t, crossing_spread(p, &v, bc.crossing_z))
                    })
                    .map_err(str::to_owned),
            };
            match outcome {
                Ok((c, t_pred, spread)) => {
                    let t_true = truth_point.map_or(f64::NAN, |p| p.t);
                    let dt = t_true - t_pred;
                    if dt.is_finite() {
                        shot.time_error_s = Some(dt);
                        time_errors.push(dt.abs());
                        time_signed.push(dt);
                    }
                    match intercept {
                        Some(i) => {
                            let q = i.point.unwrap_or_default();
                            check.n += 1;
                            check.max_offset_m = check
                                .max_offset_m
                                .max((Vector3::new(q.x, q.y, q.z) - c).norm());
                            if let Some(u) = &i.uncertainty
                                && u.cov.len() == 6
                            {
                                let s2 = opts.truth_noise_m * opts.truth_noise_m;
                                intercept_coverage.push(CoverageSample {
                                    error: [truth.x - q.x, truth.y - q.y],
                                    stated: [u.cov[0], u.cov[1], u.cov[3]],
                                    truth: [s2, 0.0, s2],
                                    time: None,
                                });
                                // The recorded crossing's time carries the truth's noise along
                                // z over the speed up through the plane.
                                let vz = i.velocity.as_ref().map_or(0.0, |v| v.z);
                                let truth_var = if vz > 1e-9 { s2 / (vz * vz) } else { 0.0 };
                                let std = (u.time_std_s.powi(2) + truth_var).sqrt();
                                let t_i = q.t;
                                if std > 0.0 && std.is_finite() && dt.is_finite() {
                                    // The intercept's own time, which is the scored crossing's
                                    // (`max_offset_m` checks their places).
                                    let z = (t_true - t_i) / std;
                                    shot.time_z = Some(z);
                                    time_z.push(z);
                                }
                            }
                        }
                        None => check.scored_without += 1,
                    }
                    let e = (c - truth).norm();
                    shot.error_m = Some(e);
                    errors.push(e);
                    report.recordings_scored += 1;
                    if let Some(stated) = spread {
                        let s2 = opts.truth_noise_m * opts.truth_noise_m;
                        let sample = CoverageSample {
                            error: [truth.x - c.x, truth.y - c.y],
                            stated,
                            truth: [s2, 0.0, s2],
                            time: None,
                        };
                        shot.mahalanobis2 = sample.mahalanobis2(1.0);
                        coverage.push(sample);
                    }
                }
                Err(reason) => {
                    missing += 1;
                    shot.reason = Some(reason);
                    check.unscored_with += usize::from(intercept.is_some());
                }
            }
        }
        shots.push(shot);
    }
    drop(sender);
    let wall = started.elapsed().as_secs_f64();
    report.wall_s = wall;
    report.latency_us = latency_of(&histogram);
    report.server_compute_us = latency_of(&compute);
    report.throughput_per_s = if wall > 0.0 {
        report.responses as f64 / wall
    } else {
        0.0
    };
    report.bounce_crossing = Some(BounceCrossingScore {
        n: errors.len(),
        median_m: percentile(&errors, 0.5),
        p90_m: percentile(&errors, 0.9),
        time_median_ms: percentile(&time_errors, 0.5).map(|s| s * 1e3),
        time_p90_ms: percentile(&time_errors, 0.9).map(|s| s * 1e3),
        time_bias_ms: percentile(&time_signed, 0.5).map(|s| s * 1e3),
        missing,
        no_truth,
        bounced_before,
        observe: bc.observe,
        crossing_z: bc.crossing_z,
        truth: published
            .as_ref()
            .map_or_else(|| "recordings".to_owned(), |p| p.0.display().to_string()),
        uncertainty_n: coverage.len(),
        within_50: coverage_at(&coverage, 1.0, 0.5),
        within_90: coverage_at(&coverage, 1.0, 0.9),
        within_model: ellipses
            .and_then(|e| crate::accuracy::within_levels(&coverage, |_| e.carried)),
        second_landing: (!second_errors.is_empty() || second_missing > 0).then(|| {
            SecondLandingScore {
                n: second_errors.len(),
                median_m: percentile(&second_errors, 0.5),
                p90_m: percentile(&second_errors, 0.9),
                missing: second_missing,
                uncertainty_n: second_coverage.len(),
                within_50: coverage_at(&second_coverage, 1.0, 0.5),
                within_90: coverage_at(&second_coverage, 1.0, 0.9),
            }
        }),
        intercept: Some(InterceptCheck {
            uncertainty_n: intercept_coverage.len(),
            within_50: coverage_at(&intercept_coverage, 1.0, 0.5),
            within_90: coverage_at(&intercept_coverage, 1.0, 0.9),
            time_n: time_z.len(),
            time_within_50: share_within(&time_z, GAUSSIAN_HALF_WIDTH_50),
            time_within_90: share_within(&time_z, GAUSSIAN_HALF_WIDTH_90),
            ..check
        }),
        shots,
    });
    Ok(report)
}
