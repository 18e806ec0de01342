//! The physics predictor (`physics::fit`): drag + Magnus flights simulated in code with the catalogue's
//! table-tennis ball are recovered exactly, with noise within a measured bound, the same warm or cold,
//! the same wherever and whenever the flight is; bad input gives errors; the Magnus prior pulls a short
//! fit; the model file carries the prior.
use balltraj_predictor::model::{
    BallConstants, ModelError, PhysicsConstants, SeedModel, TimeSpread,
};
use balltraj_predictor::physics::balls::{BallSpec, TABLE_TENNIS, TENNIS};
use balltraj_predictor::physics::fit::{
    PhysicsParams, PhysicsWarm, model_error_covariance, predict_physics_lm,
};
use balltraj_predictor::physics::{BallState, DOWN, rk4_step_in};
use balltraj_predictor::{
    Method, Point, PredictError, PredictOptions, Prediction, PredictionStatus,
};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A simulated flight: observed points at `rate` Hz until the ball falls through `landing_z`, and the
/// true landing there.
struct Sim {
    points: Vec<Point>,
    landing: Point,
}

/// RK4 at 0.1 ms (the fit's own steps are 5-10 ms: this is the reference), sampled at `rate` Hz,
/// starting at time `t0`; the landing located by bisection inside the crossing step.
fn simulate(spec: &BallSpec, start: BallState, t0: f64, rate: f64, landing_z: f64) -> Sim {
    simulate_perturbed(
        spec,
        start,
        t0,
        rate,
        landing_z,
        f64::INFINITY,
        Vector3::zeros(),
    )
}

/// [`simulate`] with a constant acceleration `extra` (m/s^2) added to gravity from time `from_t` on
/// (a step starting at or after it): a force the fit does not model.
fn simulate_perturbed(
    spec: &BallSpec,
    start: BallState,
    t0: f64,
    rate: f64,
    landing_z: f64,
    from_t: f64,
    extra: Vector3<f64>,
) -> Sim {
    let aero = spec.aero();
    let gravity_at = |t: f64| {
        if t >= from_t - 1e-9 {
            DOWN + extra
        } else {
            DOWN
        }
    };
    let sub = (1.0 / rate / 1e-4).round() as usize;
    let dt = 1.0 / rate / sub as f64;
    let mut s = start;
    let mut points = vec![Point::new(t0, s.pos.x, s.pos.y, s.pos.z)];
    for i in 1.. {
        let g = gravity_at(t0 + (i - 1) as f64 * dt);
        let next = rk4_step_in(&aero, &g, &s, dt);
        if next.pos.z <= landing_z {
            let (mut lo, mut hi) = (0.0, dt);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if rk4_step_in(&aero, &g, &s, mid).pos.z > landing_z {
                    lo = mid
                } else {
                    hi = mid
                }
            }
            let at = rk4_step_in(&aero, &g, &s, hi);
            let t = t0 + (i - 1) as f64 * dt + hi;
            return Sim {
                points,
                landing: Point::new(t, at.pos.x, at.pos.y, landing_z),
            };
        }
        s = next;
        if i % sub == 0 {
            points.push(Point::new(t0 + i as f64 * dt, s.pos.x, s.pos.y, s.pos.z));
        }
    }
    unreachable!("the loop returns at the landing")
}

/// A table-tennis loop with heavy topspin and some sidespin (|w| ~ 2.3 1/s), from 0.5 m: lands after
/// ~0.6 s.
fn drive() -> BallState {
    BallState {
        pos: Vector3::new(0.0, 0.0, 0.5),
        vel: Vector3::new(6.0, 0.5, 3.0),
        spin: Vector3::new(30.0, 400.0, 80.0),
    }
}

/// The catalogue ball's constants, fitted on up to 150 points (these tests measure the fit itself;
/// the short default window is a choice for real data).
fn tt_params() -> PhysicsParams {
    let aero = TABLE_TENNIS.aero();
    PhysicsParams {
        spin_decay: aero.spin_decay,
        window: 150,
        ..PhysicsParams::with_drag(aero.drag_k)
    }
}

fn opts() -> PredictOptions {
    PredictOptions {
        landing_z: 0.0,
        ..PredictOptions::default()
    }
}

fn horizontal(a: &Point, b: &Point) -> f64 {
    (a.x - b.x).hypot(a.y - b.y)
}

fn predict(params: &PhysicsParams, pts: &[Point], warm: &mut PhysicsWarm) -> Prediction {
    let mut out = Prediction::default();
    predict_physics_lm(params, pts, &opts(), warm, &mut out).expect("prediction");
    out
}

/// The points observed up to `remaining` seconds before the landing.
fn observed(sim: &Sim, remaining: f64) -> &[Point] {
    let n = sim
        .points
        .iter()
        .filter(|p| p.t <= sim.landing.t - remaining)
        .count();
    &sim.points[..n]
}

#[test]
fn a_noiseless_drag_and_magnus_flight_is_recovered_within_a_millimetre() {
    // Noiseless points: say so (the prior's weight is relative to the points' noise).
    let params = PhysicsParams {
        position_std: 1e-5,
        ..tt_params()
    };
    let sim = simulate(&TABLE_TENNIS, drive(), 0.0, 125.0, 0.0);
    eprintln!("{} points, landing {:?}", sim.points.len(), sim.landing);
    let magnus_k = TABLE_TENNIS.aero().magnus_k;
    for remaining in [0.3, 0.2, 0.1] {
        let pts = observed(&sim, remaining);
        let mut warm = PhysicsWarm::default();
        let out = predict(&params, pts, &mut warm);
        assert_eq!(out.status, PredictionStatus::Ok);
        let l = out.landing.expect("a landing");
        let err = horizontal(&l.point, &sim.landing);
        let dt = l.time_to_landing - (sim.landing.t - pts[pts.len() - 1].t);
        // The fitted Magnus vector is the true one (decayed to the latest time), in the flight frame.
        let (_, v, w) = warm.state().expect("a solution");
        let decay = (-TABLE_TENNIS.spin_decay * pts[pts.len() - 1].t).exp();
        let w_true = drive().spin * magnus_k * decay;
        let heading = out.constants.heading;
        let (s, c) = heading.sin_cos();
        let w_world = Vector3::new(c * w.x - s * w.y, s * w.x + c * w.y, w.z);
        eprintln!(
            "{} points, {remaining} s left: landing off by {err:.2e} m, {dt:.2e} s; w {w_world:?} \
             vs {w_true:?}; rms {:.2e}, v {v:?}",
            pts.len(),
            out.constants.fit_rms
        );
        assert!(err < 1e-3, "{remaining} s left: landing off by {err} m");
        assert!(
            dt.abs() < 1e-4,
            "{remaining} s left: landing time off by {dt} s"
        );
        // The component of w along v exerts no force and is held by the prior alone; the rest is exact.
        assert!(
            (w_world - w_true).norm() < 0.05,
            "w {w_world:?} vs {w_true:?}"
        );
        assert!(
            out.constants.fit_rms < 1e-5,
            "rms {}",
            out.constants.fit_rms
        );
    }
}

/// Standard normal by Box-Muller.
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u: f64 = rng.random::<f64>().max(1e-300);
    let v: f64 = rng.random();
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

fn noisy(pts: &[Point], sigma: f64, rng: &mut ChaCha8Rng) -> Vec<Point> {
    pts.iter()
        .map(|p| {
            Point::new(
                p.t,
                p.x + sigma * gaussian(rng),
                p.y + sigma * gaussian(rng),
                p.z + sigma * gaussian(rng),
            )
        })
        .collect()
}

/// 1 mm of Gaussian noise on every coordinate, 40 noise draws of one drive at 125 Hz, the default
/// (loose) Magnus prior. The error is that of extrapolating a least-squares fit: the Magnus acceleration
/// (two components across v) is known to ~sigma sqrt(180 / m) / span^2 and acts for the remaining time T,
/// and the weakly observed component of w along v turns into force as v turns; so the error grows
/// steeply with T / span. Measured (seed 7): 0.2 s left after 0.18 s observed (24 points) median 21 mm,
/// worst 78 mm; 0.1 s left after 0.28 s (37 points) median 3.5 mm, worst 9.4 mm. With 0.3 s left
/// (12 points) the free fit's median was 0.44 m: that is what the prior is for (issue 6). The bounds are
/// the measured figures with ~1.5-2x margin.
#[test]
fn one_millimetre_of_noise_gives_a_bounded_landing_error() {
    let params = PhysicsParams {
        position_std: 0.001,
        ..tt_params()
    };
    let sim = simulate(&TABLE_TENNIS, drive(), 0.0, 125.0, 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // (remaining s, median bound m, worst bound m)
    for (remaining, median_bound, worst_bound) in [(0.2, 0.03, 0.16), (0.1, 0.0055, 0.016)] {
        let pts = observed(&sim, remaining);
        let mut errs: Vec<f64> = (0..40)
            .map(|_| {
                let p = noisy(pts, 0.001, &mut rng);
                let out = predict(&params, &p, &mut PhysicsWarm::default());
                out.landing
                    .map_or(f64::INFINITY, |l| horizontal(&l.point, &sim.landing))
            })
            .collect();
        errs.sort_by(f64::total_cmp);
        let (median, worst) = (errs[errs.len() / 2], errs[errs.len() - 1]);
        eprintln!(
            "{remaining} s left ({} points): median {median:.4} m, worst {worst:.4} m",
            pts.len()
        );
        assert!(median < median_bound, "median {median} m");
        assert!(worst < worst_bound, "worst {worst} m");
    }
}

#[test]
fn warm_streaming_gives_the_cold_prediction() {
    let params = tt_params();
    let sim = simulate(&TABLE_TENNIS, drive(), 1.7e9, 125.0, 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let pts = noisy(&sim.points, 0.001, &mut rng);
    let mut warm = PhysicsWarm::default();
    let mut worst: (f64, usize) = (0.0, 0);
    let mut warm_evals = Vec::new();
    for n in 1..=pts.len() {
        let mut out = Prediction::default();
        predict_physics_lm(&params, &pts[..n], &opts(), &mut warm, &mut out).expect("warm");
        if n < 6 {
            assert_eq!(out.status, PredictionStatus::WarmingUp);
            continue;
        }
        warm_evals.push(warm.evaluations());
        let cold = predict(&params, &pts[..n], &mut PhysicsWarm::default());
        assert_eq!(out.samples.len(), cold.samples.len(), "n = {n}");
        let d = out
            .samples
            .iter()
            .zip(&cold.samples)
            .map(|(a, b)| ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2)).sqrt())
            .fold(0.0, f64::max);
        if d > worst.0 {
            worst = (d, n);
        }
    }
    let mean_evals = warm_evals.iter().sum::<u32>() as f64 / warm_evals.len() as f64;
    eprintln!(
        "worst warm-cold difference {:.2e} m at n = {}; mean warm evaluations {mean_evals:.2}",
        worst.0, worst.1
    );
    assert!(
        worst.0 < 1e-4,
        "warm and cold differ by {} m at n = {}",
        worst.0,
        worst.1
    );
    // Warm updates take ~2 evaluations (one Gauss-Newton step and its check).
    assert!(mean_evals < 3.0, "mean warm evaluations {mean_evals}");
}

/// A rigid motion about the vertical and a shift of the clock: world = R(heading) p + offset.
fn place(p: &Point, heading: f64, offset: [f64; 3], dt: f64) -> Point {
    let (s, c) = heading.sin_cos();
    Point::new(
        p.t + dt,
        offset[0] + c * p.x - s * p.y,
        offset[1] + s * p.x + c * p.y,
        offset[2] + p.z,
    )
}

#[test]
fn predictions_move_with_their_input_in_space_and_time() {
    let params = PhysicsParams {
        magnus_prior_mean: Vector3::new(0.1, 2.0, -0.2),
        magnus_prior_std: 1.0,
        ..tt_params()
    };
    let sim = simulate(&TABLE_TENNIS, drive(), 0.0, 125.0, 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let pts = noisy(observed(&sim, 0.2), 0.002, &mut rng);
    let base = predict(&params, &pts, &mut PhysicsWarm::default());
    for (heading, offset, dt) in [
        (0.9, [3.0, -2.0, 0.7], 1.7e9),
        (-2.5, [-40.0, 15.0, -1.0], 12.5),
        (3.1, [0.0, 0.0, 0.0], 0.0),
    ] {
        let moved: Vec<Point> = pts.iter().map(|p| place(p, heading, offset, dt)).collect();
        let mut o = opts();
        o.landing_z = offset[2];
        let mut out = Prediction::default();
        predict_physics_lm(&params, &moved, &o, &mut PhysicsWarm::default(), &mut out)
            .expect("moved prediction");
        assert_eq!(out.samples.len(), base.samples.len());
        let worst = out
            .samples
            .iter()
            .zip(&base.samples)
            .map(|(a, b)| {
                let e = place(b, heading, offset, dt);
                ((a.x - e.x).powi(2) + (a.y - e.y).powi(2) + (a.z - e.z).powi(2)).sqrt()
            })
            .fold(0.0, f64::max);
        let lm = out.landing.expect("landing").point;
        let le = place(&base.landing.expect("landing").point, heading, offset, dt);
        eprintln!("heading {heading}, t + {dt}: worst sample difference {worst:.2e} m");
        // 1.7e9 s clocks carry ~2e-7 s of rounding per point: a few micrometres of position.
        assert!(worst < 2e-5, "heading {heading}: {worst} m");
        assert!(horizontal(&lm, &le) < 2e-5);
        assert!((lm.t - le.t).abs() < 1e-6);
    }
}

#[test]
fn bad_input_gives_errors_not_panics() {
    let params = tt_params();
    let sim = simulate(&TABLE_TENNIS, drive(), 0.0, 125.0, 0.0);
    let pts = observed(&sim, 0.2).to_vec();
    let run = |pts: &[Point], o: &PredictOptions, params: &PhysicsParams| {
        let mut out = Prediction::default();
        let mut warm = PhysicsWarm::default();
        let r = predict_physics_lm(params, pts, o, &mut warm, &mut out);
        if r.is_err() {
            assert!(out.samples.is_empty() && out.landing.is_none());
            assert!(!warm.is_valid());
        }
        (r, out)
    };
    let mut nan = pts.clone();
    nan[3].y = f64::NAN;
    assert!(matches!(
        run(&nan, &opts(), &params).0,
        Err(PredictError::NonFinite { index: 3, .. })
    ));
    let mut back = pts.clone();
    back[5].t = back[4].t;
    assert!(matches!(
        run(&back, &opts(), &params).0,
        Err(PredictError::TimeNotIncreasing { index: 5, .. })
    ));
    let still: Vec<Point> = (0..30)
        .map(|i| Point::new(i as f64 * 0.01, 1.0, 2.0, 3.0))
        .collect();
    assert!(matches!(
        run(&still, &opts(), &params).0,
        Err(PredictError::Degenerate(_))
    ));
    let mut far = pts.clone();
    far[0].x = 1e12;
    assert!(matches!(
        run(&far, &opts(), &params).0,
        Err(PredictError::Degenerate(_))
    ));
    // Too few points: warming up, no samples.
    let (r, out) = run(&pts[..5], &opts(), &params);
    assert_eq!(r, Ok(()));
    assert_eq!(out.status, PredictionStatus::WarmingUp);
    assert!(out.samples.is_empty());
    for bad in [
        PredictOptions {
            step: 0.0,
            ..opts()
        },
        PredictOptions {
            horizon: f64::INFINITY,
            ..opts()
        },
        PredictOptions {
            landing_z: f64::NAN,
            ..opts()
        },
        PredictOptions {
            step: 1e-9,
            ..opts()
        },
    ] {
        assert!(matches!(
            run(&pts, &bad, &params).0,
            Err(PredictError::InvalidOptions(_))
        ));
    }
    for bad in [
        PhysicsParams {
            magnus_prior_std: 0.0,
            ..params
        },
        PhysicsParams {
            position_std: f64::NAN,
            ..params
        },
        PhysicsParams {
            drag_k: -1.0,
            ..params
        },
        PhysicsParams {
            window: 2,
            ..params
        },
        PhysicsParams {
            launch_frames: 3,
            launch_weight: 0.0,
            ..params
        },
        PhysicsParams {
            launch_weight: 1.5,
            ..params
        },
        PhysicsParams {
            launch_weight: f64::NAN,
            ..params
        },
    ] {
        assert!(matches!(
            run(&pts, &opts(), &bad).0,
            Err(PredictError::InvalidOptions(_))
        ));
    }
    // Wild input (random points metres apart, absurd speeds): an answer or an error, never NaN.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for case in 0..200 {
        let scale = [0.01, 1.0, 100.0, 1e5][case % 4];
        let wild: Vec<Point> = (0..(6 + case % 30))
            .map(|i| {
                Point::new(
                    i as f64 * 1e-3 * (1.0 + (case % 7) as f64),
                    scale * gaussian(&mut rng),
                    scale * gaussian(&mut rng),
                    scale * gaussian(&mut rng),
                )
            })
            .collect();
        if let (Ok(()), out) = run(&wild, &opts(), &params) {
            assert!(
                out.samples.iter().all(|p| p.t.is_finite()
                    && p.x.is_finite()
                    && p.y.is_finite()
                    && p.z.is_finite())
            );
        }
    }
}

#[test]
fn the_prior_pulls_a_ten_point_fit_towards_its_mean() {
    let sim = simulate(&TABLE_TENNIS, drive(), 0.0, 125.0, 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let pts = noisy(&sim.points[..10], 0.001, &mut rng);
    // A prior mean 3 1/s away from the truth (the truth's w_y is ~2.8: this mean has no topspin).
    let mean = Vector3::new(0.0, -0.2, 0.0);
    let fitted = |std: f64| {
        let params = PhysicsParams {
            magnus_prior_mean: mean,
            magnus_prior_std: std,
            position_std: 0.001,
            ..tt_params()
        };
        let mut warm = PhysicsWarm::default();
        predict(&params, &pts, &mut warm);
        warm.state().expect("a solution").2
    };
    let distances: Vec<f64> = [100.0, 3.0, 1.0, 0.3, 0.03]
        .iter()
        .map(|&s| (fitted(s) - mean).norm())
        .collect();
    eprintln!("distance of w from the prior mean by prior std 100, 3, 1, 0.3, 0.03: {distances:?}");
    // Tighter priors end nearer their mean, and a tight one holds w at it.
    assert!(distances.windows(2).all(|d| d[1] < d[0]), "{distances:?}");
    assert!(distances[4] < 0.1, "{distances:?}");
    assert!(distances[0] > 1.0, "{distances:?}");
}

#[test]
fn a_drag_prior_fits_the_drag_of_a_ball_unlike_the_model() {
    // The flight has 1.4 times the model's drag (real shots differ: tt-aarinkhadpe whole flights fit
    // k = 0.10 to 0.19 /m around a pooled 0.14).
    let spec = BallSpec {
        drag_coefficient: TABLE_TENNIS.drag_coefficient * 1.4,
        ..TABLE_TENNIS
    };
    let true_k = spec.aero().drag_k;
    let sim = simulate(&spec, drive(), 0.0, 125.0, 0.0);
    let pts = observed(&sim, 0.2);
    let held = tt_params();
    let fitted = PhysicsParams {
        drag_prior_std: 0.05,
        position_std: 1e-5,
        ..held
    };
    let err = |p: &PhysicsParams| {
        let mut warm = PhysicsWarm::default();
        let out = predict(p, pts, &mut warm);
        let e = horizontal(&out.landing.expect("a landing").point, &sim.landing);
        (e, warm.drag_k().expect("a solution"))
    };
    let (e_held, k_held) = err(&held);
    let (e_fit, k_fit) = err(&fitted);
    eprintln!("held k {k_held}: {e_held:.2e} m; fitted k {k_fit} (true {true_k}): {e_fit:.2e} m");
    assert_eq!(k_held, held.drag_k);
    assert!(
        (k_fit - true_k).abs() < 1e-4,
        "fitted k {k_fit}, true {true_k}"
    );
    assert!(e_fit < 1e-3, "fitted drag: landing off by {e_fit} m");
    assert!(e_held > 5e-3, "held drag: landing off by only {e_held} m");
}

#[test]
fn calibrated_priors_are_the_spread_of_whole_flight_fits() {
    // Six noiseless flights with known drag and spin: the calibration returns their mean and spread.
    let mut flights = Vec::new();
    let mut ks = Vec::new();
    for i in 0..6 {
        let c = 1.0 + 0.05 * i as f64;
        let spec = BallSpec {
            drag_coefficient: TABLE_TENNIS.drag_coefficient * c,
            spin_decay: 0.0,
            ..TABLE_TENNIS
        };
        ks.push(spec.aero().drag_k);
        let start = BallState {
            spin: Vector3::new(0.0, 300.0 + 20.0 * i as f64, 0.0),
            ..drive()
        };
        let sim = simulate(&spec, start, 0.0, 125.0, 0.0);
        flights.push(sim.points);
    }
    let refs: Vec<&[Point]> = flights.iter().map(|f| f.as_slice()).collect();
    let params = PhysicsParams {
        spin_decay: 0.0,
        position_std: 1e-5,
        ..PhysicsParams::with_drag(0.1)
    };
    let c = balltraj_predictor::physics::fit::calibrate_priors(
        &refs,
        &params,
        PredictOptions::default().gravity,
    )
    .expect("calibration");
    let k_mean = ks.iter().sum::<f64>() / 6.0;
    let k_std = (ks.iter().map(|k| (k - k_mean).powi(2)).sum::<f64>() / 6.0).sqrt();
    eprintln!("{c:?}; true k {k_mean} +- {k_std}");
    assert_eq!(c.flights, 6);
    assert!((c.drag_k - k_mean).abs() < 1e-4, "{c:?}");
    assert!((c.drag_prior_std - k_std).abs() < 1e-4, "{c:?}");
    // Topspin about the flight frame's y axis: w_y = magnus_k * spin_y, mean of 300..400 rad/s.
    let wy = TABLE_TENNIS.aero().magnus_k * 350.0;
    assert!((c.magnus_prior_mean[1] - wy).abs() < 0.02 * wy, "{c:?}");
    assert!(
        c.magnus_prior_std > 0.0 && c.magnus_prior_std < 0.2,
        "{c:?}"
    );
    assert!(matches!(
        balltraj_predictor::physics::fit::calibrate_priors(
            &refs[..1],
            &params,
            PredictOptions::default().gravity
        ),
        Err(PredictError::Degenerate(_))
    ));
}

#[test]
fn a_tennis_lob_without_spin_lands_where_it_should() {
    // A second ball type and a long, slow flight: catalogue drag, no spin, 60 Hz camera.
    let aero = TENNIS.aero();
    let params = PhysicsParams {
        spin_decay: aero.spin_decay,
        ..PhysicsParams::with_drag(aero.drag_k)
    };
    let start = BallState {
        pos: Vector3::new(0.0, 0.0, 1.0),
        vel: Vector3::new(10.0, -2.0, 9.0),
        spin: Vector3::zeros(),
    };
    let sim = simulate(&TENNIS, start, 0.0, 60.0, 0.0);
    let pts = observed(&sim, 0.8);
    let out = predict(&params, pts, &mut PhysicsWarm::default());
    let err = horizontal(&out.landing.expect("a landing").point, &sim.landing);
    assert!(err < 1e-3, "landing off by {err} m");
}

/// A table-tennis model of constant seed targets (no trained MLP): the physics keys are what vary.
fn table_tennis_model() -> SeedModel {
    SeedModel::with_constant_targets(
        "table_tennis",
        BallConstants {
            c_y2: -1.87,
            c_z3: -12.0,
        },
        [0.0; 3],
    )
}

#[test]
fn the_model_file_carries_the_physics_prior() {
    let mut m = table_tennis_model();
    // Absent fields: the defaults, and the file does not mention them.
    let (toml, weights) = m.to_parts().expect("encode");
    assert!(!toml.contains("magnus_prior"), "{toml}");
    let back = SeedModel::from_parts(&toml, &weights).expect("decode");
    assert_eq!(back.physics, PhysicsConstants::default());
    let p = PhysicsParams::from_model(&back);
    assert_eq!(p.magnus_prior_std, 10.0);
    assert_eq!(p.drag_k, 0.1);
    // Set fields round-trip.
    m.physics = PhysicsConstants {
        magnus_prior_mean: [0.1, 2.5, -0.3],
        magnus_prior_std: 0.8,
        magnus_prior_std_after_bounce: Some(3.2),
        position_std: 0.003,
        spin_decay: 0.05,
        drag_prior_std: 0.02,
        window: 80,
        launch_frames: 4,
        launch_frame_weight: 0.1,
        uncertainty_scale: 2.5,
        model_error_accel: 0.04,
        uncertainty_scale_after_bounce: Some(1.25),
        ellipse_mahalanobis2: Some([1.1, 2.4, 4.6, 6.6, 16.0]),
        ellipse_mahalanobis2_after_bounce: Some([0.7, 2.0, 4.6, 6.7, 15.0]),
        time_uncertainty_scale: 1.5,
        time_model_error: 0.004,
        time_uncertainty_scale_after_bounce: Some(0.5),
        time_half_widths: Some([0.66, 1.15, 1.64, 2.14, 3.69]),
        time_half_widths_after_bounce: None,
    };
    let (toml, weights) = m.to_parts().expect("encode");
    assert!(toml.contains("time_uncertainty_scale = 1.5"), "{toml}");
    assert!(toml.contains("launch_frames = 4"), "{toml}");
    assert!(toml.contains("launch_frame_weight = 0.1"), "{toml}");
    assert!(toml.contains("time_model_error = 0.004"), "{toml}");
    // The stated time's variance: the fit's scaled, plus the velocity error's, growing with the
    // time ahead and falling with the speed through the plane.
    let v = m.physics.time_spread_for(false).var(4e-6, 0.25, 2.0);
    assert!((v - (2.25 * 4e-6 + 2.5e-7)).abs() < 1e-18, "{v}");
    assert_eq!(m.physics.time_spread_for(false).var(4e-6, 0.25, -2.0), v);
    // After a bounce the fits take their own scale, the same model error.
    let after = m.physics.time_spread_for(true).var(4e-6, 0.25, 2.0);
    assert!((after - (0.25 * 4e-6 + 2.5e-7)).abs() < 1e-18, "{after}");
    assert_eq!(
        PhysicsConstants {
            time_uncertainty_scale_after_bounce: None,
            ..m.physics
        }
        .time_spread_for(true),
        m.physics.time_spread_for(false)
    );
    assert_eq!(
        PhysicsConstants::default()
            .time_spread_for(false)
            .var(4e-6, 0.25, 0.0),
        4e-6
    );
    assert!(
        toml.contains("time_uncertainty_scale_after_bounce = 0.5"),
        "{toml}"
    );
    // The time's intervals of a level: the model's measured table; after a bounce, with a time
    // scale of its own there and no table, the Gaussian's; none measured, the Gaussian's.
    assert_eq!(
        m.physics.time_half_widths_for(false),
        ([0.66, 1.15, 1.64, 2.14, 3.69], true)
    );
    let gaussian_t = balltraj_predictor::model::gaussian_time_half_widths();
    assert_eq!(m.physics.time_half_widths_for(true), (gaussian_t, false));
    assert_eq!(
        PhysicsConstants {
            time_uncertainty_scale_after_bounce: None,
            ..m.physics
        }
        .time_half_widths_for(true),
        ([0.66, 1.15, 1.64, 2.14, 3.69], true)
    );
    assert!((gaussian_t[2] - 1.644_854).abs() < 1e-6 && (gaussian_t[4] - 2.575_829).abs() < 1e-6);
    assert!(
        toml.contains("ellipse_mahalanobis2 = [1.1, 2.4, 4.6, 6.6, 16.0]"),
        "{toml}"
    );
    // The ellipses of a level: the model's measured table before the bounce, its own after it;
    // after a bounce without a table of its own, the one before it unless the fits there have a
    // scale of their own; none measured, the Gaussian's.
    assert_eq!(
        m.physics.ellipse_mahalanobis2_for(false),
        ([1.1, 2.4, 4.6, 6.6, 16.0], true)
    );
    assert_eq!(
        m.physics.ellipse_mahalanobis2_for(true),
        ([0.7, 2.0, 4.6, 6.7, 15.0], true)
    );
    let no_after_table = PhysicsConstants {
        ellipse_mahalanobis2_after_bounce: None,
        ..m.physics
    };
    let gaussian = balltraj_predictor::model::gaussian_ellipse_mahalanobis2();
    assert_eq!(
        no_after_table.ellipse_mahalanobis2_for(true),
        (gaussian, false)
    );
    let one_scale = PhysicsConstants {
        uncertainty_scale_after_bounce: None,
        ..no_after_table
    };
    assert_eq!(
        one_scale.ellipse_mahalanobis2_for(true),
        ([1.1, 2.4, 4.6, 6.6, 16.0], true)
    );
    assert_eq!(
        PhysicsConstants::default().ellipse_mahalanobis2_for(false),
        (gaussian, false)
    );
    assert!((gaussian[0] - 1.386_294).abs() < 1e-6 && (gaussian[4] - 9.210_340).abs() < 1e-6);
    assert!(toml.contains("model_error_accel = 0.04"), "{toml}");
    assert!(
        toml.contains("uncertainty_scale_after_bounce = 1.25"),
        "{toml}"
    );
    // The fits of the flight after a bounce take their own scale; a model without one, its
    // scale before the bounce.
    assert_eq!(m.physics.uncertainty_scale_for(true), 1.25);
    assert_eq!(m.physics.uncertainty_scale_for(false), 2.5);
    assert_eq!(
        PhysicsConstants {
            uncertainty_scale_after_bounce: None,
            ..m.physics
        }
        .uncertainty_scale_for(true),
        2.5
    );
    assert!(toml.contains("magnus_prior_std = 0.8"), "{toml}");
    assert!(
        toml.contains("magnus_prior_std_after_bounce = 3.2"),
        "{toml}"
    );
    assert!(toml.contains("physics_window = 80"), "{toml}");
    let back = SeedModel::from_parts(&toml, &weights).expect("decode");
    assert_eq!(back, m);
    let p = PhysicsParams::from_model(&back);
    assert_eq!(p.magnus_prior_mean, Vector3::new(0.1, 2.5, -0.3));
    assert_eq!((p.position_std, p.spin_decay), (0.003, 0.05));
    assert_eq!(p.drag_prior_std, 0.02);
    assert_eq!(p.window, 80);
    // The flight after a bounce takes its own Magnus prior std; the flight before, and a model
    // without one, the launches'.
    assert_eq!(PhysicsParams::for_flight(&back, true).magnus_prior_std, 3.2);
    assert_eq!(PhysicsParams::for_flight(&back, false), p);
    assert_eq!((p.launch_frames, p.launch_weight), (4, 0.1));
    let mut plain = back.clone();
    plain.physics.magnus_prior_std_after_bounce = None;
    // (The flight after a bounce weighs no launch frames down.)
    assert_eq!(
        PhysicsParams::for_flight(&plain, true),
        PhysicsParams {
            launch_frames: 0,
            ..PhysicsParams::from_model(&plain)
        }
    );
    // Bad values are named.
    for (from, to, field) in [
        (
            "magnus_prior_std = 0.8",
            "magnus_prior_std = 0.0",
            "constants.magnus_prior_std",
        ),
        (
            "magnus_prior_std_after_bounce = 3.2",
            "magnus_prior_std_after_bounce = -1.0",
            "constants.magnus_prior_std_after_bounce",
        ),
        (
            "magnus_prior_std_after_bounce = 3.2",
            "magnus_prior_std_after_bounce = inf",
            "constants.magnus_prior_std_after_bounce",
        ),
        (
            "position_std = 0.003",
            "position_std = -1.0",
            "constants.position_std",
        ),
        (
            "model_error_accel = 0.04",
            "model_error_accel = -0.1",
            "constants.model_error_accel",
        ),
        (
            "model_error_accel = 0.04",
            "model_error_accel = nan",
            "constants.model_error_accel",
        ),
        (
            "uncertainty_scale_after_bounce = 1.25",
            "uncertainty_scale_after_bounce = 0.0",
            "constants.uncertainty_scale_after_bounce",
        ),
        (
            "uncertainty_scale_after_bounce = 1.25",
            "uncertainty_scale_after_bounce = inf",
            "constants.uncertainty_scale_after_bounce",
        ),
        (
            "spin_decay = 0.05",
            "spin_decay = nan",
            "constants.spin_decay",
        ),
        (
            "time_uncertainty_scale = 1.5",
            "time_uncertainty_scale = 0.0",
            "constants.time_uncertainty_scale",
        ),
        (
            "time_model_error = 0.004",
            "time_model_error = -0.001",
            "constants.time_model_error",
        ),
        (
            "time_model_error = 0.004",
            "time_model_error = inf",
            "constants.time_model_error",
        ),
        (
            "time_uncertainty_scale_after_bounce = 0.5",
            "time_uncertainty_scale_after_bounce = -0.5",
            "constants.time_uncertainty_scale_after_bounce",
        ),
        (
            "time_half_widths = [0.66, 1.15, 1.64, 2.14, 3.69]",
            "time_half_widths = [0.66, 1.15, 1.1, 2.14, 3.69]",
            "constants.time_half_widths",
        ),
        (
            "ellipse_mahalanobis2 = [1.1, 2.4, 4.6, 6.6, 16.0]",
            "ellipse_mahalanobis2 = [1.1, 2.4, 2.4, 6.6, 16.0]",
            "constants.ellipse_mahalanobis2",
        ),
        (
            "ellipse_mahalanobis2 = [1.1, 2.4, 4.6, 6.6, 16.0]",
            "ellipse_mahalanobis2 = [0.0, 2.4, 4.6, 6.6, 16.0]",
            "constants.ellipse_mahalanobis2",
        ),
        (
            "ellipse_mahalanobis2_after_bounce = [0.7, 2.0, 4.6, 6.7, 15.0]",
            "ellipse_mahalanobis2_after_bounce = [0.7, 2.0, 4.6, 6.7, inf]",
            "constants.ellipse_mahalanobis2_after_bounce",
        ),
        (
            "magnus_prior_mean = [0.1, 2.5, -0.3]",
            "magnus_prior_mean = [0.1, inf, -0.3]",
            "constants.magnus_prior_mean[1]",
        ),
        (
            "physics_window = 80",
            "physics_window = 2",
            "constants.physics_window",
        ),
        (
            "physics_window = 80",
            "physics_window = 1001",
            "constants.physics_window",
        ),
    ] {
        assert!(toml.contains(from), "{toml}");
        match SeedModel::from_parts(&toml.replace(from, to), &weights) {
            Err(ModelError::Invalid { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{to}: expected an Invalid error naming {field}, got {other:?}"),
        }
    }
    // A prior mean of the wrong length is a parse error.
    let short = toml.replace(
        "magnus_prior_mean = [0.1, 2.5, -0.3]",
        "magnus_prior_mean = [0.1, 2.5]",
    );
    assert!(matches!(
        SeedModel::from_parts(&short, &weights),
        Err(ModelError::Toml(_))
    ));
    // So is an ellipse table without a value for every level.
    let four = toml.replace(
        "ellipse_mahalanobis2 = [1.1, 2.4, 4.6, 6.6, 16.0]",
        "ellipse_mahalanobis2 = [1.1, 2.4, 4.6, 6.6]",
    );
    assert!(matches!(
        SeedModel::from_parts(&four, &weights),
        Err(ModelError::Toml(_))
    ));
}

/// A camera frame tilted against gravity (as tt-aarinkhadpe's is against its level table): the
/// fit given the frame's gravity (`PredictOptions::gravity`) recovers the flight as in a level frame;
/// with gravity along the frame's -z it misses by millimetres 0.28 s ahead (5.6 mm here: the fitted
/// Magnus vector absorbs part of the tilt).
#[test]
fn gravity_in_a_tilted_camera_frame_is_used_by_the_fit_and_its_forward_flight() {
    let params = PhysicsParams {
        position_std: 1e-5,
        ..tt_params()
    };
    let sim = simulate(&TABLE_TENNIS, drive(), 0.0, 125.0, 0.0);
    // Camera axes = tilt * level axes: 2.3 degrees about x, 1 degree about y.
    let tilt = nalgebra::Rotation3::from_euler_angles(0.04, 0.017, 0.0);
    let cam = |p: &Point| {
        let v = tilt * Vector3::new(p.x, p.y, p.z);
        Point::new(p.t, v.x, v.y, v.z)
    };
    let pts: Vec<Point> = sim.points.iter().map(cam).collect();
    let gravity = tilt * balltraj_predictor::physics::DOWN;
    // 0.28 s ahead: on both the camera's 8 ms grid and the samples' 5 ms one.
    let n = pts.len() - 36;
    let ahead = 0.28;
    let truth = pts
        .iter()
        .find(|p| (p.t - (pts[n - 1].t + ahead)).abs() < 1e-9)
        .expect("an observed point 0.28 s later");
    let error = |g: [f64; 3]| {
        let o = PredictOptions {
            landing_z: -10.0,
            gravity: g,
            ..PredictOptions::default()
        };
        let mut out = Prediction::default();
        predict_physics_lm(
            &params,
            &pts[..n],
            &o,
            &mut PhysicsWarm::default(),
            &mut out,
        )
        .expect("prediction");
        let s = out
            .samples
            .iter()
            .find(|s| (s.t - truth.t).abs() < 1e-9)
            .expect("a sample at the truth's time");
        Vector3::new(s.x - truth.x, s.y - truth.y, s.z - truth.z).norm()
    };
    let tilted = error(gravity.into());
    let level = error(PredictOptions::default().gravity);
    eprintln!("0.28 s ahead: {tilted:.2e} m with the frame's gravity, {level:.2e} m with -z");
    assert!(tilted < 1e-3, "{tilted}");
    assert!(level > 2e-3, "{level}");
    // Gravity that is not finite, points up or is far from G: an error naming it.
    for bad in [[0.0, 0.0, f64::NAN], [0.0, 0.0, 9.8], [0.0, 0.0, -2.0]] {
        let o = PredictOptions {
            gravity: bad,
            ..PredictOptions::default()
        };
        let mut out = Prediction::default();
        let e = predict_physics_lm(
            &params,
            &pts[..n],
            &o,
            &mut PhysicsWarm::default(),
            &mut out,
        )
        .unwrap_err();
        assert!(
            matches!(&e, PredictError::InvalidOptions(m) if m.contains("gravity")),
            "{e:?}"
        );
    }
}

/// A long window that comes to span a bounce: once a warm start no longer fits it, the fit restarts
/// its window at the latest points and grows it again over the flight after the bounce only, so the
/// prediction after the bounce is that of a fit of the post-bounce points alone. (Fitted across the
/// bounce, the streamed landing was off by 1.87 m against 0.15 m for the post-bounce points alone;
/// measured with the restart disabled.)
#[test]
fn a_long_window_restarts_after_a_bounce_and_fits_the_new_flight_alone() {
    let aero = TENNIS.aero();
    let params = PhysicsParams {
        spin_decay: aero.spin_decay,
        window: 200,
        ..PhysicsParams::with_drag(aero.drag_k)
    };
    let start = BallState {
        pos: Vector3::new(0.0, 0.0, 1.0),
        vel: Vector3::new(12.0, 1.0, 4.0),
        spin: Vector3::zeros(),
    };
    let before = simulate(&TENNIS, start, 0.0, 200.0, 0.0);
    // The rebound: from the contact, slower and rising again, a new flight.
    let contact = before.landing;
    let last = before.points[before.points.len() - 1];
    let dt = contact.t - last.t;
    let v_in = Vector3::new(
        (contact.x - last.x) / dt,
        (contact.y - last.y) / dt,
        (contact.z - last.z) / dt,
    );
    let rebound = BallState {
        pos: Vector3::new(contact.x, contact.y, 0.0),
        vel: Vector3::new(0.7 * v_in.x, 0.7 * v_in.y, -0.75 * v_in.z),
        spin: Vector3::zeros(),
    };
    // Sampled on the same 200 Hz clock, continuing after the contact.
    let t0 = last.t + 0.005;
    let after = simulate(&TENNIS, rebound, t0, 200.0, 0.0);
    assert!(before.points.len() > 100 && after.points.len() > 60);
    let mut all = before.points.clone();
    all.extend(after.points.iter().skip(1));
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let all = noisy(&all, 0.001, &mut rng);
    let post = 50;
    let n = before.points.len() + post;
    let mut warm = PhysicsWarm::default();
    let mut streamed = Prediction::default();
    for k in 10..=n {
        streamed = Prediction::default();
        let _ = predict_physics_lm(&params, &all[..k], &opts(), &mut warm, &mut streamed);
    }
    let landing = streamed.landing.expect("a landing").point;
    // The new flight's own landing, and a cold fit of its points alone.
    let truth = after.landing;
    let alone = predict(
        &params,
        &all[before.points.len()..n],
        &mut PhysicsWarm::default(),
    );
    let alone = alone.landing.expect("a landing").point;
    let err = horizontal(&landing, &truth);
    let err_alone = horizontal(&alone, &truth);
    assert!(
        (err - err_alone).abs() < 0.01 && err_alone < 0.3,
        "streamed landing off by {err} m, a fit of the {post} post-bounce points alone by {err_alone} m"
    );
}

/// The landing's stated uncertainty is right when the model and the noise are: 100 noise draws
/// (1 mm, the fit's own `position_std`) of one drive, the default loose Magnus prior, and the true
/// landing's squared Mahalanobis distance in the stated covariance. A covariance off by a factor of
/// 2 in standard deviation puts 44 % or 100 % inside the 90 % ellipse and 16 % or 94 % inside the
/// 50 % one; the bounds are binomial 3-sigma ranges around 0.9 and 0.5 for 100 draws.
/// `model_error_accel`: flights pushed by a constant acceleration the fit does not model, drawn per
/// flight (std 1 m/s^2 per axis) from the latest observed point on. The fit's posterior alone knows
/// only the camera noise and puts few of them inside its 90 % ellipse; with the model error term of
/// that std the ellipse holds about 90 % again (binomial 3-sigma bounds for 100 draws). The state
/// covariance gains exactly [`model_error_covariance`] in its position and velocity blocks.
#[test]
fn the_model_error_term_covers_an_unmodelled_acceleration() {
    let params = PhysicsParams {
        position_std: 0.001,
        ..tt_params()
    };
    let accel = 1.0;
    let clean = simulate(&TABLE_TENNIS, drive(), 0.0, 125.0, 0.0);
    let k = observed(&clean, 0.2).len() - 1;
    let from_t = clean.points[k].t;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (mut with, mut without, mut n) = (0, 0, 0);
    for _ in 0..100 {
        let extra =
            Vector3::new(gaussian(&mut rng), gaussian(&mut rng), gaussian(&mut rng)) * accel;
        let sim = simulate_perturbed(&TABLE_TENNIS, drive(), 0.0, 125.0, 0.0, from_t, extra);
        let p = noisy(&sim.points[..=k], 0.001, &mut rng);
        let mut warm = PhysicsWarm::default();
        let out = predict(&params, &p, &mut warm);
        let l = out.landing.expect("a landing");
        let inside = |a: f64| {
            let u = warm
                .landing_uncertainty(
                    &params,
                    l.point.t,
                    &Vector3::z(),
                    1.0,
                    a,
                    TimeSpread::default(),
                )
                .expect("an uncertainty");
            let d2 = u
                .mahalanobis2(sim.landing.x - l.point.x, sim.landing.y - l.point.y)
                .expect("a regular covariance");
            usize::from(d2 <= 4.605_170_185_988_091)
        };
        with += inside(accel);
        without += inside(0.0);
        n += 1;
        if n == 1 {
            let t = l.point.t;
            let c0 = warm
                .state_covariance(&params, t, 1.0, 0.0)
                .expect("a covariance");
            let c1 = warm
                .state_covariance(&params, t, 1.0, accel)
                .expect("a covariance");
            let q = model_error_covariance(accel, t - p[k].t);
            let d = (c1 - c0).fixed_view::<6, 6>(0, 0) - q;
            assert!(d.amax() <= 1e-9 * q.amax(), "{d}");
            assert!((c1 - c0).fixed_view::<3, 3>(6, 6).amax() == 0.0);
        }
    }
    let (f_with, f_without) = (with as f64 / n as f64, without as f64 / n as f64);
    eprintln!(
        "inside the 90 % ellipse: {f_with:.2} with the model error term, {f_without:.2} without"
    );
    assert!((0.81..=0.99).contains(&f_with), "{f_with} with the term");
    assert!(f_without < 0.6, "{f_without} without the term");
}

#[test]
fn the_stated_landing_uncertainty_covers_the_true_landing_as_often_as_it_says() {
    let params = PhysicsParams {
        position_std: 0.001,
        ..tt_params()
    };
    let sim = simulate(&TABLE_TENNIS, drive(), 0.0, 125.0, 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for remaining in [0.2, 0.1] {
        let pts = observed(&sim, remaining);
        let (mut in50, mut in90, mut n) = (0, 0, 0);
        let mut time_z = Vec::new();
        for _ in 0..100 {
            let p = noisy(pts, 0.001, &mut rng);
            let mut warm = PhysicsWarm::default();
            let out = predict(&params, &p, &mut warm);
            let l = out.landing.expect("a landing");
            let u = warm
                .landing_uncertainty(
                    &params,
                    l.point.t,
                    &Vector3::z(),
                    1.0,
                    0.0,
                    TimeSpread::default(),
                )
                .expect("an uncertainty");
            let d2 = u
                .mahalanobis2(sim.landing.x - l.point.x, sim.landing.y - l.point.y)
                .expect("a regular covariance");
            n += 1;
            in50 += usize::from(d2 <= 2.0 * std::f64::consts::LN_2);
            in90 += usize::from(d2 <= 4.605_170_185_988_091);
            time_z.push(((sim.landing.t - l.point.t) / u.time_std).abs());
        }
        time_z.sort_by(f64::total_cmp);
        let (f50, f90) = (in50 as f64 / n as f64, in90 as f64 / n as f64);
        let tz = time_z[time_z.len() / 2];
        eprintln!(
            "{remaining} s left ({} points): {f50:.2} inside the 50 % ellipse, {f90:.2} inside the \
             90 %; median |time error| / time std {tz:.2} (0.67 when right)",
            pts.len()
        );
        assert!(
            (0.35..=0.65).contains(&f50),
            "{f50} inside the 50 % ellipse"
        );
        assert!(
            (0.81..=0.99).contains(&f90),
            "{f90} inside the 90 % ellipse"
        );
        assert!(
            (0.45..=0.95).contains(&tz),
            "median |time error| / std {tz}"
        );
    }
}

/// A served landing's and intercept's stated time spread is the fit's, times the model's
/// `time_uncertainty_scale`, plus its `time_model_error` (a velocity error along the plane's
/// normal) times the time ahead over the speed through the plane; the spread within the plane is
/// untouched. A fit of the flight after a bounce takes `time_uncertainty_scale_after_bounce`.
#[test]
fn the_stated_time_spread_is_the_fits_scaled_plus_a_velocity_error_over_the_speed_through_the_plane()
 {
    use balltraj_predictor::intercept::{InterceptPlane, Intercepts, Phase};
    use balltraj_predictor::rebound::Continuation;
    use balltraj_predictor::seed::WarmStart;
    let sim = simulate(&TABLE_TENNIS, drive(), 0.0, 150.0, 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let pts = noisy(observed(&sim, 0.25), 0.002, &mut rng);
    let latest = pts.last().expect("points").t;
    let mut model = table_tennis_model();
    model.drag_k = TABLE_TENNIS.aero().drag_k;
    model.physics.magnus_prior_std = 0.5;
    let plane = InterceptPlane::new(
        Vector3::new(0.0, 0.0, 0.2),
        Vector3::new(0.0, 0.0, -1.0),
        false,
        Phase::Any,
    )
    .expect("a plane");
    // (landing time std, its covariance, time ahead; intercept time std, its covariance, speed
    // through the plane, time ahead)
    let served = |model: &SeedModel, after_bounce: bool| {
        let mut warm = WarmStart::default();
        warm.set_after_bounce(after_bounce);
        let mut out = Prediction::default();
        let opts = PredictOptions {
            method: Method::Physics,
            ..opts()
        };
        balltraj_predictor::predict(model, &pts, &opts, &mut warm, &mut out).expect("predicted");
        let l = out.landing.expect("a landing");
        let u = warm
            .landing_uncertainty(model, Method::Physics, l.point.t, &Vector3::z())
            .expect("a landing spread");
        let mut found = Intercepts::new(vec![plane]);
        found.update(
            model,
            Method::Physics,
            &pts,
            &out,
            &Continuation::default(),
            &warm,
        );
        let hit = found.found[0].expect("the plane is crossed");
        let hu = hit.uncertainty.expect("an intercept spread");
        (
            (u.time_std, u.cov_xy, l.point.t - latest),
            (hu.time_std, hu.cov, -hit.velocity.z, hit.point.t - latest),
        )
    };
    let (base_l, base_i) = served(&model, false);
    assert!(base_l.0 > 0.0 && base_i.0 > 0.0);
    // A scale: both time spreads by that factor, nothing else.
    model.physics.time_uncertainty_scale = 2.0;
    let (l, i) = served(&model, false);
    assert!((l.0 / base_l.0 - 2.0).abs() < 1e-12 && (i.0 / base_i.0 - 2.0).abs() < 1e-12);
    assert_eq!((l.1, i.1), (base_l.1, base_i.1));
    // A velocity error: (c tau / v_n)^2 added, v_n the speed through the plane (the landing's:
    // the flight's descent at the table, about the simulated one).
    model.physics.time_uncertainty_scale = 1.0;
    model.physics.time_model_error = 0.05;
    let (l, i) = served(&model, false);
    let extra_i = (0.05 * i.3 / i.2).powi(2);
    assert!(
        ((i.0 * i.0 - base_i.0 * base_i.0) / extra_i - 1.0).abs() < 1e-9,
        "{i:?} vs {base_i:?}"
    );
    let vz = (l.2 * 0.05) / (l.0 * l.0 - base_l.0 * base_l.0).sqrt();
    let descent = -sim_descent(&sim);
    assert!((vz / descent - 1.0).abs() < 0.05, "{vz} vs {descent}");
    // After a bounce: the scale after it, the same model error.
    model.physics.time_model_error = 0.0;
    model.physics.time_uncertainty_scale_after_bounce = Some(3.0);
    let (base_after, _) = served(
        &SeedModel {
            physics: PhysicsConstants {
                time_uncertainty_scale_after_bounce: None,
                ..model.physics
            },
            ..model.clone()
        },
        true,
    );
    let (after, after_i) = served(&model, true);
    assert!((after.0 / base_after.0 - 3.0).abs() < 1e-12, "{after:?}");
    assert!(after_i.0 > 0.0);
    let (before, _) = served(&model, false);
    assert!((before.0 / base_l.0 - 1.0).abs() < 1e-12);
}

/// The simulated flight's vertical speed where it meets the table (from its last two points).
fn sim_descent(sim: &Sim) -> f64 {
    let n = sim.points.len();
    let (a, b) = (sim.points[n - 2], sim.points[n - 1]);
    (b.z - a.z) / (b.t - a.t)
}

/// The horizontal direction of flight at point `i` (what the fit's frame takes as along the flight).
fn heading_at(pts: &[Point], i: usize) -> Vector3<f64> {
    Vector3::new(pts[i].x - pts[i - 1].x, pts[i].y - pts[i - 1].y, 0.0).normalize()
}

/// A flight whose first `k` frames lie off its free flight as a launcher's exit frames do, by
/// `off` (metres; the first frame most, falling linearly to 0 at frame k).
fn with_launch_offsets(pts: &[Point], k: usize, off: Vector3<f64>) -> Vec<Point> {
    pts.iter()
        .enumerate()
        .map(|(i, p)| {
            let f = if i < k {
                (k - i) as f64 / k as f64
            } else {
                0.0
            };
            Point::new(p.t, p.x + f * off.x, p.y + f * off.y, p.z + f * off.z)
        })
        .collect()
}

#[test]
fn launch_frames_weighed_down_pull_a_short_fit_less_and_nothing_once_the_window_has_passed_them() {
    let base = PhysicsParams {
        position_std: 1e-4,
        window: 25,
        ..tt_params()
    };
    let weighed = PhysicsParams {
        launch_frames: 4,
        launch_weight: 0.05,
        ..base
    };
    let sim = simulate(&TABLE_TENNIS, drive(), 0.0, 125.0, 0.0);
    // Along the flight and upward in the frame of the fit of 20 points (its latest point's heading).
    let d = heading_at(&sim.points, 19);
    let moved = with_launch_offsets(&sim.points, 4, d * 0.010 + Vector3::new(0.0, 0.0, 0.004));
    let landing = |params: &PhysicsParams, pts: &[Point]| {
        let out = predict(params, pts, &mut PhysicsWarm::default());
        let l = out.landing.expect("a landing");
        (horizontal(&l.point, &sim.landing), l.time_to_landing)
    };
    // 20 points, all in the window: the offset frames move the landing by centimetres; weighed
    // down, by a fraction of that.
    let (plain, _) = landing(&base, &moved[..20]);
    let (down, _) = landing(&weighed, &moved[..20]);
    let (exact, _) = landing(&base, &sim.points[..20]);
    eprintln!(
        "20 points: plain {plain:.4} m, weighed down {down:.4} m, exact frames {exact:.2e} m"
    );
    assert!(plain > 0.01, "the offsets must matter: {plain}");
    assert!(down < 0.25 * plain, "weighed down {down} vs {plain}");
    // Weight 1 is the plain fit; on exact frames the weighting changes nothing that matters.
    let one = PhysicsParams {
        launch_weight: 1.0,
        ..weighed
    };
    assert_eq!(landing(&one, &moved[..20]), landing(&base, &moved[..20]));
    assert!(landing(&weighed, &sim.points[..20]).0 < 1e-3);
    // Once the 25-point window no longer reaches the first four frames, the fits are the same.
    assert_eq!(
        landing(&weighed, &moved[..40]),
        landing(&base, &moved[..40])
    );
    // The sideways coordinate keeps its weight: first frames off sideways pull the weighed fit as
    // they pull the plain one (within a fifth).
    let side = with_launch_offsets(&sim.points, 4, Vector3::new(-d.y, d.x, 0.0) * 0.010);
    let (side_plain, _) = landing(&base, &side[..20]);
    let (side_down, _) = landing(&weighed, &side[..20]);
    eprintln!("sideways: plain {side_plain:.4} m, weighed {side_down:.4} m");
    assert!(side_plain > 0.005 && (side_down - side_plain).abs() < 0.2 * side_plain);
}

#[test]
fn a_flight_after_a_bounce_weighs_no_launch_frames_down() {
    let mut m = table_tennis_model();
    m.physics.launch_frames = 4;
    m.physics.launch_frame_weight = 0.1;
    let before = PhysicsParams::for_flight(&m, false);
    assert_eq!((before.launch_frames, before.launch_weight), (4, 0.1));
    assert_eq!(PhysicsParams::for_flight(&m, true).launch_frames, 0);
    // The file's checks name the field.
    for (field, toml_line) in [
        ("launch_frame_weight", "launch_frame_weight = 0.0"),
        ("launch_frame_weight", "launch_frame_weight = 1.5"),
        ("launch_frames", "launch_frames = 5000"),
    ] {
        let (toml, weights) = m.to_parts().expect("encode");
        let edited = toml
            .lines()
            .filter(|l| !l.starts_with("launch_frame"))
            .map(|l| {
                if l.starts_with("drag_k = ") {
                    format!("{l}\n{toml_line}")
                } else {
                    l.to_string()
                }
            })
            .collect::<Vec<_>>()
            .join("\n");
        let e = SeedModel::from_parts(&edited, &weights).expect_err(toml_line);
        assert!(e.to_string().contains(field), "{toml_line}: {e}");
    }
}
