//! A model of a ball from its physics alone: no recordings, no training. The seed paper needs one
//! trained MLP per ball type; a ball nobody has recorded yet (a new sport, a new ball of an old one)
//! can still be served by the methods that need no network (auto, physics, seed_free, parabola) from
//! what its maker publishes: mass, size, drag and lift coefficients, and how it bounces.
//!
//! [`physics_model`] turns such a description into a [`SeedModel`] without the seed network (pure;
//! `balltraj-server physics-model` writes it into a registry directory). What it cannot know without
//! flights, it takes loosely: the spin (a Gaussian prior around no spin, `spin_std` wide), the drag
//! (fitted per flight within `drag_prior_fraction` of the published value), and the seed forms'
//! constants `c_y2`, `c_z3` (physical guesses from the drag, not calibrated).
use crate::model::{
    AutoConstants, BallConstants, BounceParams, PhysicsConstants, Provenance, SeedModel, SpinIn,
    Validation,
};
use crate::physics::balls::BallSpec;
use crate::physics::bounce::Surface;
use crate::units::G;

/// A ball as its maker describes it, plus what the fit should assume about its flights.
#[derive(Debug, Clone, PartialEq)]
pub struct BallPhysics {
    /// Registry key, e.g. `squash`.
    pub ball_type: String,
    pub version: String,
    /// kg.
    pub mass: f64,
    /// m.
    pub radius: f64,
    /// Drag coefficient C_D (ignored when `terminal_speed` is given).
    pub drag_coefficient: f64,
    /// A measured terminal speed, m/s, where that is how the drag is known (a shuttlecock).
    pub terminal_speed: Option<f64>,
    /// Slope of the lift coefficient against the spin parameter r |spin| / |v| (0: no Magnus force).
    pub lift_slope: f64,
    /// Spin decay in flight, 1/s.
    pub spin_decay: f64,
    /// I / (m r^2).
    pub inertia_factor: f64,
    /// How it bounces on its surface (restitution, friction); `None`: predictions stop at the landing.
    pub bounce: Option<Surface>,
    /// The court's or table's plane as the cameras see it (the ball centre's contact plane), when
    /// measured: the bounce's default surface (a request's or court's surface still comes first).
    pub surface: Option<crate::model::SurfacePlane>,
    /// The surface is level in reality (a table): gravity is taken along its downward normal, so a
    /// tilted camera frame costs nothing (`[bounce] level_surface`; needs a bounce).
    pub level_surface: bool,
    /// Other kinds of surface it bounces on, by name (the model's `[surfaces.<name>]`, chosen per
    /// court or per request; they need a bounce): a catalogue ball's own
    /// ([`crate::physics::balls::surface_kinds`]), or the user's.
    pub surface_kinds: Vec<(String, Surface)>,
    /// Prior std of the spin, rad/s, per component (the fit's Magnus prior is this times the Magnus
    /// constant, around no spin).
    pub spin_std: f64,
    /// Prior std of the drag constant as a fraction of the published one (the fit adapts the drag
    /// per flight within about this much).
    pub drag_prior_fraction: f64,
    /// Std of one observed coordinate, m: the cameras' noise.
    pub position_std: f64,
    /// The physics fit's window, points ([`crate::physics::fit::DEFAULT_WINDOW`], 25, won on both
    /// real data sets, whose flights' constants drift; flights that keep their drag and spin, as
    /// the simulator's do, are predicted better from more).
    pub physics_window: usize,
    /// Landing plane (ball centre) when a trajectory names none, m.
    pub default_landing_z: f64,
    /// ISO date, for the provenance.
    pub created: String,
    /// How the description was obtained (sources, the command line), for the provenance.
    pub notes: String,
}

/// Default [`BallPhysics::spin_std`], rad/s: about 16 revolutions per second, the order of a
/// rally's spins in the racket sports (a hard-hit table-tennis or tennis topspin is several times
/// more, a float serve far less). Loose on purpose: the points then decide the spin.
pub const DEFAULT_SPIN_STD: f64 = 100.0;
/// Default [`BallPhysics::drag_prior_fraction`]: published drag coefficients of one ball type differ
/// by 10-30 % between balls, speeds and studies.
pub const DEFAULT_DRAG_PRIOR_FRACTION: f64 = 0.2;
/// Floor of the Magnus prior's std (1/s) for a ball without Magnus force (the model file needs a
/// positive std): effectively holds the Magnus vector at zero.
const NO_MAGNUS_STD: f64 = 1e-4;

impl BallPhysics {
    /// A catalogue ball's description with the fit's defaults (`ball_type` and `version` to be set).
    pub fn from_catalogue(spec: &BallSpec) -> Self {
        Self {
            ball_type: spec.ball_type.to_string(),
            version: "1".to_string(),
            mass: spec.mass,
            radius: spec.radius,
            drag_coefficient: spec.drag_coefficient,
            terminal_speed: spec.terminal_speed,
            lift_slope: spec.lift_slope,
            spin_decay: spec.spin_decay,
            inertia_factor: spec.inertia_factor,
            bounce: Some(spec.surface),
            surface: None,
            level_surface: false,
            surface_kinds: crate::physics::balls::surface_kinds(spec.ball_type)
                .iter()
                .map(|(name, s)| (name.to_string(), *s))
                .collect(),
            spin_std: DEFAULT_SPIN_STD,
            drag_prior_fraction: DEFAULT_DRAG_PRIOR_FRACTION,
            position_std: 0.002,
            physics_window: crate::physics::fit::DEFAULT_WINDOW,
            default_landing_z: spec.radius,
            created: String::new(),
            notes: String::new(),
        }
    }

    fn spec(&self) -> BallSpec {
        BallSpec {
            ball_type: "",
            mass: self.mass,
            radius: self.radius,
            drag_coefficient: self.drag_coefficient,
            lift_slope: self.lift_slope,
            spin_decay: self.spin_decay,
            terminal_speed: self.terminal_speed,
            inertia_factor: self.inertia_factor,
            surface: self.bounce.unwrap_or(Surface {
                restitution: 0.0,
                friction: 0.0,
            }),
        }
    }

    /// Checks the description; `Err((flag, reason))` names the offending value.
    fn validate(&self) -> Result<(), (&'static str, String)> {
        let positive = |name: &'static str, v: f64, max: f64| {
            if v.is_finite() && v > 0.0 && v <= max {
                Ok(())
            } else {
                Err((name, format!("must be finite, > 0 and <= {max} (got {v})")))
            }
        };
        let non_negative = |name: &'static str, v: f64, max: f64| {
            if v.is_finite() && (0.0..=max).contains(&v) {
                Ok(())
            } else {
                Err((name, format!("must be finite, >= 0 and <= {max} (got {v})")))
            }
        };
        positive("mass", self.mass, 1e3)?;
        positive("radius", self.radius, 10.0)?;
        match self.terminal_speed {
            Some(v) => positive("terminal_speed", v, 1e4)?,
            None => non_negative("drag_coefficient", self.drag_coefficient, 10.0)?,
        }
        non_negative("lift_slope", self.lift_slope, 10.0)?;
        non_negative("spin_decay", self.spin_decay, 1e3)?;
        positive("inertia_factor", self.inertia_factor, 1.0)?;
        positive("spin_std", self.spin_std, 1e5)?;
        non_negative("drag_prior_fraction", self.drag_prior_fraction, 10.0)?;
        positive("position_std", self.position_std, 1.0)?;
        if (self.surface.is_some() || self.level_surface) && self.bounce.is_none() {
            return Err((
                "surface",
                "a surface (and level_surface) belong to the bounce: give the bounce too".into(),
            ));
        }
        if !self.default_landing_z.is_finite() {
            return Err((
                "default_landing_z",
                format!("must be finite (got {})", self.default_landing_z),
            ));
        }
        Ok(())
    }
}

/// Why a description does not make a model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PhysicsModelError {
    #[error("{field}: {reason}")]
    Invalid { field: &'static str, reason: String },
    #[error("the model it makes is not valid: {0}")]
    Model(#[from] crate::model::ModelError),
}

/// The model of `ball`: drag and Magnus constants from its coefficients (the catalogue's formulas,
/// [`BallSpec::aero`]), the physics fit's priors from them, its bounce, and no seed network. `auto`
/// keeps its defaults (physics first; nothing was measured to prefer another method).
pub fn physics_model(ball: &BallPhysics) -> Result<SeedModel, PhysicsModelError> {
    ball.validate()
        .map_err(|(field, reason)| PhysicsModelError::Invalid { field, reason })?;
    let aero = ball.spec().aero();
    let magnus_std = if aero.magnus_k > 0.0 {
        (aero.magnus_k * ball.spin_std).max(NO_MAGNUS_STD)
    } else {
        NO_MAGNUS_STD
    };
    // The seed forms' constants, as physics suggests them (no flights to calibrate them on): Eq. (11)'s
    // c_z3 is the terminal vertical speed, Eq. (9)'s rate c_y2 the drag's deceleration rate k v at
    // that speed. They matter only to seed_free.
    let (c_y2, c_z3) = if aero.drag_k > 0.0 {
        let vt = (G / aero.drag_k).sqrt().min(1e4);
        (-(aero.drag_k * vt).clamp(1e-6, 1e3), -vt)
    } else {
        (-1e-6, -1e4)
    };
    let constants = format!(
        "mass {} kg, radius {} m, {}, lift slope {}, spin decay {} 1/s, I = {} m r^2{}",
        ball.mass,
        ball.radius,
        match ball.terminal_speed {
            Some(v) => format!("terminal speed {v} m/s"),
            None => format!("C_D {}", ball.drag_coefficient),
        },
        ball.lift_slope,
        ball.spin_decay,
        ball.inertia_factor,
        match ball.bounce {
            Some(s) => format!(
                ", bounce restitution {} friction {}",
                s.restitution, s.friction
            ),
            None => ", no bounce".to_string(),
        }
    );
    let model = SeedModel {
        ball_type: ball.ball_type.clone(),
        version: ball.version.clone(),
        constants: BallConstants { c_y2, c_z3 },
        default_landing_z: ball.default_landing_z,
        drag_k: aero.drag_k,
        physics: PhysicsConstants {
            magnus_prior_mean: [0.0; 3],
            magnus_prior_std: magnus_std,
            position_std: ball.position_std,
            spin_decay: aero.spin_decay,
            drag_prior_std: ball.drag_prior_fraction * aero.drag_k,
            window: ball.physics_window,
            ..PhysicsConstants::default()
        },
        auto: AutoConstants::default(),
        net: None,
        provenance: Provenance {
            trained_on: format!(
                "not trained: the ball's physics alone ({constants}); drag_k {:.5} 1/m, magnus_k \
                 {:.6}, spin prior std {} rad/s, drag prior std {} of drag_k, camera noise {} m, \
                 physics window {} points; c_y2 and c_z3 are physical guesses, not calibrated",
                aero.drag_k,
                aero.magnus_k,
                ball.spin_std,
                ball.drag_prior_fraction,
                ball.position_std,
                ball.physics_window
            ),
            datasets: Vec::new(),
            flights: 0,
            seed: 0,
            created: ball.created.clone(),
            notes: ball.notes.clone(),
        },
        validation: Validation::default(),
        bounce: ball.bounce.map(|s| BounceParams {
            restitution: s.restitution,
            friction: s.friction,
            radius: ball.radius,
            inertia_factor: ball.inertia_factor,
            magnus_k: aero.magnus_k,
            spin_decay: aero.spin_decay,
            drag_k: aero.drag_k,
            spin_in: SpinIn::default(),
            surface: ball.surface,
            map: None,
            level_surface: ball.level_surface,
            rebound_velocity_std: [0.0; 3],
            rebound_fit_scale: 1.0,
            rebound_time_spread_scale: 1.0,
            rebound_ellipse_mahalanobis2: None,
        }),
        rebound_correction: Vec::new(),
        // Kinds of surface need a bounce; the model's validation names a bad one.
        surfaces: if ball.bounce.is_some() {
            ball.surface_kinds.iter().cloned().collect()
        } else {
            Default::default()
        },
    };
    model.validate()?;
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::balls::{BADMINTON, TENNIS};

    #[test]
    fn a_catalogue_ball_gives_its_published_drag_and_a_model_without_the_network() {
        let mut b = BallPhysics::from_catalogue(&TENNIS);
        b.ball_type = "padel".into();
        let m = physics_model(&b).unwrap();
        assert!(m.net.is_none());
        assert_eq!(m.drag_k, TENNIS.aero().drag_k);
        assert!((m.physics.drag_prior_std - 0.2 * m.drag_k).abs() < 1e-15);
        assert!((m.physics.magnus_prior_std - TENNIS.aero().magnus_k * 100.0).abs() < 1e-12);
        assert!(!m.serves(crate::Method::SeedMlp));
        assert!(m.serves(crate::Method::Auto) && m.serves(crate::Method::SeedFit));
        // c_z3: minus the terminal speed (about 22 m/s for a tennis ball).
        assert!(
            (20.0..24.0).contains(&-m.constants.c_z3),
            "{}",
            m.constants.c_z3
        );
        let bounce = m.bounce.unwrap();
        assert_eq!(
            (bounce.restitution, bounce.friction, bounce.radius),
            (0.75, 0.6, TENNIS.radius)
        );
        // A measured table plane, level in reality: the bounce's default surface, gravity along its
        // normal.
        let mut tilted = b.clone();
        tilted.surface = Some(crate::model::SurfacePlane {
            z0: 0.03,
            slope_x: -0.04,
            slope_y: 0.0,
        });
        tilted.level_surface = true;
        let t = physics_model(&tilted).unwrap();
        assert!(t.bounce.unwrap().level_surface);
        assert_eq!(t.bounce.unwrap().surface, tilted.surface);
        let g = t.frame_gravity();
        let norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
        assert!(g[0] < 0.0 && (norm - G).abs() < 1e-9, "{g:?}");
        tilted.bounce = None;
        assert!(matches!(
            physics_model(&tilted),
            Err(PhysicsModelError::Invalid {
                field: "surface",
                ..
            })
        ));
        // The files round-trip, with no weights.
        let (toml, weights) = m.to_parts().unwrap();
        assert!(weights.is_empty());
        assert!(!toml.contains("[mlp]"), "{toml}");
        assert_eq!(SeedModel::from_parts(&toml, &weights).unwrap(), m);
    }

    #[test]
    fn a_ball_without_magnus_holds_the_spin_at_zero_and_bad_values_are_named() {
        let m = physics_model(&BallPhysics::from_catalogue(&BADMINTON)).unwrap();
        assert_eq!(m.physics.magnus_prior_std, NO_MAGNUS_STD);
        assert!((m.drag_k - G / (6.7 * 6.7)).abs() < 1e-12);
        let mut b = BallPhysics::from_catalogue(&TENNIS);
        b.mass = 0.0;
        assert!(matches!(
            physics_model(&b),
            Err(PhysicsModelError::Invalid { field: "mass", .. })
        ));
        let mut b = BallPhysics::from_catalogue(&TENNIS);
        b.spin_std = f64::NAN;
        assert!(matches!(
            physics_model(&b),
            Err(PhysicsModelError::Invalid {
                field: "spin_std",
                ..
            })
        ));
        let mut b = BallPhysics::from_catalogue(&TENNIS);
        b.ball_type = String::new();
        assert!(matches!(
            physics_model(&b),
            Err(PhysicsModelError::Model(_))
        ));
    }
}
