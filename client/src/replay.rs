//! Replays a data set against a server: every recording streamed as one trajectory on a Track stream,
//! `courts` concurrent streams sharing the recordings out, paced at the recorded timing, a multiple of
//! it, or as fast as responses come back. Measures per-point latency (send to its response,
//! HdrHistogram) and throughput, and scores the answers with the seed Sec. 5.2 metric
//! (`accuracy`). It owns no CLI parsing and prints nothing; `main.rs` renders the report.
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use balltraj_predictor as predictor;
use balltraj_proto::v1::{self, PredictionOptions, track_response};
use hdrhistogram::Histogram;
use tokio::time::Instant;

use crate::accuracy::{self, Accuracy, AccuracyRow, Answer, BounceTruth};
use crate::client::{
    BalltrajClient, ClientError, ConnectOptions, TrajectorySpec, from_wire, to_wire,
};
use crate::recording::{Dataset, Recording};

/// How fast recordings are replayed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Speed {
    /// At the recorded timing.
    Real,
    /// The recorded timing sped up by this factor (2 = twice as fast).
    Factor(f64),
    /// Each point as soon as the previous point's response has arrived (one request in flight per court).
    Max,
}

impl std::str::FromStr for Speed {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "real" => Ok(Speed::Real),
            "max" => Ok(Speed::Max),
            f => match f.parse::<f64>() {
                Ok(x) if x.is_finite() && x > 0.0 => Ok(Speed::Factor(x)),
                _ => Err(format!("speed `{f}` is not real, max or a positive factor")),
            },
        }
    }
}

/// What the replay does.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub server: String,
    pub connect: ConnectOptions,
    /// Overrides the data set's `ball_type`.
    pub ball: Option<String>,
    pub courts: usize,
    pub speed: Speed,
    /// Prediction method to ask for; `Unspecified` leaves it to the model.
    pub method: v1::Method,
    /// Whether to draw a progress bar (on stderr).
    pub progress: bool,
    /// Every prediction of the first `2 * keep_for_plots` recordings is kept (for plots); of the others
    /// only the scored ones.
    pub keep_for_plots: usize,
    /// The remaining times scored, milliseconds, longest first (`accuracy::remaining_times` checks a
    /// list; [`accuracy::REMAINING_MS`] is the usual set).
    pub remaining_ms: Vec<u32>,
    /// Std of each coordinate of the recordings' points, metres: how far the recorded truth may be
    /// from the ball, for the coverage of the stated landing uncertainty
    /// ([`accuracy::score_prediction_with`]); 0 takes the recordings as exact.
    pub truth_noise_m: f64,
    /// Planes every trajectory asks the server to intercept (`PredictionOptions.intercepts`),
    /// each scored against where the recorded ball crosses it (`crate::intercept_score`).
    pub intercepts: Vec<v1::InterceptPlane>,
    /// `None`: every trajectory's landing plane is the height of its recorded last point before the
    /// bounce (the seed paper's landing metric, Sec. 5.2). `Some`: no landing height is sent, and
    /// the trajectory bounces on this surface (`--protocol intercept`, whose planes after the
    /// bounce need the real surface).
    pub surface: Option<crate::bounce_crossing::SurfaceChoice>,
    /// The kind of surface every trajectory bounces on (`PredictionOptions.surface_kind`: one the
    /// model names); `None`: the court's or the model's own.
    pub surface_kind: Option<String>,
}

/// Why a replay could not run at all (per-point and per-stream problems are counted in the report).
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("no ball type: the data set's dataset.toml names none; pass --ball")]
    NoBallType,
    #[error("the data set has no readable recording ({0} failed)")]
    NoRecordings(usize),
    #[error(transparent)]
    Client(#[from] ClientError),
    #[error("--intercept: {0}")]
    BadIntercept(String),
}

/// Latency percentiles, microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Latency {
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub max: u64,
}

/// The `--json` object.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReplayReport {
    pub points_sent: u64,
    /// Responses to point requests (the acknowledgements of `end` requests are not counted).
    pub responses: u64,
    /// Responses that carried an inline PointError.
    pub point_errors: u64,
    pub files_failed: usize,
    pub latency_us: Latency,
    pub throughput_per_s: f64,
    pub accuracy: Vec<AccuracyRow>,
    // Added fields.
    pub ball_type: String,
    pub method: String,
    pub courts: usize,
    pub recordings: usize,
    pub recordings_scored: usize,
    pub recordings_without_bounce: usize,
    pub trajectories_closed: u64,
    pub predictions_ok: u64,
    pub predictions_warming_up: u64,
    pub predictions_not_converged: u64,
    /// Point errors by code name.
    pub point_error_codes: HashMap<String, u64>,
    /// Stream-level failures (a court's stream ended with a status): one line each.
    pub stream_errors: Vec<String>,
    pub wall_s: f64,
    /// Server-side compute time of the predictions, microseconds (from `compute_us`).
    pub server_compute_us: Latency,
    /// The bounce-crossing protocol's score (`--protocol bounce-crossing`); absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bounce_crossing: Option<crate::bounce_crossing::BounceCrossingScore>,
    /// The intercept planes' scores (`--intercept`), one per plane.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub intercepts: Vec<crate::intercept_score::InterceptAccuracy>,
}

impl ReplayReport {
    /// A report with nothing counted yet, for `recordings` recordings of `ball_type` replayed with
    /// `method` over `courts` streams.
    pub(crate) fn empty(
        ball_type: String,
        method: &str,
        courts: usize,
        recordings: usize,
        files_failed: usize,
    ) -> Self {
        Self {
            points_sent: 0,
            responses: 0,
            point_errors: 0,
            files_failed,
            latency_us: Latency::default(),
            throughput_per_s: 0.0,
            accuracy: Vec::new(),
            ball_type,
            method: method.to_string(),
            courts,
            recordings,
            recordings_scored: 0,
            recordings_without_bounce: 0,
            trajectories_closed: 0,
            predictions_ok: 0,
            predictions_warming_up: 0,
            predictions_not_converged: 0,
            point_error_codes: HashMap::new(),
            stream_errors: Vec::new(),
            wall_s: 0.0,
            server_compute_us: Latency::default(),
            bounce_crossing: None,
            intercepts: Vec::new(),
        }
    }
}

/// One replayed recording, with the predictions kept for scoring and plotting.
#[derive(Debug, Clone)]
pub struct ReplayedRecording {
    pub recording: Recording,
    pub truth: Option<BounceTruth>,
    /// Predictions by point index (the scored points; every point for plotted recordings).
    pub predictions: HashMap<usize, predictor::Prediction>,
    /// Point indices answered with an error.
    pub failed: Vec<usize>,
    /// The intercepts answered at the points the intercept planes score (`--intercept`).
    pub intercepts: HashMap<usize, Vec<v1::Intercept>>,
    /// Of those points, the ones answered with the flight carried through the bounce
    /// (`Prediction.carried_through_bounce`).
    pub carried: std::collections::HashSet<usize>,
}

/// A plan of one court: which recordings, in order.
struct CourtResult {
    histogram: Histogram<u64>,
    compute: Histogram<u64>,
    points_sent: u64,
    responses: u64,
    point_errors: u64,
    closed: u64,
    ok: u64,
    warming_up: u64,
    not_converged: u64,
    error_codes: HashMap<String, u64>,
    stream_error: Option<String>,
    replayed: Vec<(usize, ReplayedRecording)>,
}

pub(crate) fn new_histogram() -> Histogram<u64> {
    // 1 us to 10 min at 3 significant digits: constant bounds that `new_with_bounds` accepts
    // (low >= 1, high >= 2 * low, sigfig <= 5), so this cannot fail.
    #[allow(clippy::unwrap_used)]
    Histogram::new_with_bounds(1, 600_000_000, 3).unwrap()
}

fn status_of(p: &v1::Prediction) -> predictor::PredictionStatus {
    match v1::PredictionStatus::try_from(p.status) {
        Ok(v1::PredictionStatus::WarmingUp) => predictor::PredictionStatus::WarmingUp,
        Ok(v1::PredictionStatus::NotConverged) => predictor::PredictionStatus::NotConverged,
        _ => predictor::PredictionStatus::Ok,
    }
}

/// Converts a wire prediction to the predictor's value type (for scoring and plots).
pub fn prediction_from_wire(p: &v1::Prediction) -> predictor::Prediction {
    let method = match p.method.as_str() {
        "seed-fit" => predictor::Method::SeedFit,
        "physics" => predictor::Method::Physics,
        "parabola" => predictor::Method::Parabola,
        "auto" => predictor::Method::Auto,
        _ => predictor::Method::SeedMlp,
    };
    predictor::Prediction {
        status: status_of(p),
        method,
        points_used: p.points_used as usize,
        samples: p.samples.iter().map(from_wire).collect(),
        landing: p.landing.as_ref().and_then(|l| {
            l.point.as_ref().map(|pt| predictor::Landing {
                point: from_wire(pt),
                time_to_landing: l.time_to_landing_s,
                uncertainty: l.uncertainty.map(|u| predictor::LandingUncertainty {
                    cov_xy: [u.cov_xx_m2, u.cov_xy_m2, u.cov_yy_m2],
                    time_std: u.time_std_s,
                }),
            })
        }),
        constants: Default::default(),
    }
}

/// Replays `dataset` as `opts` say.
pub async fn replay(
    dataset: &Dataset,
    opts: &ReplayOptions,
) -> Result<(ReplayReport, Vec<ReplayedRecording>), ReplayError> {
    let ball_type = opts
        .ball
        .clone()
        .or_else(|| dataset.meta.ball_type.clone())
        .ok_or(ReplayError::NoBallType)?;
    let recordings: Vec<Recording> = dataset.recordings().cloned().collect();
    if recordings.is_empty() {
        return Err(ReplayError::NoRecordings(dataset.files_failed()));
    }
    for p in &opts.intercepts {
        crate::intercept_score::plane_from_wire(p).map_err(ReplayError::BadIntercept)?;
    }
    let client = BalltrajClient::connect(&opts.server, opts.connect).await?;
    let courts = opts.courts.max(1).min(recordings.len());
    let total_points: u64 = recordings.iter().map(|r| r.points.len() as u64).sum();
    let bar = if opts.progress {
        let bar = indicatif::ProgressBar::new(total_points);
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} points ({per_sec}) {msg}",
        ) {
            bar.set_style(style.progress_chars("=> "));
        }
        bar
    } else {
        indicatif::ProgressBar::hidden()
    };
    let recordings = Arc::new(recordings);
    let started = Instant::now();
    let mut tasks = Vec::with_capacity(courts);
    for court in 0..courts {
        let indices: Vec<usize> = (court..recordings.len()).step_by(courts).collect();
        let task = run_court(
            client.clone(),
            format!("court-{court}"),
            Arc::clone(&recordings),
            indices,
            ball_type.clone(),
            opts.clone(),
            bar.clone(),
        );
        tasks.push(tokio::spawn(task));
    }
    let mut results = Vec::with_capacity(courts);
    for t in tasks {
        match t.await {
            Ok(r) => results.push(r),
            Err(e) => {
                let mut r = empty_court();
                r.stream_error = Some(format!("court task failed: {e}"));
                results.push(r);
            }
        }
    }
    let wall = started.elapsed().as_secs_f64();
    bar.finish_and_clear();

    let mut histogram = new_histogram();
    let mut compute = new_histogram();
    let mut report = ReplayReport {
        wall_s: wall,
        ..ReplayReport::empty(
            ball_type,
            method_name(opts.method),
            courts,
            recordings.len(),
            dataset.files_failed(),
        )
    };
    let mut replayed: Vec<(usize, ReplayedRecording)> = Vec::with_capacity(recordings.len());
    for r in results {
        // Histograms share bounds, so `add` only fails on values out of range, which `record` refused.
        let _ = histogram.add(&r.histogram);
        let _ = compute.add(&r.compute);
        report.points_sent += r.points_sent;
        report.responses += r.responses;
        report.point_errors += r.point_errors;
        report.trajectories_closed += r.closed;
        report.predictions_ok += r.ok;
        report.predictions_warming_up += r.warming_up;
        report.predictions_not_converged += r.not_converged;
        for (k, v) in r.error_codes {
            *report.point_error_codes.entry(k).or_default() += v;
        }
        report.stream_errors.extend(r.stream_error);
        replayed.extend(r.replayed);
    }
    replayed.sort_by_key(|(i, _)| *i);
    let replayed: Vec<ReplayedRecording> = replayed.into_iter().map(|(_, r)| r).collect();
    report.latency_us = latency_of(&histogram);
    report.server_compute_us = latency_of(&compute);
    report.throughput_per_s = if wall > 0.0 {
        report.responses as f64 / wall
    } else {
        0.0
    };
    let ellipses = model_ellipses(&mut client.clone(), &report.ball_type).await;
    let acc = score(&replayed, &opts.remaining_ms, opts.truth_noise_m).with_ellipses(ellipses);
    report.intercepts = score_intercepts(&replayed, opts, ellipses)?;
    report.recordings_scored = acc.flights;
    report.recordings_without_bounce = acc.no_bounce;
    report.accuracy = acc.rows();
    Ok((report, replayed))
}

/// The model's own ellipses, where the server states them: those of the default version of
/// `ball_type`, the one trajectories that pin none are served with. `None` (logged) when listing
/// the models fails.
pub async fn model_ellipses(
    client: &mut BalltrajClient,
    ball_type: &str,
) -> Option<crate::accuracy::EllipseTables> {
    match client.list_models().await {
        Ok(models) => models
            .iter()
            .find(|m| m.ball_type == ball_type && m.is_default)
            .and_then(|m| crate::accuracy::EllipseTables::from_wire(&m.ellipse_levels)),
        Err(e) => {
            tracing::warn!("no model ellipses scored: listing the models failed: {e}");
            None
        }
    }
}

/// The accuracy of replayed recordings at these remaining times (milliseconds).
pub fn score(replayed: &[ReplayedRecording], remaining_ms: &[u32], truth_noise_m: f64) -> Accuracy {
    let mut acc = Accuracy::new(remaining_ms).with_truth_noise(truth_noise_m);
    for r in replayed {
        let Some(truth) = r.truth else {
            acc.add_unscored();
            continue;
        };
        acc.add_flight(&r.recording.points, &truth, |i| {
            match r.predictions.get(&i) {
                Some(p) => Answer::Prediction(p),
                None if r.failed.contains(&i) => Answer::Failed,
                None => Answer::Missing,
            }
        });
    }
    acc
}

/// The intercept planes' scores over the replayed recordings.
fn score_intercepts(
    replayed: &[ReplayedRecording],
    opts: &ReplayOptions,
    ellipses: Option<crate::accuracy::EllipseTables>,
) -> Result<Vec<crate::intercept_score::InterceptAccuracy>, ReplayError> {
    let mut out = Vec::with_capacity(opts.intercepts.len());
    for (k, wire) in opts.intercepts.iter().enumerate() {
        let plane =
            crate::intercept_score::plane_from_wire(wire).map_err(ReplayError::BadIntercept)?;
        let mut score = crate::intercept_score::InterceptScore::new(
            plane,
            crate::intercept_score::label(wire),
            &opts.remaining_ms,
            opts.truth_noise_m,
        )
        .with_ellipses(ellipses);
        for r in replayed {
            score.add(
                &r.recording.points,
                r.recording.surface_z,
                |i| r.intercepts.get(&i).and_then(|list| list.get(k)),
                |i| r.carried.contains(&i),
            );
        }
        out.push(score.report());
    }
    Ok(out)
}

pub(crate) fn latency_of(h: &Histogram<u64>) -> Latency {
    if h.is_empty() {
        return Latency::default();
    }
    Latency {
        p50: h.value_at_quantile(0.5),
        p90: h.value_at_quantile(0.9),
        p99: h.value_at_quantile(0.99),
        max: h.max(),
    }
}

/// The wire name of a method.
pub fn method_name(m: v1::Method) -> &'static str {
    match m {
        v1::Method::Unspecified => "server-default",
        v1::Method::Auto => "auto",
        v1::Method::SeedMlp => "seed-mlp",
        v1::Method::SeedFit => "seed-fit",
        v1::Method::Physics => "physics",
        v1::Method::Parabola => "parabola",
    }
}

fn empty_court() -> CourtResult {
    CourtResult {
        histogram: new_histogram(),
        compute: new_histogram(),
        points_sent: 0,
        responses: 0,
        point_errors: 0,
        closed: 0,
        ok: 0,
        warming_up: 0,
        not_converged: 0,
        error_codes: HashMap::new(),
        stream_error: None,
        replayed: Vec::new(),
    }
}

/// One planned request of a court's stream, indexed by its seq.
#[derive(Debug, Clone, Copy)]
struct Planned {
    /// Position of the recording in this court's list.
    slot: usize,
    /// Point index, or `None` for the `end` request.
    point: Option<usize>,
}

async fn run_court(
    mut client: BalltrajClient,
    court_id: String,
    recordings: Arc<Vec<Recording>>,
    indices: Vec<usize>,
    ball_type: String,
    opts: ReplayOptions,
    bar: indicatif::ProgressBar,
) -> CourtResult {
    let mut result = empty_court();
    // The plan: every request this stream will send, in order; seq = position.
    let mut plan = Vec::new();
    let mut specs = Vec::with_capacity(indices.len());
    let mut truths = Vec::with_capacity(indices.len());
    for (slot, &ri) in indices.iter().enumerate() {
        let rec = &recordings[ri];
        let truth = accuracy::first_bounce(&rec.points, rec.surface_z);
        let options = (opts.method != v1::Method::Unspecified
            || !opts.intercepts.is_empty()
            || opts.surface_kind.is_some())
        .then(|| PredictionOptions {
            method: opts.method as i32,
            intercepts: opts.intercepts.clone(),
            surface_kind: opts.surface_kind.clone().unwrap_or_default(),
            ..Default::default()
        });
        specs.push(TrajectorySpec {
            court_id: court_id.clone(),
            trajectory_id: format!("{}#{ri}", rec.name),
            ball_type: ball_type.clone(),
            // Seed Sec. 5.2: predict the crossing of the plane through p_l (unless a surface is
            // chosen).
            landing_z: if opts.surface.is_some() {
                None
            } else {
                truth.map(|t| t.p_l.z)
            },
            model_version: String::new(),
            options,
            surface: opts.surface.and_then(|s| s.surface(rec)),
        });
        truths.push(truth);
        plan.extend((0..rec.points.len()).map(|p| Planned {
            slot,
            point: Some(p),
        }));
        plan.push(Planned { slot, point: None });
    }
    // Which point indices to keep predictions of: the scored ones, or all of them for plotted recordings.
    let keep: Vec<Option<Vec<usize>>> = indices
        .iter()
        .zip(&truths)
        .map(|(&ri, truth)| {
            let truth = truth.as_ref()?;
            if ri < opts.keep_for_plots * 2 {
                return None; // None = keep everything (a candidate for the plots).
            }
            let pts = &recordings[ri].points;
            Some(
                opts.remaining_ms
                    .iter()
                    .filter_map(|&r| accuracy::query_index(pts, truth, f64::from(r) * 1e-3))
                    .collect(),
            )
        })
        .collect();
    let mut replayed: Vec<ReplayedRecording> = indices
        .iter()
        .zip(&truths)
        .map(|(&ri, &truth)| ReplayedRecording {
            recording: recordings[ri].clone(),
            truth,
            predictions: HashMap::new(),
            failed: Vec::new(),
            intercepts: HashMap::new(),
            carried: Default::default(),
        })
        .collect();
    // The point indices whose intercepts the planes score.
    let intercept_scorers: Vec<crate::intercept_score::InterceptScore> = opts
        .intercepts
        .iter()
        .filter_map(|p| crate::intercept_score::plane_from_wire(p).ok())
        .map(|plane| {
            crate::intercept_score::InterceptScore::new(
                plane,
                String::new(),
                &opts.remaining_ms,
                0.0,
            )
        })
        .collect();
    let keep_intercepts: Vec<Vec<usize>> = indices
        .iter()
        .map(|&ri| {
            let rec = &recordings[ri];
            let mut asked: Vec<usize> = intercept_scorers
                .iter()
                .flat_map(|s| s.asked(&rec.points, rec.surface_z))
                .collect();
            asked.sort_unstable();
            asked.dedup();
            asked
        })
        .collect();

    let (sender, mut stream) = match client.track().await {
        Ok(s) => s,
        Err(e) => {
            result.stream_error = Some(format!("{court_id}: {e}"));
            result.replayed = indices.into_iter().zip(replayed).collect();
            return result;
        }
    };
    let (sent_tx, mut sent_rx) = tokio::sync::mpsc::unbounded_channel::<Instant>();
    // In `max` mode the sender waits for each response before the next point.
    let (ack_tx, mut ack_rx) = tokio::sync::mpsc::unbounded_channel::<()>();
    let speed = opts.speed;
    let plan = Arc::new(plan);
    let send_plan = Arc::clone(&plan);
    let send_recordings = Arc::clone(&recordings);
    let send_indices = indices.clone();
    let send = async move {
        let mut sent_points = 0u64;
        let mut trajectory_start: Option<(usize, Instant, f64)> = None;
        for planned in send_plan.iter() {
            let rec = &send_recordings[send_indices[planned.slot]];
            let spec = &specs[planned.slot];
            let request = match planned.point {
                Some(pi) => {
                    let point = rec.points[pi];
                    let factor = match speed {
                        Speed::Real => Some(1.0),
                        Speed::Factor(f) => Some(f),
                        Speed::Max => None,
                    };
                    if let Some(f) = factor {
                        let (_, t0, first_t) = match trajectory_start {
                            Some(s) if s.0 == planned.slot => s,
                            _ => {
                                let s = (planned.slot, Instant::now(), point.t);
                                trajectory_start = Some(s);
                                s
                            }
                        };
                        let due = t0 + Duration::from_secs_f64(((point.t - first_t) / f).max(0.0));
                        tokio::time::sleep_until(due).await;
                    }
                    // The seq restarts per trajectory (seq 0 carries the trajectory's options).
                    spec.request(pi as u64, to_wire(&point))
                }
                None => spec.end_request(rec.points.len() as u64),
            };
            let is_point = request.point.is_some();
            if sent_tx.send(Instant::now()).is_err() || sender.send(request).await.is_err() {
                break;
            }
            if is_point {
                sent_points += 1;
            }
            if speed == Speed::Max && ack_rx.recv().await.is_none() {
                break;
            }
        }
        // Dropping `sender` closes the request side.
        sent_points
    };
    let receive = async {
        let mut next = 0usize;
        while next < plan.len() {
            let response = match stream.next().await {
                Some(Ok(r)) => r,
                Some(Err(e)) => {
                    result.stream_error = Some(format!("{court_id}: {e}"));
                    break;
                }
                None => {
                    result.stream_error = Some(format!(
                        "{court_id}: stream closed after {next} of {} responses",
                        plan.len()
                    ));
                    break;
                }
            };
            let sent_at = sent_rx.recv().await;
            let planned = plan[next];
            next += 1;
            let _ = ack_tx.send(());
            let Some(pi) = planned.point else {
                result.closed += u64::from(matches!(
                    response.result,
                    Some(track_response::Result::Closed(_))
                ));
                continue;
            };
            result.responses += 1;
            bar.inc(1);
            if let Some(at) = sent_at {
                let us = at.elapsed().as_micros().clamp(1, 600_000_000) as u64;
                let _ = result.histogram.record(us);
            }
            let slot = planned.slot;
            match response.result {
                Some(track_response::Result::Prediction(p)) => {
                    let _ = result.compute.record(u64::from(p.compute_us).max(1));
                    match v1::PredictionStatus::try_from(p.status) {
                        Ok(v1::PredictionStatus::WarmingUp) => result.warming_up += 1,
                        Ok(v1::PredictionStatus::NotConverged) => result.not_converged += 1,
                        _ => result.ok += 1,
                    }
                    let wanted = match &keep[slot] {
                        None => replayed[slot].truth.is_some(),
                        Some(list) => list.contains(&pi),
                    };
                    if keep_intercepts[slot].binary_search(&pi).is_ok() {
                        replayed[slot].intercepts.insert(pi, p.intercepts.clone());
                        if p.carried_through_bounce {
                            replayed[slot].carried.insert(pi);
                        }
                    }
                    if wanted {
                        replayed[slot]
                            .predictions
                            .insert(pi, prediction_from_wire(&p));
                    }
                }
                Some(track_response::Result::Error(e)) => {
                    result.point_errors += 1;
                    let code = v1::ErrorCode::try_from(e.code)
                        .map(|c| c.as_str_name())
                        .unwrap_or("UNKNOWN");
                    *result.error_codes.entry(code.to_string()).or_default() += 1;
                    replayed[slot].failed.push(pi);
                }
                _ => {}
            }
        }
        // A broken stream leaves the sender waiting for acknowledgements: release it.
        drop(ack_tx);
    };
    let (sent_points, ()) = tokio::join!(send, receive);
    result.points_sent = sent_points;
    result.replayed = indices.into_iter().zip(replayed).collect();
    result
}
