//! The served bounce's stated spread (`BounceContact.uncertainty`, and the second landing's): right
//! when the model and the noise are, and widened by the model's learned residual spread of the
//! rebound velocity.
use balltraj_predictor::bounce_predict::{
    BounceModel, TablePlane, bounce_on_plane, rising_crossing,
};
use balltraj_predictor::model::{BounceParams, SeedModel};
use balltraj_predictor::physics::balls::TABLE_TENNIS;
use balltraj_predictor::physics::{BallState, rk4_step};
use balltraj_predictor::rebound::{
    BounceSetup, ContactSource, Continuation, ReboundUncertainty, contact_axes, gravity_of_frame,
};
use balltraj_predictor::{Method, Point, PredictOptions, Prediction, WarmStart, predict};
use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The level table the flights bounce on (the ball centre's contact plane).
const PLANE: TablePlane = TablePlane {
    a: 0.02,
    b: 0.0,
    c: 0.0,
};

const VEL: Vector3<f64> = Vector3::new(0.2, 5.0, 1.0);
const SPIN: Vector3<f64> = Vector3::new(-300.0, 20.0, 40.0);
/// The model's spin prior spread, 1/s (the shipped table-tennis model's is 0.22).
const PRIOR_STD: f64 = 0.3;

/// A topspin drive from 0.4 m: observed points at 125 Hz until 0.12 s before its bounce, and the
/// true flight after it (RK4 at 0.1 ms, the catalogue's bounce at the bisected contact).
struct Shot {
    points: Vec<Point>,
    /// (t, position) every 0.1 ms after the contact.
    after: Vec<(f64, Vector3<f64>)>,
    contact_t: f64,
}

fn shot(spin: Vector3<f64>) -> Shot {
    let aero = TABLE_TENNIS.aero();
    let model = BounceModel::from_spec(&TABLE_TENNIS);
    let mut s = BallState {
        pos: Vector3::new(0.1, -1.3, 0.4),
        vel: VEL,
        spin,
    };
    let dt = 1e-4;
    let every = 80; // 125 Hz
    let (mut t, mut i) = (0.0, 0usize);
    let mut flight = vec![Point::new(0.0, s.pos.x, s.pos.y, s.pos.z)];
    let mut after = Vec::new();
    let mut contact_t = None;
    while t < 1.5 {
        let next = rk4_step(&aero, &s, dt);
        if contact_t.is_none() && PLANE.distance(&s.pos) > 0.0 && PLANE.distance(&next.pos) <= 0.0 {
            let f = PLANE.distance(&s.pos) / (PLANE.distance(&s.pos) - PLANE.distance(&next.pos));
            let at = rk4_step(&aero, &s, f * dt);
            contact_t = Some(t + f * dt);
            s = rk4_step(&aero, &bounce_on_plane(&at, &PLANE, &model), (1.0 - f) * dt);
        } else {
            s = next;
        }
        t += dt;
        i += 1;
        match contact_t {
            None if i.is_multiple_of(every) => {
                flight.push(Point::new(t, s.pos.x, s.pos.y, s.pos.z))
            }
            Some(_) => after.push((t, s.pos)),
            None => {}
        }
    }
    let tc = contact_t.expect("the drive bounces");
    let points = flight.into_iter().filter(|p| p.t <= tc - 0.12).collect();
    Shot {
        points,
        after,
        contact_t: tc,
    }
}

/// Standard normal by Box-Muller.
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u: f64 = rng.random::<f64>().max(1e-300);
    let v: f64 = rng.random();
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

/// The catalogue table-tennis model with the physical bounce and a loose spin prior, its fit told
/// the points' true noise `sigma`.
fn model(sigma: f64, residual_std: [f64; 3]) -> (SeedModel, BounceSetup) {
    let aero = TABLE_TENNIS.aero();
    let mut model = SeedModel::with_constant_targets(
        "rebound-spread",
        balltraj_predictor::model::BallConstants {
            c_y2: -0.1,
            c_z3: -4.0,
        },
        [-3.0, 0.01, -4.0],
    );
    model.drag_k = aero.drag_k;
    model.physics.spin_decay = aero.spin_decay;
    model.physics.position_std = sigma;
    model.physics.window = 200;
    // A spin prior of a realistic spread around the drive's Magnus vector in its flight frame: the
    // spin along the flight exerts no force, so only the prior holds it, and the bounce's friction
    // feels it.
    let w = SPIN * aero.magnus_k;
    let heading = VEL.y.atan2(VEL.x);
    let (sin, cos) = heading.sin_cos();
    model.physics.magnus_prior_mean = [cos * w.x + sin * w.y, -sin * w.x + cos * w.y, w.z];
    model.physics.magnus_prior_std = PRIOR_STD;
    let bounce = BounceParams {
        rebound_velocity_std: residual_std,
        ..BounceParams::from_spec(&TABLE_TENNIS)
    };
    let setup = BounceSetup {
        surface: Some(PLANE),
        bounce: Some(bounce),
        gravity: gravity_of_frame(None),
        own_surface: true,
    };
    (model, setup)
}

/// One cold physics update on `pts` through `finish`.
fn serve(model: &SeedModel, setup: &BounceSetup, pts: &[Point]) -> Continuation {
    let opts = PredictOptions {
        method: Method::Physics,
        ..PredictOptions::default()
    };
    let mut warm = WarmStart::default();
    let mut out = Prediction::default();
    let mut cont = Continuation::default();
    let run = setup.run_options(&opts, pts);
    predict(model, pts, &run, &mut warm, &mut out).expect("a prediction");
    setup.finish(model, &opts, pts, &warm, &mut out, &mut cont);
    cont
}

/// Where `points` rise through `z` after `after_t`, and the velocity there (finite differences).
fn crossing(points: &[Point], z: f64, after_t: f64) -> Option<(Point, Vector3<f64>)> {
    let c = rising_crossing(points, z, after_t)?;
    let i = points.iter().position(|p| p.t >= c.t)?;
    let (a, b) = (points[i - 1], points[i]);
    let dt = b.t - a.t;
    Some((c, Vector3::new(b.x - a.x, b.y - a.y, b.z - a.z) / dt))
}

/// 100 drives, each with its spin drawn from the model's spin prior and 1 mm of noise on its
/// points, fitted and bounced as served: where the true flight rises through 0.15 m after the
/// bounce (about 0.1 s after it), in the stated spread of the served crossing there
/// ([`ReboundUncertainty::crossing_cov`], the replay protocol's use). Squared Mahalanobis
/// distances of a right 2D covariance are chi-squared with 2 degrees of freedom: 50 % within
/// 1.386, 90 % within 4.605. A covariance off by a factor of 2 in standard deviation puts 16 % or
/// 94 % inside the 50 % ellipse and 44 % or 100 % inside the 90 % one; the bounds are binomial
/// 3-sigma ranges. (In 3D the spread's thinnest direction, about 0.6 mm, is finer than what the
/// straight-line propagation neglects, about 1 mm: a 3D check there covers 70-75 % in the 90 %
/// ellipsoid, and each axis alone has z-scores of rms 0.9-1.1.)
#[test]
fn the_stated_rebound_spread_covers_the_true_crossing_after_the_bounce_as_often_as_it_says() {
    let sigma = 0.001;
    let z = 0.15;
    let (model, setup) = model(sigma, [0.0; 3]);
    let magnus_k = TABLE_TENNIS.aero().magnus_k;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (mut in50, mut in90, n) = (0usize, 0usize, 100);
    let (mut second50, mut second90, mut time_z) = (0usize, 0usize, Vec::new());
    for _ in 0..n {
        // The drive's spin drawn from the model's prior, so that the stated posterior is the
        // spread of the truth around the prediction.
        let draw = Vector3::from_fn(|_, _| PRIOR_STD * gaussian(&mut rng));
        let shot = shot(SPIN + draw / magnus_k);
        let pts: Vec<Point> = shot
            .points
            .iter()
            .map(|p| {
                Point::new(
                    p.t,
                    p.x + sigma * gaussian(&mut rng),
                    p.y + sigma * gaussian(&mut rng),
                    p.z + sigma * gaussian(&mut rng),
                )
            })
            .collect();
        let cont = serve(&model, &setup, &pts);
        let c = cont.contact.expect("a contact");
        assert_eq!(c.source, ContactSource::PhysicsFit);
        let u = c.uncertainty.expect("a stated spread");
        let (predicted, vel) = crossing(&cont.samples, z, c.point.t).expect("a served crossing");
        let truth: Vec<Point> = shot
            .after
            .iter()
            .map(|(t, p)| Point::new(*t, p.x, p.y, p.z))
            .collect();
        let (truth, _) = crossing(&truth, z, shot.contact_t).expect("a true crossing");
        let cov = u
            .crossing_cov(predicted.t - c.point.t, &vel, &Vector3::z())
            .expect("a crossing spread");
        let spread = balltraj_predictor::LandingUncertainty {
            cov_xy: [cov[(0, 0)], cov[(0, 1)], cov[(1, 1)]],
            time_std: 0.0,
        };
        let d2 = spread
            .mahalanobis2(truth.x - predicted.x, truth.y - predicted.y)
            .expect("a regular covariance");
        in50 += usize::from(d2 <= 2.0 * std::f64::consts::LN_2);
        in90 += usize::from(d2 <= 4.605_170_185_988_091);
        // The second landing (about 0.45 s after the bounce, where the flight meets the table's
        // plane again) in its stated spread.
        let second = cont.second_landing.expect("a second landing");
        let su = second.uncertainty.expect("a second landing spread");
        let true_second = second_contact(&shot).expect("the true flight comes down again");
        let d2 = su
            .mahalanobis2(
                true_second.x - second.point.x,
                true_second.y - second.point.y,
            )
            .expect("a regular covariance");
        second50 += usize::from(d2 <= 2.0 * std::f64::consts::LN_2);
        second90 += usize::from(d2 <= 4.605_170_185_988_091);
        time_z.push(((true_second.t - second.point.t) / su.time_std).abs());
    }
    let (f50, f90) = (in50 as f64 / n as f64, in90 as f64 / n as f64);
    eprintln!("crossing: {f50:.2} inside the 50 % ellipse, {f90:.2} inside the 90 %");
    assert!(
        (0.35..=0.65).contains(&f50),
        "{f50} inside the 50 % ellipse"
    );
    assert!(
        (0.81..=0.99).contains(&f90),
        "{f90} inside the 90 % ellipse"
    );
    let (f50, f90) = (second50 as f64 / n as f64, second90 as f64 / n as f64);
    time_z.sort_by(f64::total_cmp);
    let tz = time_z[time_z.len() / 2];
    eprintln!(
        "second landing: {f50:.2} inside the 50 % ellipse, {f90:.2} inside the 90 %; median \
         |time error| / time std {tz:.2} (0.67 when right)"
    );
    // Looser than the crossing's: over the half second to the second landing the bounce's
    // friction and the spin's spread act beyond first order (five seeds: 37-51 % and 71-84 %, time
    // ratio 0.65-0.89). A spread a factor of 2 too narrow gives 16 % and 44 %; too wide, 94 % and
    // 100 %; without the Magnus vector's part the time ratio was 1.75-2.36.
    assert!(
        (0.3..=0.7).contains(&f50),
        "second landing: {f50} inside the 50 % ellipse"
    );
    assert!(
        (0.65..=0.99).contains(&f90),
        "second landing: {f90} inside the 90 % ellipse"
    );
    assert!(
        (0.45..=0.95).contains(&tz),
        "second landing: median |time error| / std {tz}"
    );
}

/// Where the true flight after the bounce comes down through the table's plane again.
fn second_contact(shot: &Shot) -> Option<Point> {
    let d = |p: &Vector3<f64>| PLANE.distance(p);
    shot.after.windows(2).find_map(|w| {
        let ((t0, p0), (t1, p1)) = (w[0], w[1]);
        (d(&p0) > 0.0 && d(&p1) <= 0.0).then(|| {
            let f = d(&p0) / (d(&p0) - d(&p1));
            let p = p0 + (p1 - p0) * f;
            Point::new(t0 + (t1 - t0) * f, p.x, p.y, p.z)
        })
    })
}

/// The learned residual spread adds, in the contact's axes, to the rebound velocity's covariance
/// and to nothing else.
#[test]
fn the_residual_spread_widens_the_rebound_velocity_in_the_contacts_axes() {
    let shot = shot(SPIN);
    let pts = &shot.points;
    let (plain, setup) = model(0.001, [0.0; 3]);
    let residual = [0.1, 0.3, 0.2];
    let (_, widened) = model(0.001, residual);
    let a = serve(&plain, &setup, pts);
    let b = serve(&plain, &widened, pts);
    let (ca, cb) = (a.contact.expect("contact"), b.contact.expect("contact"));
    let (ua, ub) = (
        ca.uncertainty.expect("spread").matrix(),
        cb.uncertainty.expect("spread").matrix(),
    );
    let d = ub - ua;
    let r = contact_axes(&ca.vel_in);
    let back = r.inverse();
    let q = back.matrix()
        * Matrix3::from_diagonal(&Vector3::from(residual.map(|s| s * s)))
        * back.matrix().transpose();
    for i in 0..6 {
        for j in 0..6 {
            let want = if i >= 3 && j >= 3 {
                q[(i - 3, j - 3)]
            } else {
                0.0
            };
            assert!(
                (d[(i, j)] - want).abs() < 1e-12,
                "({i}, {j}): {} vs {want}",
                d[(i, j)]
            );
        }
    }
    // The packing round-trips.
    let u = ReboundUncertainty::from_matrix(&ub);
    assert_eq!(u.matrix(), ub);
}

/// `[bounce] rebound_fit_scale` multiplies the physics fit's part of the stated spread after the
/// bounce (its square the covariance), and the residual spread is added after it.
#[test]
fn the_rebound_fit_scale_scales_the_fits_part_of_the_spread() {
    let shot = shot(SPIN);
    let pts = &shot.points;
    let (plain, setup) = model(0.001, [0.0; 3]);
    let scaled = |fit_scale: f64, residual: [f64; 3]| {
        let (_, mut s) = model(0.001, residual);
        s.bounce.as_mut().unwrap().rebound_fit_scale = fit_scale;
        serve(&plain, &s, pts)
            .contact
            .expect("contact")
            .uncertainty
            .expect("spread")
            .matrix()
    };
    let base = serve(&plain, &setup, pts)
        .contact
        .expect("contact")
        .uncertainty
        .expect("spread")
        .matrix();
    let half = scaled(0.5, [0.0; 3]);
    assert!(
        (half - base * 0.25).norm() < 1e-12 * base.norm(),
        "{half} vs {base}"
    );
    // With a residual: 0.25 of the fit's part plus the residual's part alone.
    let residual = [0.1, 0.3, 0.2];
    let both = scaled(0.5, residual);
    let residual_only = scaled(1.0, residual) - base;
    assert!(
        (both - (base * 0.25 + residual_only)).norm() < 1e-12 * both.norm(),
        "{both}"
    );
}

/// A fit of the flight after a bounce (`WarmStart::set_after_bounce`) states its spread with the
/// model's `uncertainty_scale_after_bounce`, a fit of the flight before one with
/// `uncertainty_scale`: without a model error term the covariance goes with the scale squared. A
/// model without the scale after the bounce states both alike.
#[test]
fn the_flight_after_a_bounce_states_its_spread_with_its_own_scale() {
    let (mut model, _) = model(0.001, [0.0; 3]);
    model.physics.uncertainty_scale = 1.0;
    model.physics.uncertainty_scale_after_bounce = Some(3.0);
    let pts = shot(SPIN).points;
    let landing_cov = |model: &SeedModel, after: bool| {
        let mut warm = WarmStart::default();
        warm.set_after_bounce(after);
        let mut out = Prediction::default();
        let opts = PredictOptions {
            method: Method::Physics,
            landing_z: PLANE.a,
            ..PredictOptions::default()
        };
        predict(model, &pts, &opts, &mut warm, &mut out).expect("a prediction");
        let l = out.landing.expect("a landing");
        let u = warm
            .landing_uncertainty(model, Method::Physics, l.point.t, &Vector3::z())
            .expect("a stated spread");
        let c = warm
            .state_covariance(model, Method::Physics, l.point.t)
            .expect("a state covariance");
        (u.cov_xy, c[(0, 0)])
    };
    let (before, state_before) = landing_cov(&model, false);
    let (after, state_after) = landing_cov(&model, true);
    for i in [0, 2] {
        assert!(
            (after[i] / before[i] - 9.0).abs() < 1e-9,
            "{after:?} {before:?}"
        );
    }
    assert!((state_after / state_before - 9.0).abs() < 1e-9);
    model.physics.uncertainty_scale_after_bounce = None;
    assert_eq!(landing_cov(&model, true), landing_cov(&model, false));
}

/// A correction stage's `time_spread_scale` multiplies every time spread carried from the
/// rebound's (the crossing time of a plane after the bounce, the second landing's) and no place:
/// the rebound's covariance, the crossings' places and the second landing's place spread are those
/// of the same stage without it.
#[test]
fn a_stages_time_spread_scale_scales_the_times_after_the_bounce_and_no_place() {
    use balltraj_predictor::intercept::{InterceptPlane, Intercepts, Phase};
    use balltraj_predictor::rebound_correction::{FEATURE_NAMES, FEATURES, ReboundCorrection};
    let shot = shot(SPIN);
    let pts = &shot.points;
    let (plain, setup) = model(0.001, [0.1, 0.3, 0.2]);
    let stage = |time_spread_scale: Option<f64>| {
        let mut m = plain.clone();
        // A stage that changes nothing but states its spread (no velocity or time change).
        m.rebound_correction = vec![ReboundCorrection {
            crossing_z: 0.15,
            features: FEATURE_NAMES.iter().map(|s| s.to_string()).collect(),
            mean: [0.0; FEATURES],
            scale: [1.0; FEATURES],
            intercept: [0.0, 0.0],
            length: 1.0,
            linear: 0.0,
            max_norm: 1.0,
            rows: vec![[0.0; FEATURES]],
            alpha: vec![[0.0, 0.0]],
            observed_from_s: None,
            observed_below_s: None,
            points_from: None,
            points_below: None,
            residual_std: Some([0.1, 0.3, 0.2]),
            fit_scale: Some(0.5),
            time_intercept: None,
            time_length: None,
            time_linear: None,
            time_max_s: None,
            time_alpha: None,
            time_spread_scale,
        }];
        m.rebound_correction[0].validate().expect("a valid stage");
        serve(&m, &setup, pts)
    };
    let (one, two) = (stage(None), stage(Some(2.0)));
    let (c1, c2) = (one.contact.expect("contact"), two.contact.expect("contact"));
    let (u1, u2) = (
        c1.uncertainty.expect("spread"),
        c2.uncertainty.expect("spread"),
    );
    assert_eq!(u1.cov, u2.cov);
    assert_eq!((u1.time_scale, u2.time_scale), (1.0, 2.0));
    assert_eq!(one.samples, two.samples);
    // The rise through 0.15 m: the same place spread, four times the time variance.
    let rise = rising_crossing(&one.samples, 0.15, c1.point.t).expect("rises");
    assert_eq!(
        u1.level_crossing_spread(&one.samples, c1.point.t, &rise),
        u2.level_crossing_spread(&two.samples, c2.point.t, &rise)
    );
    let (v1, _) = u1
        .level_crossing_time(&one.samples, c1.point.t, &rise)
        .expect("a time spread");
    let (v2, _) = u2
        .level_crossing_time(&two.samples, c2.point.t, &rise)
        .expect("a time spread");
    assert!(v1 > 0.0 && (v2 - 4.0 * v1).abs() < 1e-12 * v2, "{v1} {v2}");
    // The intercepts after the bounce, as the server states them.
    let plane = InterceptPlane::new(
        Vector3::new(0.0, 0.0, 0.15),
        Vector3::z(),
        false,
        Phase::AfterBounce,
    )
    .expect("a plane");
    let latest = &pts[pts.len() - 1];
    let stated = |cont: &Continuation| {
        let pred = Prediction {
            samples: cont
                .samples
                .iter()
                .filter(|p| p.t > latest.t)
                .copied()
                .collect(),
            ..Prediction::default()
        };
        let mut i = Intercepts::new(vec![plane]);
        i.update_carried(pts, &pred, cont.contact.as_ref());
        i.found[0]
            .expect("a crossing")
            .uncertainty
            .expect("a spread")
    };
    let (i1, i2) = (stated(&one), stated(&two));
    assert_eq!(i1.cov, i2.cov);
    assert!(
        i1.time_std > 0.0 && (i2.time_std - 2.0 * i1.time_std).abs() < 1e-12 * i2.time_std,
        "{i1:?} {i2:?}"
    );
    // The second landing: its place spread as it was, twice the time's std.
    let (s1, s2) = (
        one.second_landing
            .expect("a second landing")
            .uncertainty
            .expect("a spread"),
        two.second_landing
            .expect("a second landing")
            .uncertainty
            .expect("a spread"),
    );
    assert_eq!(s1.cov_xy, s2.cov_xy);
    assert!((s2.time_std - 2.0 * s1.time_std).abs() < 1e-12 * s2.time_std);
}
