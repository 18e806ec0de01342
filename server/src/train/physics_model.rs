//! `balltraj-server physics-model`: writes a registry entry for a ball from its physics alone (no
//! recordings, no training; `balltraj_predictor::physics_model`). The model serves auto, physics,
//! seed_free and parabola; seed, which needs a trained MLP, is refused for it.
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use balltraj_predictor::physics::balls::{CATALOGUE, ball_spec};
use balltraj_predictor::physics::bounce::Surface;
use balltraj_predictor::physics_model::{
    BallPhysics, DEFAULT_DRAG_PRIOR_FRACTION, DEFAULT_SPIN_STD, physics_model,
};

use super::TrainError;

/// Flags of `balltraj-server physics-model`.
#[derive(Debug, Clone, clap::Args)]
pub struct PhysicsModelArgs {
    /// Registry key of the new ball type (the model's `ball_type`).
    #[arg(long)]
    pub ball: String,
    /// Output folder, `models/<ball_type>/<version>`; created if missing. It must not hold a
    /// model.toml already (unless --force) nor a weights.safetensors.
    #[arg(long)]
    pub out: PathBuf,
    /// Model version (the folder's name in the registry).
    #[arg(long, default_value = "1")]
    pub version: String,
    /// Start from a catalogue ball's published constants (badminton, table_tennis, tennis,
    /// pickleball, throw, volleyball); the flags below override them. Without it --mass,
    /// --radius and --drag-coefficient (or --terminal-speed) are required.
    #[arg(long)]
    pub like: Option<String>,
    /// Mass, kg.
    #[arg(long)]
    pub mass: Option<f64>,
    /// Radius, m.
    #[arg(long)]
    pub radius: Option<f64>,
    /// Drag coefficient C_D (air density 1.20 kg/m^3).
    #[arg(long)]
    pub drag_coefficient: Option<f64>,
    /// Measured terminal speed, m/s, instead of a drag coefficient.
    #[arg(long, conflicts_with = "drag_coefficient")]
    pub terminal_speed: Option<f64>,
    /// Slope of the lift coefficient against the spin parameter (1 for a smooth ball; 0: no Magnus
    /// force). Default 1 without --like.
    #[arg(long)]
    pub lift_slope: Option<f64>,
    /// Spin decay in flight, 1/s (default 0 without --like).
    #[arg(long)]
    pub spin_decay: Option<f64>,
    /// Moment of inertia as a fraction of m r^2 (2/3 thin shell, 2/5 solid; default 2/3 without
    /// --like).
    #[arg(long)]
    pub inertia_factor: Option<f64>,
    /// Normal coefficient of restitution on the playing surface; with --friction it gives the model a
    /// bounce. Without either (and without --like) predictions stop at the landing.
    #[arg(long)]
    pub restitution: Option<f64>,
    /// Coulomb friction coefficient on the playing surface.
    #[arg(long)]
    pub friction: Option<f64>,
    /// No bounce model, even with --like.
    #[arg(long)]
    pub no_bounce: bool,
    /// The playing surface as the cameras see it, when measured: the plane of the ball's centre at
    /// contact, z = Z0 + SX x + SY y (metres), as "Z0,SX,SY". The bounce's default surface (a
    /// request's or the court's surface still comes first).
    #[arg(long, value_name = "Z0,SX,SY", value_parser = parse_surface, allow_hyphen_values = true)]
    pub surface: Option<balltraj_predictor::model::SurfacePlane>,
    /// The surface is level in reality (a table): gravity is taken along its downward normal, so a
    /// tilted camera frame costs nothing.
    #[arg(long)]
    pub level_surface: bool,
    /// Another kind of surface the ball bounces on, as NAME,RESTITUTION,FRICTION (e.g.
    /// carpet,0.7,0.5; a name of a-z, 0-9, _ and -): a court or request may then name it. Repeat
    /// for more; one named like a catalogue kind (--like tennis: clay, grass) replaces it. Needs a
    /// bounce.
    #[arg(long, value_name = "NAME,E,MU", value_parser = parse_surface_kind)]
    pub surface_kind: Vec<(String, Surface)>,
    /// Leave out the catalogue ball's kinds of surface (--like tennis: clay and grass).
    #[arg(long)]
    pub no_surface_kinds: bool,
    /// Prior std of the spin, rad/s per component: how much spin the fit expects before the points
    /// say otherwise.
    #[arg(long, default_value_t = DEFAULT_SPIN_STD)]
    pub spin_std: f64,
    /// Prior std of the drag as a fraction of the published value: the fit adapts the drag per
    /// flight within about this much.
    #[arg(long, default_value_t = DEFAULT_DRAG_PRIOR_FRACTION)]
    pub drag_prior_fraction: f64,
    /// The cameras' noise: std of one observed coordinate, m.
    #[arg(long, default_value_t = 0.002)]
    pub position_std: f64,
    /// The physics fit's window, points: 25 won on both real data sets (their flights' drag and spin
    /// drift); flights that keep them (the simulator's) are predicted better from 200.
    #[arg(long, default_value_t = balltraj_predictor::physics::fit::DEFAULT_WINDOW)]
    pub physics_window: usize,
    /// Landing plane (the ball centre's height at contact) when a trajectory names none, m. Default:
    /// the radius (a floor at z = 0).
    #[arg(long)]
    pub landing_z: Option<f64>,
    /// Replace an existing model.toml in --out.
    #[arg(long)]
    pub force: bool,
    /// Free text for the provenance: where the constants come from.
    #[arg(long, default_value = "")]
    pub notes: String,
}

/// `--surface Z0,SX,SY`.
fn parse_surface(s: &str) -> Result<balltraj_predictor::model::SurfacePlane, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{s:?}: {e} (expected Z0,SX,SY in metres)"))?;
    match v[..] {
        [z0, slope_x, slope_y] => Ok(balltraj_predictor::model::SurfacePlane {
            z0,
            slope_x,
            slope_y,
        }),
        _ => Err(format!("{s:?}: expected three numbers, Z0,SX,SY")),
    }
}

/// `--surface-kind NAME,E,MU`.
fn parse_surface_kind(s: &str) -> Result<(String, Surface), String> {
    let shown: String = s.chars().take(80).collect();
    let [name, e, mu] = s.split(',').collect::<Vec<_>>()[..] else {
        return Err(format!("{shown:?}: expected NAME,RESTITUTION,FRICTION"));
    };
    let name = name.trim();
    balltraj_predictor::model::validate_surface_kind_name(name)
        .map_err(|e| format!("{shown:?}: {e}"))?;
    let number = |what: &str, v: &str| -> Result<f64, String> {
        let x = v
            .trim()
            .parse::<f64>()
            .map_err(|e| format!("{shown:?}: the {what} {v:?}: {e}"))?;
        if x.is_finite() && (0.0..=1.0).contains(&x) {
            Ok(x)
        } else {
            Err(format!(
                "{shown:?}: the {what} must be within [0, 1] (got {x})"
            ))
        }
    };
    Ok((
        name.to_string(),
        Surface {
            restitution: number("restitution", e)?,
            friction: number("friction", mu)?,
        },
    ))
}

/// Runs the subcommand: prints what it wrote, or the reason it did not.
pub fn run(args: PhysicsModelArgs) -> ExitCode {
    match write(&args) {
        Ok(path) => {
            println!("wrote {}", path.display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("balltraj-server physics-model: {e}");
            ExitCode::FAILURE
        }
    }
}

/// The description the flags give.
pub fn ball_physics(args: &PhysicsModelArgs) -> Result<BallPhysics, TrainError> {
    let bad = |reason: String| TrainError::Data(reason);
    let mut ball = match &args.like {
        Some(name) => {
            let spec = ball_spec(name).ok_or_else(|| {
                let known: Vec<&str> = CATALOGUE.iter().map(|b| b.ball_type).collect();
                bad(format!(
                    "--like {name}: not in the catalogue (known: {})",
                    known.join(", ")
                ))
            })?;
            BallPhysics::from_catalogue(&spec)
        }
        None => {
            let need = |v: Option<f64>, flag: &str| {
                v.ok_or_else(|| bad(format!("{flag} is required without --like")))
            };
            let radius = need(args.radius, "--radius")?;
            if args.drag_coefficient.is_none() && args.terminal_speed.is_none() {
                return Err(bad(
                    "--drag-coefficient (or --terminal-speed) is required without --like".into(),
                ));
            }
            BallPhysics {
                ball_type: String::new(),
                version: String::new(),
                mass: need(args.mass, "--mass")?,
                radius,
                drag_coefficient: 0.0,
                terminal_speed: None,
                lift_slope: 1.0,
                spin_decay: 0.0,
                inertia_factor: 2.0 / 3.0,
                bounce: None,
                surface: None,
                level_surface: false,
                surface_kinds: Vec::new(),
                spin_std: DEFAULT_SPIN_STD,
                drag_prior_fraction: DEFAULT_DRAG_PRIOR_FRACTION,
                position_std: 0.002,
                physics_window: balltraj_predictor::physics::fit::DEFAULT_WINDOW,
                default_landing_z: radius,
                created: String::new(),
                notes: String::new(),
            }
        }
    };
    ball.ball_type = args.ball.clone();
    ball.version = args.version.clone();
    if let Some(v) = args.mass {
        ball.mass = v;
    }
    if let Some(v) = args.radius {
        ball.radius = v;
        ball.default_landing_z = v;
    }
    if let Some(v) = args.drag_coefficient {
        ball.drag_coefficient = v;
        ball.terminal_speed = None;
    }
    if let Some(v) = args.terminal_speed {
        ball.terminal_speed = Some(v);
    }
    if let Some(v) = args.lift_slope {
        ball.lift_slope = v;
    }
    if let Some(v) = args.spin_decay {
        ball.spin_decay = v;
    }
    if let Some(v) = args.inertia_factor {
        ball.inertia_factor = v;
    }
    ball.bounce = match (args.restitution, args.friction, ball.bounce) {
        (Some(restitution), Some(friction), _) => Some(Surface {
            restitution,
            friction,
        }),
        (Some(restitution), None, Some(s)) => Some(Surface { restitution, ..s }),
        (None, Some(friction), Some(s)) => Some(Surface { friction, ..s }),
        (Some(_), None, None) | (None, Some(_), None) => {
            return Err(bad(
                "--restitution and --friction go together without --like".into(),
            ));
        }
        (None, None, s) => s,
    };
    if args.no_bounce {
        ball.bounce = None;
    }
    ball.surface = args.surface;
    ball.level_surface = args.level_surface;
    if args.no_surface_kinds {
        ball.surface_kinds.clear();
    }
    for (name, kind) in &args.surface_kind {
        ball.surface_kinds.retain(|(n, _)| n != name);
        ball.surface_kinds.push((name.clone(), *kind));
    }
    if ball.bounce.is_none() && !args.surface_kind.is_empty() {
        return Err(bad(
            "--surface-kind needs a bounce (--restitution and --friction, or --like without --no-bounce)"
                .into(),
        ));
    }
    if let Some(s) = ball.bounce {
        for (flag, v) in [("--restitution", s.restitution), ("--friction", s.friction)] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(bad(format!("{flag} must be within [0, 1] (got {v})")));
            }
        }
    }
    ball.spin_std = args.spin_std;
    ball.drag_prior_fraction = args.drag_prior_fraction;
    ball.position_std = args.position_std;
    ball.physics_window = args.physics_window;
    if let Some(z) = args.landing_z {
        ball.default_landing_z = z;
    }
    ball.created = super::cli::today();
    ball.notes = if args.notes.is_empty() {
        "written by balltraj-server physics-model".to_string()
    } else {
        args.notes.clone()
    };
    Ok(ball)
}

/// The last component of `p`, when it is valid UTF-8.
fn file_name(p: Option<&Path>) -> Option<&str> {
    p.and_then(Path::file_name).and_then(|n| n.to_str())
}

/// Builds the model and writes `<out>/model.toml`; returns its path.
pub fn write(args: &PhysicsModelArgs) -> Result<PathBuf, TrainError> {
    let ball = ball_physics(args)?;
    let model = physics_model(&ball).map_err(|e| TrainError::Model(e.to_string()))?;
    let (toml, weights) = model
        .to_parts()
        .map_err(|e| TrainError::Model(e.to_string()))?;
    debug_assert!(weights.is_empty(), "a physics model has no weights");
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e: std::io::Error| TrainError::Io {
            path,
            reason: e.to_string(),
        }
    };
    let out = &args.out;
    // The registry reads <root>/<ball_type>/<version>/ and refuses a model whose names differ.
    if file_name(Some(out)) != Some(args.version.as_str())
        || file_name(out.parent()) != Some(args.ball.as_str())
    {
        return Err(TrainError::Io {
            path: out.clone(),
            reason: format!(
                "the registry reads <registry>/<ball_type>/<version>/: --out should end in {}/{}",
                args.ball, args.version
            ),
        });
    }
    let weights_path = out.join("weights.safetensors");
    if weights_path.exists() {
        return Err(TrainError::Io {
            path: weights_path,
            reason: "a model of the ball's physics alone has no weights file: remove it, or \
                     choose another --out"
                .into(),
        });
    }
    let toml_path = out.join("model.toml");
    if toml_path.exists() && !args.force {
        return Err(TrainError::Io {
            path: toml_path,
            reason: "exists already (--force replaces it)".into(),
        });
    }
    std::fs::create_dir_all(out).map_err(io(out))?;
    let header = "# Written by `balltraj-server physics-model` (server/src/train/physics_model.rs): a model of the\n\
                  # ball's physics alone, trained on no flights. It has no seed network: method seed is refused\n\
                  # for it; auto, physics, seed_free and parabola serve. Its stated spreads are not calibrated:\n\
                  # once there are recordings, run `balltraj calibrate-auto --physics-priors`, `--uncertainty`\n\
                  # and `balltraj rebound-spread` on them.\n";
    std::fs::write(&toml_path, format!("{header}{toml}")).map_err(io(&toml_path))?;
    Ok(toml_path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: PhysicsModelArgs,
    }

    fn args(flags: &[&str]) -> PhysicsModelArgs {
        let mut v = vec!["physics-model"];
        v.extend_from_slice(flags);
        Cli::try_parse_from(v).unwrap().args
    }

    /// A catalogue ball's kinds of surface go into its model, a flag adds one or replaces one, and
    /// a model without a bounce has none; bad kinds are refused with their reason.
    #[test]
    fn the_catalogue_balls_kinds_of_surface_go_into_the_model() {
        let base = ["--ball", "tennis", "--out", "/x", "--like", "tennis"];
        let kinds = |extra: &[&str]| {
            let flags: Vec<&str> = base.iter().chain(extra).copied().collect();
            let m = physics_model(&ball_physics(&args(&flags)).unwrap()).unwrap();
            m.surfaces
                .iter()
                .map(|(n, s)| (n.clone(), s.restitution, s.friction))
                .collect::<Vec<_>>()
        };
        assert_eq!(
            kinds(&[]),
            vec![
                ("clay".to_string(), 0.783, 0.65),
                ("grass".to_string(), 0.717, 0.55)
            ]
        );
        assert_eq!(
            kinds(&[
                "--surface-kind",
                "carpet,0.7,0.5",
                "--surface-kind",
                "clay,0.8,0.7"
            ]),
            vec![
                ("carpet".to_string(), 0.7, 0.5),
                ("clay".to_string(), 0.8, 0.7),
                ("grass".to_string(), 0.717, 0.55)
            ]
        );
        assert_eq!(
            kinds(&["--no-surface-kinds", "--surface-kind", "carpet,0.7,0.5"]),
            vec![("carpet".to_string(), 0.7, 0.5)]
        );
        assert!(kinds(&["--no-bounce"]).is_empty());
        // Written, they load back.
        let m = physics_model(&ball_physics(&args(&base)).unwrap()).unwrap();
        let (toml, weights) = m.to_parts().unwrap();
        assert!(toml.contains("[surfaces.clay]"), "{toml}");
        assert_eq!(
            balltraj_predictor::model::SeedModel::from_parts(&toml, &weights)
                .unwrap()
                .surfaces,
            m.surfaces
        );
        let e = ball_physics(&args(&[
            "--ball",
            "x",
            "--out",
            "/x",
            "--like",
            "tennis",
            "--no-bounce",
            "--surface-kind",
            "carpet,0.7,0.5",
        ]))
        .unwrap_err()
        .to_string();
        assert!(e.contains("needs a bounce"), "{e}");
        for bad in [
            "Carpet,0.7,0.5",
            "carpet,0.7",
            "carpet,1.5,0.5",
            "carpet,0.7,x",
        ] {
            let mut v = vec!["physics-model"];
            v.extend_from_slice(&base);
            v.extend_from_slice(&["--surface-kind", bad]);
            assert!(Cli::try_parse_from(v).is_err(), "{bad}");
        }
    }

    #[test]
    fn flags_override_the_catalogue_and_missing_constants_are_named() {
        let b = ball_physics(&args(&[
            "--ball",
            "padel",
            "--out",
            "/x",
            "--like",
            "tennis",
            "--mass",
            "0.058",
            "--restitution",
            "0.7",
        ]))
        .unwrap();
        assert_eq!((b.ball_type.as_str(), b.mass), ("padel", 0.058));
        assert_eq!(
            b.bounce.map(|s| (s.restitution, s.friction)),
            Some((0.7, 0.6))
        );
        let e = ball_physics(&args(&[
            "--ball", "squash", "--out", "/x", "--mass", "0.024",
        ]))
        .unwrap_err()
        .to_string();
        assert!(e.contains("--radius is required"), "{e}");
        let e = ball_physics(&args(&[
            "--ball", "squash", "--out", "/x", "--mass", "0.024", "--radius", "0.02",
        ]))
        .unwrap_err()
        .to_string();
        assert!(e.contains("--drag-coefficient"), "{e}");
        let e = ball_physics(&args(&["--ball", "x", "--out", "/x", "--like", "golf"]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("not in the catalogue") && e.contains("tennis"),
            "{e}"
        );
        let b = ball_physics(&args(&[
            "--ball",
            "squash",
            "--out",
            "/x",
            "--mass",
            "0.024",
            "--radius",
            "0.02",
            "--drag-coefficient",
            "0.5",
            "--restitution",
            "0.3",
            "--friction",
            "0.4",
        ]))
        .unwrap();
        assert_eq!(b.bounce.map(|s| s.friction), Some(0.4));
        assert_eq!(b.default_landing_z, 0.02);
        let e = ball_physics(&args(&[
            "--ball",
            "squash",
            "--out",
            "/x",
            "--mass",
            "0.024",
            "--radius",
            "0.02",
            "--drag-coefficient",
            "0.5",
            "--restitution",
            "1.5",
            "--friction",
            "0.4",
        ]))
        .unwrap_err()
        .to_string();
        assert!(e.contains("--restitution must be within [0, 1]"), "{e}");
        let b = ball_physics(&args(&[
            "--ball",
            "table_tennis",
            "--out",
            "/x",
            "--like",
            "table_tennis",
            "--surface",
            "0.039,-0.041,-0.017",
            "--level-surface",
        ]))
        .unwrap();
        let s = b.surface.unwrap();
        assert_eq!((s.z0, s.slope_x, s.slope_y), (0.039, -0.041, -0.017));
        assert!(b.level_surface);
        // A plane below z = 0 parses as a value, not as a flag.
        let low = args(&[
            "--ball",
            "x",
            "--out",
            "/x",
            "--like",
            "tennis",
            "--surface",
            "-0.1,0.02,0",
        ]);
        assert_eq!(low.surface.map(|s| s.z0), Some(-0.1));
        let parsed = <Cli as Parser>::try_parse_from([
            "physics-model",
            "--ball",
            "x",
            "--out",
            "/x",
            "--surface",
            "0.1,2",
        ]);
        assert!(parsed.is_err());
    }

    #[test]
    fn it_writes_a_model_toml_the_parser_reads_and_refuses_to_overwrite() {
        let dir =
            std::env::temp_dir().join(format!("balltraj-physics-model-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let out = dir.join("squash/1");
        let out_s = out.to_str().unwrap();
        let a = args(&[
            "--ball",
            "squash",
            "--out",
            out_s,
            "--mass",
            "0.024",
            "--radius",
            "0.02",
            "--drag-coefficient",
            "0.5",
        ]);
        let path = write(&a).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let m = balltraj_predictor::model::SeedModel::from_parts(&text, &[]).unwrap();
        assert!(m.net.is_none() && m.bounce.is_none());
        assert_eq!(m.ball_type, "squash");
        let e = write(&a).unwrap_err().to_string();
        assert!(e.contains("exists already"), "{e}");
        let mut elsewhere = a.clone();
        elsewhere.out = dir.join("squash/2");
        let e = write(&elsewhere).unwrap_err().to_string();
        assert!(e.contains("--out should end in squash/1"), "{e}");
        let mut forced = a.clone();
        forced.force = true;
        write(&forced).unwrap();
        std::fs::write(out.join("weights.safetensors"), b"x").unwrap();
        let e = write(&forced).unwrap_err().to_string();
        assert!(e.contains("has no weights file"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
