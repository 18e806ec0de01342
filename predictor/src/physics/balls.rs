//! The ball catalogue: mass, size and published aerodynamic and bounce coefficients per ball type,
//! converted once into the accelerations of [`Aero`](super::Aero) and the impulse model of
//! [`Surface`](super::bounce::Surface). Air density 1.20 kg/m^3 (20 C, sea level).
use super::Aero;
use super::bounce::Surface;
use crate::units::G;

/// Air density, kg/m^3.
pub const AIR_DENSITY: f64 = 1.20;

/// One ball type's physical description.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BallSpec {
    /// Registry key (`table_tennis`, ...).
    pub ball_type: &'static str,
    /// kg.
    pub mass: f64,
    /// Radius, metres: the height of the ball's centre when it touches the surface.
    pub radius: f64,
    /// Drag coefficient (ignored when `terminal_speed` is set).
    pub drag_coefficient: f64,
    /// Slope of lift coefficient against spin parameter S = r |w| / |v| (C_L ~= slope * S at low S).
    pub lift_slope: f64,
    /// Exponential spin decay rate, 1/s.
    pub spin_decay: f64,
    /// Measured terminal speed, m/s, where that is how the drag is published (the shuttlecock).
    pub terminal_speed: Option<f64>,
    /// Moment of inertia as a fraction of m r^2 (2/3 thin shell, 2/5 solid sphere).
    pub inertia_factor: f64,
    /// The surface it bounces on in play.
    pub surface: Surface,
}

impl BallSpec {
    /// Cross-section, m^2.
    pub fn area(&self) -> f64 {
        std::f64::consts::PI * self.radius * self.radius
    }

    /// Drag and Magnus constants as accelerations: `drag_k = rho Cd A / (2 m)` (or `g / v_t^2` from a
    /// measured terminal speed), `magnus_k = rho A r slope / (2 m)` so that
    /// `|a_M| = 0.5 rho A C_L v^2 / m` with `C_L = slope * r w / v`.
    pub fn aero(&self) -> Aero {
        let drag_k = match self.terminal_speed {
            Some(vt) => G / (vt * vt),
            None => AIR_DENSITY * self.drag_coefficient * self.area() / (2.0 * self.mass),
        };
        let magnus_k =
            AIR_DENSITY * self.area() * self.radius * self.lift_slope / (2.0 * self.mass);
        Aero {
            drag_k,
            magnus_k,
            spin_decay: self.spin_decay,
        }
    }
}

/// Badminton shuttlecock. Terminal speed 6.7 m/s (Cohen, Darbois Texier, Quéré, Clanet 2015, "The
/// physics of badminton", New J. Phys. 17 063001: U_inf ~= 6.7 m/s for a feather shuttle); mass 4.75-5.50
/// g (BWF Laws, Law 2.3); cork diameter 25-28 mm. The shuttle flips to fly cork first and its spin is
/// about its own axis of symmetry, so there is no Magnus force (lift slope 0). It barely bounces: a
/// restitution near 0.2 on a court floor.
pub const BADMINTON: BallSpec = BallSpec {
    ball_type: "badminton",
    mass: 0.0051,
    radius: 0.013,
    drag_coefficient: 0.6,
    lift_slope: 0.0,
    spin_decay: 0.0,
    terminal_speed: Some(6.7),
    inertia_factor: 0.4,
    surface: Surface {
        restitution: 0.2,
        friction: 0.5,
    },
};

/// Table tennis: ITTF 40 mm, 2.7 g (ITTF Handbook, Law 2.3); C_D ~= 0.5 and C_L ~= S at low spin
/// parameter (the order of the drag and Magnus coefficients used by Nakashima et al. 2010, "Modeling of
/// rebound phenomenon of a rigid ball with friction and elastic effects", American Control Conference). Bounce on the table: ITTF drop test 30.5 cm -> ~23 cm, so
/// e = sqrt(23 / 30.5) ~= 0.87; table friction mu ~= 0.25 (Nakashima et al. 2010). Thin celluloid /
/// plastic shell: I = 2/3 m r^2. Spin decays slowly in flight (a few per cent per 0.5 s).
pub const TABLE_TENNIS: BallSpec = BallSpec {
    ball_type: "table_tennis",
    mass: 0.0027,
    radius: 0.020,
    drag_coefficient: 0.5,
    lift_slope: 1.0,
    spin_decay: 0.05,
    terminal_speed: None,
    inertia_factor: 2.0 / 3.0,
    surface: Surface {
        restitution: 0.87,
        friction: 0.25,
    },
};

/// Tennis: ITF ball, 56.0-59.4 g, diameter 6.54-6.86 cm (ITF Rules, Appendix I); C_D ~= 0.55 and
/// C_L rising roughly as the spin parameter at low S (Goodwill, Chin & Haake 2004, "Aerodynamics of
/// spinning and non-spinning tennis balls", J. Wind Eng. 92; Mehta & Pallis 2001, "The aerodynamics
/// of a tennis ball", Sports Eng. 4). Bounce: ITF drop test 254 cm -> 135-147 cm, e ~= 0.75; hard
/// court friction mu ~= 0.6 (grip-slip bounces measured by Cross 2002, "Grip-slip behavior of a bouncing
/// ball", Am. J. Phys. 70). Hollow rubber
/// shell of finite thickness: I ~= 0.55 m r^2.
pub const TENNIS: BallSpec = BallSpec {
    ball_type: "tennis",
    mass: 0.0577,
    radius: 0.0335,
    drag_coefficient: 0.55,
    lift_slope: 1.0,
    spin_decay: 0.02,
    terminal_speed: None,
    inertia_factor: 0.55,
    surface: Surface {
        restitution: 0.75,
        friction: 0.6,
    },
};

/// Other kinds of court a tennis ball bounces on besides the catalogue's hard court (`TENNIS.surface`),
/// as named surface kinds (a model's `[surfaces.<name>]`). Not measured here: no recordings of any
/// court were available to us. The ITF Court Pace Rating, CPR = 100 (1 - mu) + 150 (0.81 - e),
/// classes courts from slow (CPR <= 29, typically clay) through medium (35-39) to fast (>= 45,
/// typically grass), about 10 CPR between a medium and a slow or a fast court; slower courts have
/// more friction and a higher bounce, faster ones less of both (ITF, "Court pace classification",
/// ITF Technical booklet 2015). Each kind shifts the hard court's friction and restitution by half
/// of those 10 CPR each (0.05 in mu, 0.033 in e): clay (slow) mu 0.65, e 0.783; grass (fast) mu
/// 0.55, e 0.717. A user with recordings of their own court fits its kind with
/// `balltraj bounce-surface`.
pub const TENNIS_SURFACE_KINDS: [(&str, Surface); 2] = [
    (
        "clay",
        Surface {
            restitution: 0.783,
            friction: 0.65,
        },
    ),
    (
        "grass",
        Surface {
            restitution: 0.717,
            friction: 0.55,
        },
    ),
];

/// The catalogue's named surface kinds of a ball type besides its own surface (tennis: clay and
/// grass, [`TENNIS_SURFACE_KINDS`]; the others: none).
pub fn surface_kinds(ball_type: &str) -> &'static [(&'static str, Surface)] {
    match ball_type {
        "tennis" => &TENNIS_SURFACE_KINDS,
        _ => &[],
    }
}

/// Pickleball: perforated plastic ball, 22.1-26.5 g, diameter 73-75.5 mm (USA Pickleball Rulebook
/// 2.D); reported drag-coefficient measurements of perforated pickleballs range 0.33-0.45, so 0.40
/// here (an outdoor ball); the holes weaken the Magnus effect (lift
/// slope 0.5). Bounce: USAP drop test 78 in -> 30-34 in, e ~= sqrt(32 / 78) ~= 0.64.
pub const PICKLEBALL: BallSpec = BallSpec {
    ball_type: "pickleball",
    mass: 0.024,
    radius: 0.037,
    drag_coefficient: 0.40,
    lift_slope: 0.5,
    spin_decay: 0.05,
    terminal_speed: None,
    inertia_factor: 2.0 / 3.0,
    surface: Surface {
        restitution: 0.64,
        friction: 0.4,
    },
};

/// A juggling-type ball thrown upward onto a floor (the Jugglebot data set's kind of flight): about 70 mm,
/// 130 g, smooth (C_D ~= 0.5, a sphere at Re ~ 1e4-1e5), thrown without deliberate spin.
/// Bounce on a hard floor e ~= 0.6.
pub const THROW: BallSpec = BallSpec {
    ball_type: "throw",
    mass: 0.130,
    radius: 0.035,
    drag_coefficient: 0.5,
    lift_slope: 0.5,
    spin_decay: 0.05,
    terminal_speed: None,
    inertia_factor: 0.4,
    surface: Surface {
        restitution: 0.6,
        friction: 0.5,
    },
};

/// Volleyball, the catalogue's large ball: FIVB ball, circumference 65-67 cm (radius 0.105 m), 260-280 g
/// (FIVB Official Volleyball Rules, Rule 3.3). Its drag goes through the drag crisis within a rally:
/// wind-tunnel drag of FIVB balls falls from about 0.4-0.5 below the critical Reynolds number to
/// 0.13-0.17 at it, Re_cr 2.6-3.4 x 10^5, i.e. 19-24 m/s for this ball (Hong, Ozaki, Watanabe & Asai
/// 2020, "Aerodynamic characteristics of new volleyball for the 2020 Tokyo Olympics", Appl. Sci. 10,
/// 3256). The catalogue's coefficients are constant over a flight, so C_D 0.30 here stands between the
/// two regimes (serves and spikes start near the crisis, passes fly below it); a real ball's drag
/// changing with speed is not simulated. Smooth-ball lift (slope 1), spin decaying slowly. Bounce on
/// an indoor court: e ~= 0.75 assumed (the rules fix the pressure, 0.30-0.325 kg/cm^2, not a rebound
/// height), friction 0.5. Thin shell: I = 2/3 m r^2.
pub const VOLLEYBALL: BallSpec = BallSpec {
    ball_type: "volleyball",
    mass: 0.270,
    radius: 0.105,
    drag_coefficient: 0.30,
    lift_slope: 1.0,
    spin_decay: 0.05,
    terminal_speed: None,
    inertia_factor: 2.0 / 3.0,
    surface: Surface {
        restitution: 0.75,
        friction: 0.5,
    },
};

/// Every ball of the catalogue.
pub const CATALOGUE: [BallSpec; 6] = [
    BADMINTON,
    TABLE_TENNIS,
    TENNIS,
    PICKLEBALL,
    THROW,
    VOLLEYBALL,
];

/// Looks a ball up by its registry key.
pub fn ball_spec(ball_type: &str) -> Option<BallSpec> {
    CATALOGUE.iter().copied().find(|b| b.ball_type == ball_type)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drag_constants_give_the_published_terminal_speeds() {
        // v_t = sqrt(g / k).
        let vt = |b: BallSpec| (G / b.aero().drag_k).sqrt();
        assert!((vt(BADMINTON) - 6.7).abs() < 1e-9);
        // Table tennis ~8.5 m/s, tennis ~22 m/s: the orders of magnitude measured for these balls.
        assert!(
            (8.0..9.0).contains(&vt(TABLE_TENNIS)),
            "{}",
            vt(TABLE_TENNIS)
        );
        assert!((20.0..24.0).contains(&vt(TENNIS)), "{}", vt(TENNIS));
        // The large ball: about 21 m/s with C_D 0.30 (17 m/s with a subcritical 0.45).
        assert!((19.0..23.0).contains(&vt(VOLLEYBALL)), "{}", vt(VOLLEYBALL));
        assert_eq!(ball_spec("volleyball"), Some(VOLLEYBALL));
        assert_eq!(BADMINTON.aero().magnus_k, 0.0);
        assert_eq!(ball_spec("tennis"), Some(TENNIS));
        assert_eq!(ball_spec("golf"), None);
    }
}
