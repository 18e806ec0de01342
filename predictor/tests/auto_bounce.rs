//! Auto through the bounce: its flight after the bounce goes on from the physics fit's own contact
//! (the state the bounce map and the rebound correction are learned on), as the physics method's
//! does, while its first landing stays its own composed one.
mod common;

use balltraj_predictor::auto::{LOOKAHEADS, METHODS};
use balltraj_predictor::bounce_predict::{TablePlane, landing_on_plane};
use balltraj_predictor::model::{BounceParams, SeedModel};
use balltraj_predictor::physics::balls::TABLE_TENNIS;
use balltraj_predictor::rebound::{BounceSetup, ContactSource, Continuation, gravity_of_frame};
use balltraj_predictor::{Method, PredictOptions, Prediction, WarmStart, predict};
use common::*;
use nalgebra::Vector3;

const PLANE: TablePlane = TablePlane {
    a: 0.04,
    b: -0.04,
    c: -0.02,
};

/// Streams `pts` through `method` with the bounce on, on `surface` (`None`: the level plane at the
/// options' landing height); the last update's prediction and continuation.
fn stream(
    model: &SeedModel,
    method: Method,
    pts: &[balltraj_predictor::Point],
    surface: Option<TablePlane>,
    warm: &mut WarmStart,
) -> (Prediction, Continuation) {
    let setup = BounceSetup {
        surface,
        bounce: Some(BounceParams::from_spec(&TABLE_TENNIS)),
        gravity: gravity_of_frame(surface.as_ref()),
        own_surface: true,
    };
    let opts = PredictOptions {
        method,
        ..PredictOptions::default()
    };
    let mut out = Prediction::default();
    let mut cont = Continuation::default();
    for n in 1..=pts.len() {
        let run = setup.run_options(&opts, &pts[..n]);
        if predict(model, &pts[..n], &run, warm, &mut out).is_ok() {
            setup.finish(model, &opts, &pts[..n], warm, &mut out, &mut cont);
        }
    }
    (out, cont)
}

/// A constant-target seed model whose auto takes each look-ahead `k`'s horizontal from the method
/// `horizontal(k)` and its vertical from `vertical(k)` (rows: seed, seed_free, physics, parabola),
/// the best method alone, prior only.
fn auto_model(horizontal: impl Fn(usize) -> usize, vertical: impl Fn(usize) -> usize) -> SeedModel {
    let cf = ClosedForm::table_tennis(0.0, 0.2);
    let mut model = SeedModel::with_constant_targets("auto-bounce", cf.ball(), [-3.0, 0.01, -4.0]);
    let mut h = [[0.02; LOOKAHEADS]; METHODS];
    let mut v = [[0.02; LOOKAHEADS]; METHODS];
    for k in 0..LOOKAHEADS {
        h[horizontal(k)][k] = 0.01;
        v[vertical(k)][k] = 0.01;
    }
    model.auto.prior_horizontal_m = h;
    model.auto.prior_vertical_m = v;
    model.auto.sharpness = 1000.0;
    model.auto.ewma_weight = 0.0;
    model
}

#[test]
fn auto_continues_from_the_physics_fits_contact_and_keeps_its_own_landing() {
    let aero = TABLE_TENNIS.aero();
    let (pts, _) = simulated_flight(&aero, [0.0, -1.2, 0.4], [0.3, 4.0, 1.0], 125.0);
    let pts = &pts[..20];
    // Auto composes: x, y from the parabola, z from seed_fit at every look-ahead but the last two,
    // where physics has both (so it runs every update and the composed landing is not its own).
    let late = |k: usize| k + 2 >= LOOKAHEADS;
    let model = auto_model(
        |k| if late(k) { 2 } else { 3 },
        |k| if late(k) { 2 } else { 1 },
    );
    for surface in [Some(PLANE), None] {
        check(&model, pts, surface);
    }
}

/// Auto's continuation on `surface` is the physics method's; its landing is its own.
fn check(model: &SeedModel, pts: &[balltraj_predictor::Point], surface: Option<TablePlane>) {
    let mut warm = WarmStart::default();
    let (auto, auto_cont) = stream(model, Method::Auto, pts, surface, &mut warm);
    let (physics, physics_cont) = stream(
        model,
        Method::Physics,
        pts,
        surface,
        &mut WarmStart::default(),
    );
    let (a, p) = (
        auto_cont.contact.expect("auto bounces"),
        physics_cont.contact.expect("physics bounces"),
    );
    // The same contact and flight after it as the physics method's.
    assert!(
        (a.point.t - p.point.t).abs() < 1e-12
            && (a.point.x - p.point.x).abs() < 1e-12
            && (a.point.y - p.point.y).abs() < 1e-12
            && (a.point.z - p.point.z).abs() < 1e-12,
        "{surface:?}: {:?} vs {:?}",
        a.point,
        p.point
    );
    assert!((a.vel_in - p.vel_in).norm() < 1e-12 && (a.vel_out - p.vel_out).norm() < 1e-12);
    assert_eq!(auto_cont.samples.len(), physics_cont.samples.len());
    for (x, y) in auto_cont.samples.iter().zip(&physics_cont.samples) {
        assert!(
            (x.t - y.t).abs() < 1e-12 && (x.x - y.x).abs() < 1e-12 && (x.z - y.z).abs() < 1e-12
        );
    }
    assert_eq!(
        auto_cont.second_landing.map(|l| l.point),
        physics_cont.second_landing.map(|l| l.point)
    );
    // Auto's first landing is its composed one, not the physics method's: the test can fail.
    let (la, lp) = (
        auto.landing.expect("auto lands"),
        physics.landing.expect("physics lands"),
    );
    let apart = (la.point.x - lp.point.x)
        .hypot(la.point.y - lp.point.y)
        .hypot(la.point.t - lp.point.t);
    assert!(
        apart > 1e-4,
        "{surface:?}: auto's landing {la:?} is physics' {lp:?}"
    );
    // A new trajectory forgets the physics component.
    assert!(warm.auto_physics().is_some());
    warm.reset();
    assert!(warm.auto_physics().is_none());
}

/// Frames that curve upward harder than any spin can (about +2 g net, as in a tracker's first
/// frames of a launch): the physics component's fitted flight never comes down to the surface, so
/// its state is no contact state. Auto then bounces from the contact of its other component nearest
/// its landing, with that component's velocity (moving into the surface) and the prior spin, rather
/// than from the rising fitted state (which gave a contact moving away from the surface and no
/// flight after it).
#[test]
fn auto_bounces_from_another_component_when_the_physics_flight_never_comes_down() {
    let pts: Vec<balltraj_predictor::Point> = (0..20)
        .map(|i| {
            let t = f64::from(i) / 125.0;
            let z = 0.48 + 0.5 * 12.0 * (t - 0.05) * (t - 0.05);
            balltraj_predictor::Point::new(t, -0.3 + 1.1 * t, 1.38 - 4.3 * t, z)
        })
        .collect();
    // Physics has the horizontal and the vertical everywhere but at 400 ms, where seed has the
    // vertical: physics runs every update, seed too.
    let mut model = auto_model(|_| 2, |k| if k + 1 < LOOKAHEADS { 2 } else { 0 });
    model.physics.magnus_prior_std = 0.2;
    model.physics.drag_prior_std = 0.02;
    for surface in [Some(PLANE), None] {
        let mut warm = WarmStart::default();
        let (auto, cont) = stream(&model, Method::Auto, &pts, surface, &mut warm);
        let plane = surface.unwrap_or(TablePlane::level(PredictOptions::default().landing_z));
        assert!(auto.landing.is_some(), "{surface:?}: auto lands");
        // The scenario: physics ran and its flight never reaches the surface; seed's does.
        let physics = warm.auto_physics().expect("physics ran");
        assert!(
            landing_on_plane(&physics.samples, &plane).is_none(),
            "{surface:?}: the physics flight comes down"
        );
        let seed = warm
            .auto_component(Method::SeedMlp)
            .and_then(|p| landing_on_plane(&p.samples, &plane))
            .expect("seed lands");
        let c = cont.contact.expect("auto bounces");
        assert_eq!(c.source, ContactSource::Samples, "{surface:?}");
        assert!(
            (c.point.t - seed.t).abs() < 1e-12
                && (Vector3::new(c.point.x, c.point.y, c.point.z) - seed.pos).norm() < 1e-12
                && (c.vel_in - seed.vel).norm() < 1e-12,
            "{surface:?}: {c:?} is not seed's contact {seed:?}"
        );
        assert!(plane.normal().dot(&c.vel_in) < 0.0, "{surface:?}: {c:?}");
        assert!(
            cont.samples.len() > 10 && cont.samples[0] == c.point,
            "{surface:?}: {} samples after the bounce",
            cont.samples.len()
        );
    }
}

/// The landing's stated spread: physics states one, and auto states the physics fit's around its
/// own landing whether or not physics answers it (here the parabola answers x, y at most
/// look-aheads); the parabola and seed_fit state none. On the tilted table too, where `finish`
/// moves the landing onto the plane and states the spread there.
#[test]
fn physics_and_auto_state_a_landing_spread_and_the_other_methods_none() {
    let aero = TABLE_TENNIS.aero();
    let (pts, _) = simulated_flight(&aero, [0.0, -1.2, 0.4], [0.3, 4.0, 1.0], 125.0);
    let pts = &pts[..20];
    // Auto: x, y from the parabola and z from physics at every look-ahead, so physics runs every
    // update but never answers auto's landing.
    let model = auto_model(|_| 3, |_| 2);
    for surface in [Some(PLANE), None] {
        let spread = |method| {
            let (out, _) = stream(&model, method, pts, surface, &mut WarmStart::default());
            let l = out.landing.expect("a landing");
            (out.method, l.uncertainty)
        };
        let (answered, auto) = spread(Method::Auto);
        assert_eq!(answered, Method::Parabola, "{surface:?}");
        let (_, physics) = spread(Method::Physics);
        for (name, u) in [("auto", auto), ("physics", physics)] {
            let u = u.unwrap_or_else(|| panic!("{name} states no spread on {surface:?}"));
            let [xx, xy, yy] = u.cov_xy;
            assert!(xx > 0.0 && yy > 0.0 && xx * yy > xy * xy, "{name}: {u:?}");
            assert!(u.time_std > 0.0 && u.time_std.is_finite(), "{name}: {u:?}");
        }
        for method in [Method::Parabola, Method::SeedFit] {
            assert_eq!(spread(method).1, None, "{method:?} on {surface:?}");
        }
    }
}
