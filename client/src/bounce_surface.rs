//! `balltraj bounce-surface`: a kind of surface's restitution and friction (a model's
//! `[surfaces.<name>]`) fitted to the bounces of recordings made on it. Each recording's first bounce
//! is observed (polynomial fits of the frames either side of its lowest point, meeting at the
//! contact: `bounce_predict::observe_bounce`); the spin going in is the Magnus vector of a physics fit
//! of the whole flight before it (the model's constants, a loose spin prior), over the ball's
//! `magnus_k`; the plane is fitted through the contacts; the two constants are those whose physical
//! impulse (the model's ball: radius, inertia) maps the velocities and spins going in onto the
//! velocities coming out best (`bounce_predict::fit_bounce_surface_with_spin`).
use std::path::{Path, PathBuf};

use balltraj_predictor::bounce_predict::{
    BounceModel, ObservedBounce, TablePlane, bounce_mse_with_spin, fit_bounce_surface_with_spin,
    fit_plane, observe_bounce,
};
use balltraj_predictor::model::{SeedModel, validate_surface_kind_name};
use balltraj_predictor::physics::Aero;
use balltraj_predictor::physics::bounce::Surface;
use balltraj_predictor::physics::fit::{PhysicsParams, PhysicsWarm, predict_physics_lm};
use balltraj_predictor::{Point, PredictOptions, Prediction};
use nalgebra::Vector3;

use crate::calibrate_auto::{CalibrateError, rewrite_model, rewrite_table_keys};
use crate::recording::Dataset;

/// How the bounces are observed.
#[derive(Debug, Clone)]
pub struct SurfaceFitOptions {
    /// The kind's name (`[surfaces.<kind>]`).
    pub kind: String,
    /// Frames fitted on each side of the lowest point.
    pub window: usize,
    /// Degree of those fits (2 or 3).
    pub degree: usize,
}

impl SurfaceFitOptions {
    pub fn new(kind: &str) -> Self {
        Self {
            kind: kind.to_owned(),
            window: 10,
            degree: 2,
        }
    }
}

/// What `bounce-surface` found.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SurfaceFit {
    pub kind: String,
    pub recordings: usize,
    /// Recordings whose first bounce was observed.
    pub bounces: usize,
    /// Of those, the ones whose flight before it was fitted, so that their spin going in is known
    /// (zero for the others).
    pub with_spin: usize,
    /// The plane through the contacts (`z0`, `slope_x`, `slope_y`).
    pub plane: [f64; 3],
    /// The model's own bounce constants the fit started from, and the fitted ones.
    pub start: [f64; 2],
    pub restitution: f64,
    pub friction: f64,
    /// Root mean square of the rebound velocity's error over the bounces (m/s), with the model's
    /// own constants and with the fitted ones.
    pub rms_start_mps: f64,
    pub rms_fitted_mps: f64,
}

/// Fits `opts.kind`'s restitution and friction to the first bounces of `dataset`'s recordings, for
/// `model`'s ball (which needs a `[bounce]`). Errors: a bad kind name, no bounce model, fewer than
/// three bounces observed (the plane needs three contacts), a fit that fails.
pub fn fit_surface_kind(
    dataset: &Dataset,
    model: &SeedModel,
    opts: &SurfaceFitOptions,
) -> Result<SurfaceFit, CalibrateError> {
    validate_surface_kind_name(&opts.kind).map_err(CalibrateError::Input)?;
    let Some(b) = model.bounce else {
        return Err(CalibrateError::Input(format!(
            "model {}/{} has no [bounce]: a kind of surface is for a ball that bounces",
            model.ball_type, model.version
        )));
    };
    let mut recordings = 0;
    let mut bounces: Vec<ObservedBounce> = Vec::new();
    let mut spins = Vec::new();
    let mut spun = 0;
    for r in dataset.recordings() {
        recordings += 1;
        let Some(o) = observe_bounce(&r.points, 0, opts.window, opts.degree) else {
            continue;
        };
        let spin = spin_going_in(model, &r.points[..o.lowest], o.t, b.magnus_k);
        spun += usize::from(spin.is_some());
        spins.push(spin.unwrap_or_else(Vector3::zeros));
        bounces.push(o);
    }
    let contacts: Vec<_> = bounces.iter().map(|o| o.pos).collect();
    let plane: TablePlane = fit_plane(&contacts).map_err(|e| {
        CalibrateError::Input(format!(
            "{} bounces observed in {recordings} recordings: no plane through their contacts ({e})",
            bounces.len()
        ))
    })?;
    let start = BounceModel {
        surface: Surface {
            restitution: b.restitution,
            friction: b.friction,
        },
        radius: b.radius,
        inertia_factor: b.inertia_factor,
        aero: Aero {
            drag_k: b.drag_k,
            magnus_k: b.magnus_k,
            spin_decay: b.spin_decay,
        },
    };
    let fitted = fit_bounce_surface_with_spin(&bounces, &spins, &plane, &start)
        .map_err(|e| CalibrateError::Input(format!("the fit of the bounces failed: {e}")))?;
    Ok(SurfaceFit {
        kind: opts.kind.clone(),
        recordings,
        bounces: bounces.len(),
        with_spin: spun,
        plane: [plane.a, plane.b, plane.c],
        start: [b.restitution, b.friction],
        // The grid's step is 0.0005: four decimals say all it knows.
        restitution: (fitted.surface.restitution * 1e4).round() / 1e4,
        friction: (fitted.surface.friction * 1e4).round() / 1e4,
        rms_start_mps: bounce_mse_with_spin(&bounces, &spins, &plane, &start).sqrt(),
        rms_fitted_mps: bounce_mse_with_spin(&bounces, &spins, &plane, &fitted).sqrt(),
    })
}

/// The spin (rad/s, world axes) of a flight going into its contact at `contact_t`: a physics fit
/// of all of `before` (the frames before the bounce; the model's drag and spin decay, the drag and
/// the Magnus vector fitted with loose priors, as `calibrate-auto --physics-priors` fits whole
/// flights), its Magnus vector decayed to the contact, over `magnus_k`. `None` when the fit fails
/// or the ball has no Magnus effect.
fn spin_going_in(
    model: &SeedModel,
    before: &[Point],
    contact_t: f64,
    magnus_k: f64,
) -> Option<Vector3<f64>> {
    if magnus_k <= 0.0 || before.len() < 8 {
        return None;
    }
    let params = PhysicsParams {
        window: usize::MAX,
        drag_prior_std: 1.0,
        magnus_prior_std: 10.0,
        ..PhysicsParams::from_model(model)
    };
    let opts = PredictOptions {
        horizon: 0.01,
        landing_z: -1e6,
        gravity: model.frame_gravity(),
        ..PredictOptions::default()
    };
    let mut warm = PhysicsWarm::default();
    let mut out = Prediction::default();
    predict_physics_lm(&params, before, &opts, &mut warm, &mut out).ok()?;
    let s = warm.world_state()?;
    let decay = (-params.spin_decay * (contact_t - s.t)).exp();
    let spin = s.magnus * decay / magnus_k;
    spin.iter().all(|c| c.is_finite()).then_some(spin)
}

const COMMENT: &str = "# Surface kind (bounce-surface --write):";

/// `text` (a model.toml) with `[surfaces.<kind>]` holding the fit, under a comment naming
/// `command`: the table's two keys replaced where it exists, else the table added at the end.
pub fn write_surface_kind(
    text: &str,
    fit: &SurfaceFit,
    command: &str,
) -> Result<String, CalibrateError> {
    let table = format!("surfaces.{}", fit.kind);
    let keys = format!(
        "{COMMENT}\n#   {} bounces of {} recordings ({} with their spin), rebound velocity rms {:.3} -> {:.3} m/s:\n#   {command}\nrestitution = {}\nfriction = {}\n",
        fit.bounces,
        fit.recordings,
        fit.with_spin,
        fit.rms_start_mps,
        fit.rms_fitted_mps,
        fit.restitution,
        fit.friction
    );
    if text.lines().any(|l| l.trim() == format!("[{table}]")) {
        rewrite_table_keys(
            text,
            &table,
            &["restitution", "friction"],
            COMMENT,
            &keys,
            &table,
            false,
        )
    } else {
        let mut out = text.trim_end().to_owned();
        out.push_str(&format!("\n\n[{table}]\n{keys}"));
        Ok(out)
    }
}

/// Writes the fit into `dir/model.toml` ([`write_surface_kind`]) and checks that the file loads
/// back into `model` with that kind.
pub fn write_surface_kind_model(
    dir: &Path,
    model: &SeedModel,
    fit: &SurfaceFit,
    command: &str,
) -> Result<PathBuf, CalibrateError> {
    let mut expected = model.clone();
    expected.surfaces.insert(
        fit.kind.clone(),
        Surface {
            restitution: fit.restitution,
            friction: fit.friction,
        },
    );
    rewrite_model(dir, &expected, "the model with this surface kind", |text| {
        write_surface_kind(text, fit, command)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::{Units, load_dataset};
    use crate::simulate::{SimulateOptions, simulate_dataset_on};

    fn tennis_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tennis/1")
    }

    /// Clean simulated tennis shots bouncing on the catalogue's clay: the fit, with each shot's
    /// spin going in, finds clay's restitution and friction (the shots' spin does not bias it), and
    /// `--write` adds the kind to a copy of the shipped model once, however often it runs.
    #[test]
    fn the_fit_finds_the_surface_the_shots_bounced_on_and_writes_it_once() {
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("data");
        simulate_dataset_on(
            &SimulateOptions::clean("tennis", 40, 3),
            Some("clay"),
            &data,
        )
        .unwrap();
        let ds = load_dataset(&data, Units::default()).unwrap();
        let dir = tmp.path().join("model");
        std::fs::create_dir_all(&dir).unwrap();
        for f in ["model.toml", "weights.safetensors"] {
            std::fs::copy(tennis_dir().join(f), dir.join(f)).unwrap();
        }
        let mut model = crate::calibrate_auto::load_model(&dir).unwrap();
        model.surfaces.clear();
        let text = std::fs::read_to_string(dir.join("model.toml")).unwrap();
        let cut = text
            .find("\n# Other kinds of court")
            .expect("the shipped kinds");
        std::fs::write(dir.join("model.toml"), &text[..cut]).unwrap();
        let fit = fit_surface_kind(&ds, &model, &SurfaceFitOptions::new("court7")).unwrap();
        let clay = balltraj_predictor::physics::balls::TENNIS_SURFACE_KINDS[0].1;
        assert_eq!((fit.bounces, fit.with_spin), (40, 40));
        assert!((fit.restitution - clay.restitution).abs() < 0.01, "{fit:?}");
        assert!((fit.friction - clay.friction).abs() < 0.01, "{fit:?}");
        assert!(fit.rms_fitted_mps < 0.5 * fit.rms_start_mps, "{fit:?}");
        write_surface_kind_model(&dir, &model, &fit, "cmd A").unwrap();
        let once = std::fs::read_to_string(dir.join("model.toml")).unwrap();
        let back = crate::calibrate_auto::load_model(&dir).unwrap();
        assert_eq!(back.surfaces["court7"].friction, fit.friction);
        write_surface_kind_model(&dir, &model, &fit, "cmd A").unwrap();
        assert_eq!(
            std::fs::read_to_string(dir.join("model.toml")).unwrap(),
            once
        );
        assert_eq!(once.matches("[surfaces.court7]").count(), 1);
        // Refused: a bad name, a ball without a bounce.
        assert!(fit_surface_kind(&ds, &model, &SurfaceFitOptions::new("Court 7")).is_err());
        let mut flat = model.clone();
        flat.bounce = None;
        flat.surfaces.clear();
        assert!(fit_surface_kind(&ds, &flat, &SurfaceFitOptions::new("x")).is_err());
    }
}
