//! The simulator of realistic flights: hits drawn from per-sport shot distributions on real court
//! geometry, flown by the shared physics (`balltraj_predictor::physics`: gravity, drag, Magnus, spin
//! decay, impulse bounce), sampled at a camera's frame rate with Gaussian noise and dropped frames, and
//! written as a data set that `recording::load_dataset` reads like real data. Deterministic: the same
//! options give the same bytes (ChaCha8, one stream per recording, so a longer run extends a shorter one).
use std::f64::consts::PI;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use balltraj_predictor::Point;
use balltraj_predictor::physics::balls::{BallSpec, CATALOGUE, ball_spec};
use balltraj_predictor::physics::{BallState, integrate_flight, rk4_step};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// What to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulateOptions {
    /// A catalogue key: badminton, table_tennis, tennis, pickleball, throw.
    pub ball_type: String,
    pub count: usize,
    pub seed: u64,
    /// Camera frame rate, Hz.
    pub rate_hz: f64,
    /// Standard deviation of the Gaussian camera noise per coordinate, millimetres.
    pub noise_mm: f64,
    /// Probability that a frame is lost (the first frame never is).
    pub drop_prob: f64,
    /// How long each recording goes on after the first contact, seconds (it ends at the second
    /// contact at the latest: the last frame before it); `None`: the sport's own (0.15-0.3 s, the
    /// rise after the bounce).
    pub after_contact_s: Option<f64>,
}

impl SimulateOptions {
    /// Noise-free, no dropped frames, at 200 Hz.
    pub fn clean(ball_type: &str, count: usize, seed: u64) -> Self {
        Self {
            ball_type: ball_type.to_string(),
            count,
            seed,
            rate_hz: 200.0,
            noise_mm: 0.0,
            drop_prob: 0.0,
            after_contact_s: None,
        }
    }

    /// The command line that reproduces this data set (recorded as its `source`).
    pub fn command_line(&self) -> String {
        let after = self
            .after_contact_s
            .map_or_else(String::new, |a| format!(" --after-contact-s {a}"));
        format!(
            "balltraj simulate --ball {} --count {} --seed {} --rate {} --noise-mm {} --drop-prob {}{after}",
            self.ball_type, self.count, self.seed, self.rate_hz, self.noise_mm, self.drop_prob
        )
    }
}

/// Why a simulation could not run.
#[derive(Debug, thiserror::Error)]
pub enum SimulateError {
    #[error("unknown ball type `{0}` (known: badminton, table_tennis, tennis, pickleball, throw)")]
    UnknownBall(String),
    #[error("invalid option: {0}")]
    InvalidOption(String),
    #[error("{path}: {reason}")]
    Io { path: String, reason: String },
}

/// One simulated recording.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatedFlight {
    /// File name, `sim_0000.csv`, ...
    pub name: String,
    /// The shot that was played (`drive`, `smash`, ...).
    pub shot: &'static str,
    pub launch_speed: f64,
    /// |spin| at launch, rad/s.
    pub launch_spin: f64,
    /// Observed points (noise and drops applied), camera clock.
    pub points: Vec<Point>,
    /// Camera clock time of the first contact with the surface.
    pub first_contact_t: Option<f64>,
}

/// Range of a uniform draw.
type Span = (f64, f64);

#[derive(Debug, Clone, Copy, PartialEq)]
enum Spin {
    /// Forward rotation: Magnus pushes down.
    Top,
    /// Backward rotation: Magnus pushes up.
    Back,
}

/// One kind of hit. Positions are in the court frame: y along the court's length (hitter at y < 0,
/// net at y = 0), x across it, z up from the surface.
#[derive(Debug, Clone, Copy)]
struct Shot {
    name: &'static str,
    weight: f64,
    speed: Span,
    spin: Spin,
    spin_rate: Span,
    hitter_x: Span,
    hitter_y: Span,
    launch_z: Span,
    target_x: Span,
    target_y: Span,
    /// Take the high (lob) solution of the aiming problem instead of the low one.
    high: bool,
}

/// A sport's court and shot mix.
#[derive(Debug, Clone, Copy)]
struct Sport {
    /// Height of the net's top above the surface (centre), metres; 0 for none.
    net_height: f64,
    shots: &'static [Shot],
    /// How long a recording goes on after the first contact, seconds.
    after_contact: f64,
}

// One call per row keeps the shot tables readable as tables.
#[allow(clippy::too_many_arguments)]
const fn shot(
    name: &'static str,
    weight: f64,
    speed: Span,
    spin: Spin,
    spin_rate: Span,
    hitter: (Span, Span, Span),
    target: (Span, Span),
    high: bool,
) -> Shot {
    Shot {
        name,
        weight,
        speed,
        spin,
        spin_rate,
        hitter_x: hitter.0,
        hitter_y: hitter.1,
        launch_z: hitter.2,
        target_x: target.0,
        target_y: target.1,
        high,
    }
}

/// Table tennis: ITTF table 2.74 m x 1.525 m (end lines at y = +-1.37), net 15.25 cm. Loops carry
/// 50-150 rev/s of topspin; pushes backspin.
const TABLE_TENNIS_SHOTS: &[Shot] = &[
    shot(
        "drive",
        0.45,
        (8.0, 16.0),
        Spin::Top,
        (60.0, 500.0),
        ((-0.6, 0.6), (-2.3, -1.5), (0.15, 0.5)),
        ((-0.65, 0.65), (0.4, 1.3)),
        false,
    ),
    shot(
        "push",
        0.2,
        (3.0, 6.0),
        Spin::Back,
        (40.0, 250.0),
        ((-0.5, 0.5), (-1.7, -1.35), (0.05, 0.25)),
        ((-0.6, 0.6), (0.2, 1.2)),
        false,
    ),
    shot(
        "lob",
        0.1,
        (6.0, 10.0),
        Spin::Top,
        (50.0, 300.0),
        ((-0.8, 0.8), (-4.0, -2.8), (0.3, 1.2)),
        ((-0.6, 0.6), (0.6, 1.3)),
        true,
    ),
    shot(
        "smash",
        0.25,
        (14.0, 24.0),
        Spin::Top,
        (0.0, 150.0),
        ((-0.6, 0.6), (-2.1, -1.4), (0.4, 1.0)),
        ((-0.65, 0.65), (0.3, 1.3)),
        false,
    ),
];

/// Tennis: ITF singles court 23.77 m x 8.23 m (baselines at y = +-11.885), net 0.914 m at the centre;
/// first serves 45-60 m/s, rally balls 20-35 m/s with 100-350 rad/s of topspin.
const TENNIS_SHOTS: &[Shot] = &[
    shot(
        "serve",
        0.2,
        (35.0, 60.0),
        Spin::Top,
        (20.0, 300.0),
        ((-1.5, 1.5), (-12.2, -11.9), (2.6, 3.0)),
        ((-3.5, 3.5), (1.0, 6.2)),
        false,
    ),
    shot(
        "groundstroke",
        0.5,
        (18.0, 35.0),
        Spin::Top,
        (100.0, 350.0),
        ((-4.0, 4.0), (-13.5, -11.5), (0.6, 1.2)),
        ((-3.8, 3.8), (4.0, 11.5)),
        false,
    ),
    shot(
        "slice",
        0.15,
        (15.0, 28.0),
        Spin::Back,
        (50.0, 200.0),
        ((-4.0, 4.0), (-13.0, -11.0), (0.5, 1.1)),
        ((-3.8, 3.8), (3.0, 11.0)),
        false,
    ),
    shot(
        "lob",
        0.15,
        (15.0, 24.0),
        Spin::Top,
        (50.0, 300.0),
        ((-4.0, 4.0), (-13.5, -11.0), (0.6, 1.3)),
        ((-3.8, 3.8), (6.0, 11.5)),
        true,
    ),
];

/// Pickleball: court 13.41 m x 6.10 m (baselines at y = +-6.705), net 0.86 m at the centre,
/// non-volley zone 2.13 m deep; drives 12-22 m/s, dinks 3-7 m/s.
const PICKLEBALL_SHOTS: &[Shot] = &[
    shot(
        "serve",
        0.2,
        (10.0, 18.0),
        Spin::Top,
        (0.0, 60.0),
        ((-2.5, 2.5), (-7.5, -6.8), (0.5, 0.8)),
        ((-2.8, 2.8), (2.2, 6.5)),
        false,
    ),
    shot(
        "drive",
        0.35,
        (12.0, 22.0),
        Spin::Top,
        (20.0, 100.0),
        ((-2.8, 2.8), (-7.5, -6.0), (0.5, 1.1)),
        ((-2.8, 2.8), (2.0, 6.5)),
        false,
    ),
    shot(
        "dink",
        0.25,
        (3.0, 7.0),
        Spin::Back,
        (0.0, 50.0),
        ((-2.5, 2.5), (-2.6, -1.8), (0.2, 0.6)),
        ((-2.8, 2.8), (0.3, 2.0)),
        true,
    ),
    shot(
        "lob",
        0.2,
        (8.0, 13.0),
        Spin::Top,
        (0.0, 60.0),
        ((-2.5, 2.5), (-3.0, -1.8), (0.5, 1.2)),
        ((-2.8, 2.8), (4.0, 6.5)),
        true,
    ),
];

/// Badminton: BWF doubles court 13.40 m x 6.10 m (back lines at y = +-6.70), net 1.524 m at the centre;
/// smashes up to ~80 m/s off the racket, clears 20-45 m/s (Cohen et al. 2015).
const BADMINTON_SHOTS: &[Shot] = &[
    shot(
        "clear",
        0.25,
        (20.0, 45.0),
        Spin::Top,
        (0.0, 0.0),
        ((-2.5, 2.5), (-6.5, -4.5), (2.2, 2.9)),
        ((-2.8, 2.8), (4.5, 6.6)),
        true,
    ),
    shot(
        "smash",
        0.2,
        (40.0, 80.0),
        Spin::Top,
        (0.0, 0.0),
        ((-2.5, 2.5), (-5.5, -3.0), (2.5, 3.0)),
        ((-2.8, 2.8), (1.5, 5.0)),
        false,
    ),
    shot(
        "drop",
        0.2,
        (8.0, 18.0),
        Spin::Top,
        (0.0, 0.0),
        ((-2.5, 2.5), (-6.0, -4.0), (2.2, 2.8)),
        ((-2.8, 2.8), (0.5, 2.5)),
        false,
    ),
    shot(
        "drive",
        0.2,
        (18.0, 35.0),
        Spin::Top,
        (0.0, 0.0),
        ((-2.5, 2.5), (-4.0, -2.0), (1.0, 1.6)),
        ((-2.8, 2.8), (3.0, 6.0)),
        false,
    ),
    shot(
        "net",
        0.15,
        (3.0, 7.0),
        Spin::Top,
        (0.0, 0.0),
        ((-2.5, 2.5), (-2.0, -0.5), (0.4, 1.2)),
        ((-2.8, 2.8), (0.3, 1.5)),
        true,
    ),
];

/// Volleyball: court 18 m x 9 m (end lines at y = +-9, side lines at x = +-4.5), net 2.43 m (men's);
/// float serves 14-20 m/s with almost no spin, jump serves 20-28 m/s with 4-8 rev/s of topspin,
/// spikes from 2.9-3.4 m at the net, and free balls (9-14 m/s) lobbed over it.
const VOLLEYBALL_SHOTS: &[Shot] = &[
    shot(
        "float_serve",
        0.25,
        (14.0, 20.0),
        Spin::Top,
        (0.0, 2.0),
        ((-4.0, 4.0), (-11.0, -9.2), (2.4, 2.9)),
        ((-4.0, 4.0), (2.0, 8.5)),
        false,
    ),
    shot(
        "jump_serve",
        0.2,
        (20.0, 28.0),
        Spin::Top,
        (25.0, 50.0),
        ((-4.0, 4.0), (-10.5, -9.5), (3.0, 3.4)),
        ((-4.0, 4.0), (3.0, 8.5)),
        false,
    ),
    shot(
        "spike",
        0.3,
        (18.0, 28.0),
        Spin::Top,
        (20.0, 50.0),
        ((-4.0, 4.0), (-2.5, -0.8), (2.9, 3.4)),
        ((-4.0, 4.0), (3.0, 8.5)),
        false,
    ),
    shot(
        "free_ball",
        0.25,
        (9.0, 14.0),
        Spin::Top,
        (0.0, 15.0),
        ((-4.0, 4.0), (-7.0, -3.0), (0.6, 1.2)),
        ((-4.0, 4.0), (2.0, 7.0)),
        true,
    ),
];

fn sport(ball_type: &str) -> Option<Sport> {
    match ball_type {
        "table_tennis" => Some(Sport {
            net_height: 0.1525,
            shots: TABLE_TENNIS_SHOTS,
            after_contact: 0.2,
        }),
        "tennis" => Some(Sport {
            net_height: 0.914,
            shots: TENNIS_SHOTS,
            after_contact: 0.3,
        }),
        "pickleball" => Some(Sport {
            net_height: 0.86,
            shots: PICKLEBALL_SHOTS,
            after_contact: 0.3,
        }),
        "badminton" => Some(Sport {
            net_height: 1.524,
            shots: BADMINTON_SHOTS,
            after_contact: 0.15,
        }),
        "volleyball" => Some(Sport {
            net_height: 2.43,
            shots: VOLLEYBALL_SHOTS,
            after_contact: 0.3,
        }),
        _ => None,
    }
}

fn uniform(rng: &mut ChaCha8Rng, (lo, hi): Span) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// Integration step of the aiming search, seconds.
const AIM_DT: f64 = 0.002;
/// Longest flight considered, seconds.
const MAX_FLIGHT_S: f64 = 6.0;
/// Attempts at drawing a playable shot before taking the best one found.
const SHOT_ATTEMPTS: usize = 30;

/// The launch state for speed, heading and elevation, with the shot's spin about the axis that makes
/// it top- or backspin (plus up to 30 % sidespin about z).
fn launch(
    pos: Vector3<f64>,
    speed: f64,
    heading: f64,
    elevation: f64,
    spin: Vector3<f64>,
) -> BallState {
    let vel = speed
        * Vector3::new(
            elevation.cos() * heading.cos(),
            elevation.cos() * heading.sin(),
            elevation.sin(),
        );
    BallState { pos, vel, spin }
}

/// Where the ball first meets the contact plane: (time, state), or `None` within `MAX_FLIGHT_S`.
fn first_contact(spec: &BallSpec, start: &BallState, contact_z: f64) -> Option<(f64, BallState)> {
    let flight = integrate_flight(spec, start, contact_z, AIM_DT, MAX_FLIGHT_S, 1);
    let t = *flight.contacts.first()?;
    let last = flight.states.last()?;
    let back = (flight.states.len() - 1) as f64 * AIM_DT;
    Some((t, rk4_step(&spec.aero(), last, t - back)))
}

/// Whether the flight clears the net (the plane y = 0) with its centre above `net_top`.
fn clears_net(spec: &BallSpec, start: &BallState, contact_z: f64, net_top: f64) -> bool {
    let flight = integrate_flight(spec, start, contact_z, AIM_DT, MAX_FLIGHT_S, 1);
    match flight.states.iter().position(|s| s.pos.y >= 0.0) {
        Some(i) => flight.states[i].pos.z > net_top,
        None => false,
    }
}

/// Finds the elevation that lands the ball at horizontal distance `distance` along `heading`: scans
/// elevations, brackets the lowest (or, for `high`, the highest) crossing, and bisects it.
// The launch's parts are passed apart because the scan varies only the elevation between them.
#[allow(clippy::too_many_arguments)]
fn aim(
    spec: &BallSpec,
    pos: Vector3<f64>,
    speed: f64,
    heading: f64,
    spin: Vector3<f64>,
    distance: f64,
    contact_z: f64,
    high: bool,
) -> Option<f64> {
    let range = |elev: f64| -> Option<f64> {
        let (_, at) = first_contact(spec, &launch(pos, speed, heading, elev, spin), contact_z)?;
        Some((at.pos.x - pos.x) * heading.cos() + (at.pos.y - pos.y) * heading.sin())
    };
    let deg = PI / 180.0;
    let elevations: Vec<f64> = (0..=56)
        .map(|i| (-70.0 + 2.5 * f64::from(i)) * deg)
        .collect();
    let ranges: Vec<Option<f64>> = elevations.iter().map(|&e| range(e)).collect();
    let mut bracket = None;
    for i in 0..elevations.len() - 1 {
        let (Some(a), Some(b)) = (ranges[i], ranges[i + 1]) else {
            continue;
        };
        if (a - distance) * (b - distance) <= 0.0 {
            bracket = Some((elevations[i], elevations[i + 1], a));
            if !high {
                break;
            }
        }
    }
    let (mut lo, mut hi, r_lo) = bracket?;
    let lo_below = r_lo < distance;
    for _ in 0..30 {
        let mid = 0.5 * (lo + hi);
        let r = range(mid)?;
        if (r < distance) == lo_below {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(0.5 * (lo + hi))
}

/// Draws one playable hit for `sport`: launch state, contact plane and shot name.
fn draw_hit(spec: &BallSpec, sport: &Sport, rng: &mut ChaCha8Rng) -> (BallState, &'static str) {
    let total: f64 = sport.shots.iter().map(|s| s.weight).sum();
    let contact_z = spec.radius;
    let mut fallback = None;
    for _ in 0..SHOT_ATTEMPTS {
        let mut pick = rng.random::<f64>() * total;
        let shot = sport.shots.iter().find(|s| {
            pick -= s.weight;
            pick <= 0.0
        });
        let shot = shot.copied().unwrap_or(sport.shots[0]);
        let pos = Vector3::new(
            uniform(rng, shot.hitter_x),
            uniform(rng, shot.hitter_y),
            uniform(rng, shot.launch_z) + contact_z,
        );
        let target = (uniform(rng, shot.target_x), uniform(rng, shot.target_y));
        let speed = uniform(rng, shot.speed);
        let rate = uniform(rng, shot.spin_rate);
        let side = uniform(rng, (-0.3, 0.3)) * rate;
        let (dx, dy) = (target.0 - pos.x, target.1 - pos.y);
        let heading = dy.atan2(dx);
        let distance = dx.hypot(dy);
        let dir = Vector3::new(heading.cos(), heading.sin(), 0.0);
        // z x d is the topspin axis: (z x d) x v points down for v along d.
        let axis = Vector3::z().cross(&dir);
        let sign = if shot.spin == Spin::Top { 1.0 } else { -1.0 };
        let spin = sign * rate * axis + side * Vector3::z();
        let Some(elev) = aim(
            spec, pos, speed, heading, spin, distance, contact_z, shot.high,
        ) else {
            continue;
        };
        let start = launch(pos, speed, heading, elev, spin);
        if fallback.is_none() {
            fallback = Some((start, shot.name));
        }
        if clears_net(spec, &start, contact_z, sport.net_height + spec.radius) {
            return (start, shot.name);
        }
    }
    // Invariant-free fallback: a gentle lob straight down the court if nothing aimed within the attempts.
    fallback.unwrap_or_else(|| {
        (
            launch(
                Vector3::new(0.0, -2.0, 1.0),
                8.0,
                PI / 2.0,
                40.0 * PI / 180.0,
                Vector3::zeros(),
            ),
            "fallback",
        )
    })
}

/// A thrown ball (the Jugglebot kind): released 1.8-2.1 m up, rising 1-3.5 m/s, drifting up to 1.5 m/s
/// sideways, falling onto the floor.
fn draw_throw(spec: &BallSpec, rng: &mut ChaCha8Rng) -> BallState {
    let pos = Vector3::new(
        uniform(rng, (-0.2, 0.2)),
        uniform(rng, (-0.2, 0.2)),
        uniform(rng, (1.8, 2.1)) + spec.radius,
    );
    let drift = uniform(rng, (0.0, 1.5));
    let dir = uniform(rng, (-PI, PI));
    let vel = Vector3::new(
        drift * dir.cos(),
        drift * dir.sin(),
        uniform(rng, (1.0, 3.5)),
    );
    let spin = Vector3::new(
        uniform(rng, (-5.0, 5.0)),
        uniform(rng, (-5.0, 5.0)),
        uniform(rng, (-5.0, 5.0)),
    );
    BallState { pos, vel, spin }
}

/// The catalogue ball of `opts`, bouncing on the named surface kind (`surface_kind`, one of
/// `balls::surface_kinds`) instead of its own surface when one is given.
fn spec_on(opts: &SimulateOptions, surface_kind: Option<&str>) -> Result<BallSpec, SimulateError> {
    let mut spec = ball_spec(&opts.ball_type)
        .ok_or_else(|| SimulateError::UnknownBall(opts.ball_type.clone()))?;
    if let Some(kind) = surface_kind {
        let kinds = balltraj_predictor::physics::balls::surface_kinds(spec.ball_type);
        let Some((_, surface)) = kinds.iter().find(|(name, _)| *name == kind) else {
            let names: Vec<&str> = kinds.iter().map(|(n, _)| *n).collect();
            return Err(SimulateError::InvalidOption(format!(
                "--surface-kind {kind}: the catalogue's {} knows {}",
                spec.ball_type,
                if names.is_empty() {
                    "no other surface".to_owned()
                } else {
                    names.join(", ")
                }
            )));
        };
        spec.surface = *surface;
    }
    Ok(spec)
}

/// Simulates the recordings in memory.
pub fn simulate_flights(opts: &SimulateOptions) -> Result<Vec<SimulatedFlight>, SimulateError> {
    simulate_flights_on(opts, None)
}

/// [`simulate_flights`], every bounce on the catalogue's surface kind `surface_kind` (tennis: clay,
/// grass) when one is given.
pub fn simulate_flights_on(
    opts: &SimulateOptions,
    surface_kind: Option<&str>,
) -> Result<Vec<SimulatedFlight>, SimulateError> {
    let spec = spec_on(opts, surface_kind)?;
    if !(opts.rate_hz.is_finite() && (1.0..=10_000.0).contains(&opts.rate_hz)) {
        return Err(SimulateError::InvalidOption(format!(
            "--rate {} must be within 1..=10000 Hz",
            opts.rate_hz
        )));
    }
    if !(opts.noise_mm.is_finite() && opts.noise_mm >= 0.0) {
        return Err(SimulateError::InvalidOption(format!(
            "--noise-mm {} must be finite and >= 0",
            opts.noise_mm
        )));
    }
    if let Some(a) = opts.after_contact_s
        && !(a.is_finite() && (0.0..=MAX_FLIGHT_S).contains(&a))
    {
        return Err(SimulateError::InvalidOption(format!(
            "--after-contact-s {a} must be within [0, {MAX_FLIGHT_S}] s"
        )));
    }
    if !(opts.drop_prob.is_finite() && (0.0..1.0).contains(&opts.drop_prob)) {
        return Err(SimulateError::InvalidOption(format!(
            "--drop-prob {} must be within [0, 1)",
            opts.drop_prob
        )));
    }
    let noise = Normal::new(0.0, opts.noise_mm * 1e-3)
        .map_err(|e| SimulateError::InvalidOption(format!("--noise-mm {}: {e}", opts.noise_mm)))?;
    let frame_dt = 1.0 / opts.rate_hz;
    // Integrate at about 1 ms or finer, on a grid that contains every frame time.
    let sub = (frame_dt / 0.001).ceil().max(1.0) as usize;
    let dt = frame_dt / sub as f64;
    let mut flights = Vec::with_capacity(opts.count);
    for i in 0..opts.count {
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
        rng.set_stream(i as u64);
        let (start, shot, max_contacts, after) = match sport(spec.ball_type) {
            Some(s) => {
                let (start, shot) = draw_hit(&spec, &s, &mut rng);
                (
                    start,
                    shot,
                    2,
                    opts.after_contact_s.unwrap_or(s.after_contact),
                )
            }
            None => (draw_throw(&spec, &mut rng), "throw", 2, MAX_FLIGHT_S),
        };
        let duration = first_contact(&spec, &start, spec.radius)
            .map_or(MAX_FLIGHT_S, |(t, _)| (t + after).min(MAX_FLIGHT_S));
        let flight = integrate_flight(&spec, &start, spec.radius, dt, duration, max_contacts);
        // A camera clock that does not start at 0.
        let t0 = 10.0 * (i + 1) as f64;
        let mut points = Vec::with_capacity(flight.states.len() / sub + 1);
        for (k, s) in flight.states.iter().enumerate().step_by(sub) {
            let keep = k == 0 || rng.random::<f64>() >= opts.drop_prob;
            let (nx, ny, nz) = (
                noise.sample(&mut rng),
                noise.sample(&mut rng),
                noise.sample(&mut rng),
            );
            if keep {
                points.push(Point::new(
                    t0 + k as f64 * dt,
                    s.pos.x + nx,
                    s.pos.y + ny,
                    s.pos.z + nz,
                ));
            }
        }
        flights.push(SimulatedFlight {
            name: format!("sim_{i:04}.csv"),
            shot,
            launch_speed: start.vel.norm(),
            launch_spin: start.spin.norm(),
            points,
            first_contact_t: flight.contacts.first().map(|t| t0 + t),
        });
    }
    Ok(flights)
}

/// The CSV text of one recording (`t,x,y,z`, seconds and metres, 6 decimals: micrometres).
pub fn recording_csv(points: &[Point]) -> String {
    let mut s = String::with_capacity(16 + points.len() * 48);
    s.push_str("t,x,y,z\n");
    for p in points {
        // Writing to a String cannot fail.
        let _ = writeln!(s, "{:.6},{:.6},{:.6},{:.6}", p.t, p.x, p.y, p.z);
    }
    s
}

/// What `simulate_dataset` wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulateSummary {
    pub dir: PathBuf,
    pub recordings: usize,
    pub points: usize,
    /// Flights per shot name.
    pub shots: Vec<(&'static str, usize)>,
}

/// Simulates and writes a data set: `out/recordings/sim_NNNN.csv`, `out/dataset.toml` (ball_type,
/// surface_z = ball radius, rate_hz, source = the command line, licence) and `out/shots.csv` (the shot,
/// launch speed and spin of each recording).
pub fn simulate_dataset(
    opts: &SimulateOptions,
    out: &Path,
) -> Result<SimulateSummary, SimulateError> {
    simulate_dataset_on(opts, None, out)
}

/// [`simulate_dataset`] on the catalogue's surface kind `surface_kind` ([`simulate_flights_on`]).
pub fn simulate_dataset_on(
    opts: &SimulateOptions,
    surface_kind: Option<&str>,
    out: &Path,
) -> Result<SimulateSummary, SimulateError> {
    let flights = simulate_flights_on(opts, surface_kind)?;
    let spec = spec_on(opts, surface_kind)?;
    let io = |path: &Path, e: std::io::Error| SimulateError::Io {
        path: path.display().to_string(),
        reason: e.to_string(),
    };
    let rec_dir = out.join("recordings");
    std::fs::create_dir_all(&rec_dir).map_err(|e| io(&rec_dir, e))?;
    let mut shots_csv =
        String::from("recording,shot,launch_speed_mps,launch_spin_rad_s,first_contact_t\n");
    let mut shots: Vec<(&'static str, usize)> = Vec::new();
    let mut points = 0;
    for f in &flights {
        let path = rec_dir.join(&f.name);
        std::fs::write(&path, recording_csv(&f.points)).map_err(|e| io(&path, e))?;
        points += f.points.len();
        let contact = f
            .first_contact_t
            .map(|t| format!("{t:.6}"))
            .unwrap_or_default();
        let _ = writeln!(
            shots_csv,
            "{},{},{:.3},{:.1},{contact}",
            f.name, f.shot, f.launch_speed, f.launch_spin
        );
        match shots.iter_mut().find(|(n, _)| *n == f.shot) {
            Some((_, c)) => *c += 1,
            None => shots.push((f.shot, 1)),
        }
    }
    let meta = crate::recording::DatasetMeta {
        name: Some(format!("sim-{}-seed{}", opts.ball_type, opts.seed)),
        ball_type: Some(opts.ball_type.clone()),
        surface_z: Some(spec.radius),
        rate_hz: Some(opts.rate_hz),
        source: Some(match surface_kind {
            Some(k) => format!("{} --surface-kind {k}", opts.command_line()),
            None => opts.command_line(),
        }),
        licence: Some("synthetic (balltraj simulator), no restrictions: CC0-1.0".to_string()),
    };
    #[derive(serde::Serialize)]
    struct Doc<'a> {
        dataset: &'a crate::recording::DatasetMeta,
    }
    let toml_text = toml::to_string(&Doc { dataset: &meta }).map_err(|e| SimulateError::Io {
        path: out.join("dataset.toml").display().to_string(),
        reason: e.to_string(),
    })?;
    let toml_path = out.join("dataset.toml");
    std::fs::write(&toml_path, toml_text).map_err(|e| io(&toml_path, e))?;
    let shots_path = out.join("shots.csv");
    std::fs::write(&shots_path, shots_csv).map_err(|e| io(&shots_path, e))?;
    Ok(SimulateSummary {
        dir: out.to_path_buf(),
        recordings: flights.len(),
        points,
        shots,
    })
}

/// The ball types the simulator knows.
pub fn ball_types() -> impl Iterator<Item = &'static str> {
    CATALOGUE.iter().map(|b| b.ball_type)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::accuracy::first_bounce;

    #[test]
    fn same_seed_same_flights_and_a_longer_run_extends_a_shorter_one() {
        let a = simulate_flights(&SimulateOptions::clean("table_tennis", 3, 7)).unwrap();
        let b = simulate_flights(&SimulateOptions::clean("table_tennis", 4, 7)).unwrap();
        assert_eq!(a[..], b[..3]);
        let c = simulate_flights(&SimulateOptions::clean("table_tennis", 3, 8)).unwrap();
        assert_ne!(a[0].points, c[0].points);
    }

    #[test]
    fn every_ball_type_flies_and_bounces_on_its_surface() {
        for ball in ball_types() {
            let spec = ball_spec(ball).unwrap();
            let flights = simulate_flights(&SimulateOptions::clean(ball, 4, 1)).unwrap();
            for f in &flights {
                assert!(
                    f.points.len() > 10,
                    "{ball} {}: {} points",
                    f.name,
                    f.points.len()
                );
                let truth = first_bounce(&f.points, spec.radius);
                assert!(
                    truth.is_some(),
                    "{ball} {} ({}) has no bounce",
                    f.name,
                    f.shot
                );
                // The lowest point of the flight is at the surface (within a frame's travel, noise-free).
                let min_z = f.points.iter().map(|p| p.z).fold(f64::MAX, f64::min);
                assert!(
                    min_z >= spec.radius - 1e-6 && min_z < spec.radius + 0.1,
                    "{ball}: min z {min_z}"
                );
                assert!(f.points.windows(2).all(|w| w[1].t > w[0].t));
                assert!(
                    f.points
                        .iter()
                        .all(|p| p.x.is_finite() && p.y.is_finite() && p.z.is_finite())
                );
            }
        }
    }

    #[test]
    fn hits_land_on_the_far_side_of_the_net() {
        // Court shots start on y < 0 and their first contact lies beyond the net.
        for ball in [
            "table_tennis",
            "tennis",
            "pickleball",
            "badminton",
            "volleyball",
        ] {
            let spec = ball_spec(ball).unwrap();
            for f in simulate_flights(&SimulateOptions::clean(ball, 6, 3)).unwrap() {
                assert!(f.points[0].y < 0.0, "{ball}: starts at y {}", f.points[0].y);
                let b = first_bounce(&f.points, spec.radius).unwrap();
                assert!(
                    f.points[b.bounce_index].y > 0.0,
                    "{ball} {}: bounce at y {}",
                    f.shot,
                    f.points[b.bounce_index].y
                );
            }
        }
    }

    #[test]
    fn noise_and_drops_follow_the_options() {
        let clean = simulate_flights(&SimulateOptions::clean("tennis", 1, 5)).unwrap();
        let mut noisy_opts = SimulateOptions::clean("tennis", 1, 5);
        noisy_opts.noise_mm = 5.0;
        noisy_opts.drop_prob = 0.2;
        let noisy = simulate_flights(&noisy_opts).unwrap();
        assert!(noisy[0].points.len() < clean[0].points.len());
        // Matching frames by time: the differences are the noise, with a spread near 5 mm.
        let mut d = Vec::new();
        for p in &noisy[0].points {
            if let Some(q) = clean[0].points.iter().find(|q| (q.t - p.t).abs() < 1e-9) {
                d.push(p.x - q.x);
            }
        }
        let sd = (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt();
        assert!((0.003..0.007).contains(&sd), "noise sd {sd}");
    }

    #[test]
    fn bad_options_are_refused() {
        assert!(matches!(
            simulate_flights(&SimulateOptions::clean("golf", 1, 1)),
            Err(SimulateError::UnknownBall(_))
        ));
        let mut o = SimulateOptions::clean("tennis", 1, 1);
        o.rate_hz = 0.0;
        assert!(matches!(
            simulate_flights(&o),
            Err(SimulateError::InvalidOption(_))
        ));
        for bad in [-1.0, f64::NAN, 100.0] {
            let o = SimulateOptions {
                after_contact_s: Some(bad),
                ..SimulateOptions::clean("tennis", 1, 1)
            };
            match simulate_flights(&o) {
                Err(SimulateError::InvalidOption(m)) => {
                    assert!(m.contains("--after-contact-s"), "{m}")
                }
                other => panic!("{bad}: {other:?}"),
            }
        }
    }

    /// Longer recordings extend the default ones and end at the second contact: their last frame
    /// falls to just above the surface.
    #[test]
    fn recordings_can_go_on_to_the_second_contact() {
        let short = simulate_flights(&SimulateOptions::clean("pickleball", 4, 3)).unwrap();
        let long = simulate_flights(&SimulateOptions {
            after_contact_s: Some(3.0),
            ..SimulateOptions::clean("pickleball", 4, 3)
        })
        .unwrap();
        let spec = ball_spec("pickleball").unwrap();
        for (s, l) in short.iter().zip(&long) {
            assert!(l.points.len() > s.points.len());
            assert_eq!(&l.points[..s.points.len()], &s.points[..]);
            let (a, b) = (l.points[l.points.len() - 2], l.points[l.points.len() - 1]);
            assert!(b.z < a.z && b.z - spec.radius < 0.04, "{a:?} {b:?}");
        }
    }

    #[test]
    fn dataset_round_trips_through_the_reader_byte_identically() {
        let dir1 = tempfile::tempdir().unwrap();
        let dir2 = tempfile::tempdir().unwrap();
        let opts = SimulateOptions {
            noise_mm: 1.0,
            drop_prob: 0.05,
            ..SimulateOptions::clean("pickleball", 3, 11)
        };
        let s = simulate_dataset(&opts, dir1.path()).unwrap();
        simulate_dataset(&opts, dir2.path()).unwrap();
        assert_eq!(s.recordings, 3);
        for name in [
            "recordings/sim_0000.csv",
            "recordings/sim_0002.csv",
            "dataset.toml",
            "shots.csv",
        ] {
            assert_eq!(
                std::fs::read(dir1.path().join(name)).unwrap(),
                std::fs::read(dir2.path().join(name)).unwrap()
            );
        }
        let ds = crate::recording::load_dataset(dir1.path(), Default::default()).unwrap();
        assert_eq!(ds.files_failed(), 0);
        assert_eq!(ds.meta.ball_type.as_deref(), Some("pickleball"));
        assert_eq!(ds.meta.surface_z, Some(0.037));
        assert_eq!(
            ds.recordings().map(|r| r.points.len()).sum::<usize>(),
            s.points
        );
        assert!(
            ds.meta
                .source
                .unwrap()
                .starts_with("balltraj simulate --ball pickleball")
        );
    }
}
