//! `balltraj bounce-map`: learns the served bounce's linear bounce map (`[bounce.map]` of
//! model.toml, `balltraj_predictor::rebound`) from training shots of tt-aarinkhadpe. Inputs are the
//! served chain's own contact states: each training shot's first `observe` points streamed through
//! the predictor in process as a session does (the model's method, its `[bounce]` surface, the
//! server's default step and horizon), and the state going into the bounce that the continuation
//! computes from that prediction (`rebound::BounceSetup::finish` with the physical bounce).
//! Targets are the rebound's velocity and Magnus vector fitted to the shot's observed post-bounce
//! frames (`crossing::fitted_rebounds`, the offline spin chain's fit). The least squares is
//! `rebound::fit_bounce_map`, in each contact's own axes. Training-path code: it allocates.
//! It owns no CLI parsing; `render_map` and `write_map` give the TOML.
use std::path::Path;

use balltraj_predictor::model::{BounceMap, SeedModel};
use balltraj_predictor::rebound::{BounceSetup, Continuation, MapSample, fit_bounce_map};
use balltraj_predictor::{Method, PredictOptions, Prediction, WarmStart, predict};
use nalgebra::Vector3;
use serde::Serialize;

use crate::crossing::{CrossingError, fitted_rebounds};

/// What to learn from.
#[derive(Debug, Clone, PartialEq)]
pub struct BounceMapOptions {
    /// The folds (tt-aarinkhadpe `cv_fold`) whose shots are learned from: the training folds only.
    pub folds: Vec<usize>,
    /// Points of each shot streamed to the predictor (the served protocol's `--observe`).
    pub observe: usize,
    /// Ridge penalty on the standardised inputs (`bounce_predict::Ridge`).
    pub lambda: f64,
    /// The method whose prediction gives the contact state (the served default: physics).
    pub method: Method,
    /// Prediction grid and horizon (the server's defaults: 5 ms, 2 s).
    pub step: f64,
    pub horizon: f64,
}

impl Default for BounceMapOptions {
    fn default() -> Self {
        Self {
            folds: vec![0, 1, 2, 3],
            observe: 20,
            lambda: 1e-3,
            method: Method::Physics,
            step: 0.005,
            horizon: 2.0,
        }
    }
}

/// The learned map and how well it and the physical bounce fit the training rebounds.
#[derive(Debug, Clone, Serialize)]
pub struct BounceMapReport {
    /// Shots of the folds with a fitted rebound.
    pub shots: usize,
    /// Of those, shots whose served prediction gave a contact (the map's rows).
    pub rows: usize,
    pub folds: Vec<usize>,
    pub observe: usize,
    pub lambda: f64,
    pub method: String,
    /// RMS (per shot, 3D) of the rebound velocity against the fitted rebound, m/s: the model's
    /// physical bounce, and the learned map (in sample).
    pub rms_physical_m_per_s: f64,
    pub rms_map_m_per_s: f64,
    #[serde(skip)]
    pub map: BounceMap,
    pub rows_table: [[f64; 7]; 6],
}

/// The `[bounce]` of `model`, which a learner of the served bounce needs (`purpose` says what for,
/// in the error), checking that `observe` points are enough for the predictor.
pub fn served_bounce_params(
    model: &SeedModel,
    observe: usize,
    purpose: &str,
) -> Result<balltraj_predictor::model::BounceParams, CrossingError> {
    let Some(bounce) = model.bounce else {
        return Err(CrossingError::Data(format!(
            "model {}/{} has no [bounce] to {purpose}",
            model.ball_type, model.version
        )));
    };
    if observe < balltraj_predictor::seed::MIN_POINTS {
        return Err(CrossingError::Data(format!(
            "--observe {observe} is below the predictor's minimum of {}",
            balltraj_predictor::seed::MIN_POINTS
        )));
    }
    Ok(bounce)
}

/// How a session serves `model` with `bounce` in process: the bounce setup (its default surface,
/// the model's frame gravity) and the prediction options (`method`, the model's landing height,
/// the grid `step` and `horizon`).
pub fn served_setup(
    model: &SeedModel,
    bounce: balltraj_predictor::model::BounceParams,
    method: Method,
    step: f64,
    horizon: f64,
) -> (BounceSetup, PredictOptions) {
    let setup = BounceSetup {
        surface: bounce.surface.map(|s| s.plane()),
        bounce: Some(bounce),
        gravity: model.frame_gravity(),
        own_surface: true,
    };
    let popts = PredictOptions {
        method,
        landing_z: model.default_landing_z,
        step,
        horizon,
        ..PredictOptions::default()
    };
    (setup, popts)
}

/// The served chain on `points`, in process: streamed as a session does (one prediction per point
/// from the predictor's minimum on, the warm start carried along), each prediction continued through
/// its bounce by `setup`. The continuation after the last point, or `None` when that prediction
/// failed.
pub fn served_bounce(
    model: &SeedModel,
    setup: &BounceSetup,
    popts: &PredictOptions,
    points: &[balltraj_predictor::Point],
) -> Option<Continuation> {
    let mut warm = WarmStart::default();
    let mut pred = Prediction::default();
    let mut cont = Continuation::default();
    let mut ok = false;
    for k in balltraj_predictor::seed::MIN_POINTS..=points.len() {
        let run = setup.run_options(popts, &points[..k]);
        ok = predict(model, &points[..k], &run, &mut warm, &mut pred).is_ok();
        if ok {
            setup.finish(model, popts, &points[..k], &warm, &mut pred, &mut cont);
        }
    }
    ok.then_some(cont)
}

/// Learns the map for `model` (which must have a `[bounce]`) from the shots of `opts.folds` of the
/// tt-aarinkhadpe data set at `data`.
pub fn learn_bounce_map(
    data: &Path,
    model: &SeedModel,
    opts: &BounceMapOptions,
) -> Result<BounceMapReport, CrossingError> {
    let physical = served_bounce_params(model, opts.observe, "learn a map for")?;
    let physical = balltraj_predictor::model::BounceParams {
        map: None,
        ..physical
    };
    // The physical bounce as it is: the model's rebound correction was learned on top of its map
    // and would be added to the physical rebound velocities compared below (the map's inputs, the
    // contact states, do not depend on it).
    let model = &SeedModel {
        rebound_correction: Vec::new(),
        ..model.clone()
    };
    let (setup, popts) = served_setup(model, physical, opts.method, opts.step, opts.horizon);
    let shots: Vec<_> = fitted_rebounds(data, opts.observe)?
        .into_iter()
        .filter(|s| opts.folds.contains(&s.fold))
        .collect();
    let mut samples = Vec::new();
    let mut physical_out = Vec::new();
    for shot in &shots {
        let obs = &shot.points[..opts.observe.min(shot.points.len())];
        let Some(c) = served_bounce(model, &setup, &popts, obs).and_then(|cont| cont.contact)
        else {
            continue;
        };
        samples.push(MapSample {
            vel_in: c.vel_in,
            magnus_in: c.spin_in * physical.magnus_k,
            vel_out: shot.rebound.vel,
            magnus_out: shot.rebound.magnus,
        });
        physical_out.push(c.vel_out);
    }
    let map = fit_bounce_map(&samples, opts.lambda)
        .map_err(|e| CrossingError::Data(format!("bounce map: {e}")))?;
    let rms = |pred: &mut dyn FnMut(&MapSample, usize) -> Vector3<f64>| {
        let n = samples.len().max(1) as f64;
        (samples
            .iter()
            .enumerate()
            .map(|(i, s)| (pred(s, i) - s.vel_out).norm_squared())
            .sum::<f64>()
            / n)
            .sqrt()
    };
    let rms_physical = rms(&mut |_, i| physical_out[i]);
    let rms_map = rms(&mut |s, _| {
        let r = balltraj_predictor::rebound::contact_axes(&s.vel_in);
        let (v, m) = (r * s.vel_in, r * s.magnus_in);
        let (v, _) = map.apply(&[v.x, v.y, v.z], &[m.x, m.y, m.z]);
        r.inverse() * Vector3::from(v)
    });
    Ok(BounceMapReport {
        shots: shots.len(),
        rows: samples.len(),
        folds: opts.folds.clone(),
        observe: opts.observe,
        lambda: opts.lambda,
        method: opts.method.as_str().to_string(),
        rms_physical_m_per_s: rms_physical,
        rms_map_m_per_s: rms_map,
        map,
        rows_table: map.rows,
    })
}

/// The `[bounce.map]` table of `report`, with a comment naming the command and its inputs.
pub fn render_map(report: &BounceMapReport, command: &str) -> String {
    let folds: Vec<String> = report.folds.iter().map(|f| f.to_string()).collect();
    let mut s = format!(
        "# The learned bounce map (predictor/MODEL_FORMAT.md), written by\n# `{command}`\n\
         # from {} training shots (tt-aarinkhadpe cv folds {}): inputs the served {} method's contact\n\
         # states from their first {} points, targets their fitted rebounds; ridge lambda {};\n\
         # rebound-velocity rms {:.3} m/s (the physical bounce: {:.3}).\n[bounce.map]\nrows = [\n",
        report.rows,
        folds.join(", "),
        report.method,
        report.observe,
        report.lambda,
        report.rms_map_m_per_s,
        report.rms_physical_m_per_s,
    );
    for row in &report.map.rows {
        let cells: Vec<String> = row.iter().map(|c| format!("{c:.6e}")).collect();
        s.push_str(&format!("    [{}],\n", cells.join(", ")));
    }
    s.push_str("]\n");
    s
}

/// `toml` (a model.toml with a `[bounce]` table) with its `[bounce.map]` table, and the comment
/// lines right above it, replaced by `table` (or `table` added at the end of the `[bounce]` part,
/// before the next table that is not a `[bounce.*]` one). Nothing else is touched.
pub fn write_map(toml: &str, table: &str) -> Result<String, CrossingError> {
    let lines: Vec<&str> = toml.lines().collect();
    let header = crate::recording::is_toml_table_header;
    let is_bounce = |l: &str| {
        let t = l.trim();
        t == "[bounce]" || t.starts_with("[bounce.")
    };
    let Some(start) = lines.iter().position(|l| l.trim() == "[bounce]") else {
        return Err(CrossingError::Data(
            "model.toml has no [bounce] table".into(),
        ));
    };
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    let mut inserted = false;
    while i < lines.len() {
        let l = lines[i];
        if l.trim() == "[bounce.map]" {
            // Drop the old table and its comment block; the next table's comments stay with it.
            let (keep, next) = crate::recording::drop_toml_table(&lines, i, &mut out);
            out.extend(table.lines().map(str::to_string));
            out.push(String::new());
            out.extend(lines[keep..next].iter().map(|s| s.to_string()));
            inserted = true;
            i = next;
            continue;
        }
        if !inserted && i > start && header(l) && !is_bounce(l) {
            // The end of the [bounce] part: put the map before this table's comment block.
            let mut keep = Vec::new();
            while out.last().is_some_and(|p| p.trim_start().starts_with('#')) {
                keep.push(out.pop().unwrap_or_default());
            }
            out.extend(table.lines().map(str::to_string));
            out.push(String::new());
            out.extend(keep.into_iter().rev());
            inserted = true;
        }
        out.push(l.to_string());
        i += 1;
    }
    if !inserted {
        out.push(String::new());
        out.extend(table.lines().map(str::to_string));
    }
    let mut s = out.join("\n");
    s.push('\n');
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    const TOML: &str = "format = 1\n[bounce]\nrestitution = 0.9\n\n[bounce.surface]\nz0 = 0.0\n\n# The auto method\n[auto]\nx = 1\n";

    fn report(bias: f64) -> BounceMapReport {
        let mut rows = [[0.0; 7]; 6];
        rows[2][6] = bias;
        let map = BounceMap { rows };
        BounceMapReport {
            shots: 10,
            rows: 9,
            folds: vec![0, 1],
            observe: 20,
            lambda: 0.001,
            method: "physics".into(),
            rms_physical_m_per_s: 0.5,
            rms_map_m_per_s: 0.3,
            map,
            rows_table: rows,
        }
    }

    #[test]
    fn the_map_goes_into_the_bounce_part_and_replaces_an_old_one() {
        let once = write_map(TOML, &render_map(&report(1.0), "cmd")).expect("has [bounce]");
        assert!(once.contains("[bounce.map]"));
        assert!(once.find("[bounce.map]") < once.find("# The auto method"));
        assert!(
            once.ends_with("# The auto method\n[auto]\nx = 1\n"),
            "{once}"
        );
        let parsed: toml::Value = toml::from_str(&once).expect("valid TOML");
        assert_eq!(parsed["bounce"]["map"]["rows"][2][6].as_float(), Some(1.0));
        assert_eq!(parsed["bounce"]["surface"]["z0"].as_float(), Some(0.0));
        let twice = write_map(&once, &render_map(&report(2.0), "cmd")).expect("has [bounce]");
        assert_eq!(twice.lines().filter(|l| *l == "[bounce.map]").count(), 1);
        assert_eq!(twice.matches("# The learned bounce map").count(), 1);
        let parsed: toml::Value = toml::from_str(&twice).expect("valid TOML");
        assert_eq!(parsed["bounce"]["map"]["rows"][2][6].as_float(), Some(2.0));
        assert_eq!(parsed["auto"]["x"].as_integer(), Some(1));
        assert!(write_map("format = 1\n", "x").is_err());
    }
}
