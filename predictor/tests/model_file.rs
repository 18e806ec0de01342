//! The model file format: round trip and validation errors that name their field.
use balltraj_predictor::PredictOptions;
use balltraj_predictor::model::{
    BallConstants, Mlp, ModelError, Normalisation, SeedModel, Validation,
};

fn model() -> SeedModel {
    let mut m = SeedModel::for_tests(
        "table_tennis",
        BallConstants {
            c_y2: -1.87,
            c_z3: -12.0,
        },
        Normalisation {
            mean: vec![1.0, 2.0, 3.0],
            std: vec![0.5, 0.25, 2.0],
        },
        Mlp::constant_output(&[8, 5], [0.1, -0.2, 0.3]),
    );
    m.validation = Validation {
        flights: Some(20),
        target_rmse: Some([0.01, 0.002, 0.03]),
        median_error_100ms_m: Some(0.02),
        ..Validation::default()
    };
    m
}

/// The seed network's MLP of a test model (which has one).
fn mlp(m: &SeedModel) -> &Mlp {
    &m.net
        .as_ref()
        .expect("the test model has the seed network")
        .mlp
}

fn mlp_mut(m: &mut SeedModel) -> &mut Mlp {
    &mut m
        .net
        .as_mut()
        .expect("the test model has the seed network")
        .mlp
}

fn invalid_field(e: ModelError) -> String {
    match e {
        ModelError::Invalid { field, .. } => field,
        other => panic!("expected an Invalid error, got {other:?}"),
    }
}

#[test]
fn model_round_trips_through_its_files() {
    let m = model();
    let (toml, weights) = m.to_parts().unwrap();
    let back = SeedModel::from_parts(&toml, &weights).unwrap();
    assert_eq!(back, m);
    assert_eq!(mlp(&back).widths(), vec![12, 8, 5, 3]);
    assert!(toml.contains("[validation]"), "{toml}");
}

#[test]
fn validation_errors_name_their_field() {
    let (toml, weights) = model().to_parts().unwrap();
    let cases = [
        ("c_y2 = -1.87", "c_y2 = nan", "constants.c_y2"),
        ("drag_k = 0.1", "drag_k = -1.0", "constants.drag_k"),
        (
            "default_landing_z = 0.0",
            "default_landing_z = inf",
            "default_landing_z",
        ),
        (
            "std = [0.5, 0.25, 2.0]",
            "std = [0.5, 0.0, 2.0]",
            "targets.std[1]",
        ),
        (
            "mean = [1.0, 2.0, 3.0]",
            "mean = [1.0, 2.0]",
            "targets.mean",
        ),
        (
            "layers = [12, 8, 5, 3]",
            "layers = [12, 8, 5, 4]",
            "mlp.layers",
        ),
        (
            "layers = [12, 8, 5, 3]",
            "layers = [12, 9, 5, 3]",
            "layers.0.weight",
        ),
        (
            "activation = \"relu\"",
            "activation = \"tanh\"",
            "mlp.activation",
        ),
        ("format = 1", "format = 2", "format"),
    ];
    for (from, to, field) in cases {
        assert!(toml.contains(from), "{from} not in\n{toml}");
        let bad = toml.replacen(from, to, 1);
        let e = SeedModel::from_parts(&bad, &weights).unwrap_err();
        assert_eq!(invalid_field(e), field, "{to}");
    }
    // A missing key is a TOML error; a corrupt weights file a weights error.
    assert!(matches!(
        SeedModel::from_parts(&toml.replacen("c_z3 = -12.0\n", "", 1), &weights),
        Err(ModelError::Toml(_))
    ));
    assert!(matches!(
        SeedModel::from_parts(&toml, &weights[..20]),
        Err(ModelError::Weights(_))
    ));
}

#[test]
fn non_finite_weights_and_wrong_tensors_are_named() {
    let mut m = model();
    mlp_mut(&mut m).weights[1][(2, 3)] = f64::NAN;
    assert_eq!(invalid_field(m.validate().unwrap_err()), "layers.1.weight");
    let mut m = model();
    mlp_mut(&mut m).biases[2] = nalgebra::DVector::zeros(4);
    assert_eq!(invalid_field(m.validate().unwrap_err()), "layers.2.bias");
    // f32 tensors load too.
    let m = model();
    let (toml, _) = m.to_parts().unwrap();
    let bufs: Vec<(String, Vec<usize>, Vec<u8>)> = mlp(&m)
        .weights
        .iter()
        .zip(&mlp(&m).biases)
        .enumerate()
        .flat_map(|(i, (w, b))| {
            let wv: Vec<u8> = (0..w.nrows())
                .flat_map(|r| (0..w.ncols()).map(move |c| (r, c)))
                .flat_map(|(r, c)| (w[(r, c)] as f32).to_le_bytes())
                .collect();
            let bv: Vec<u8> = b.iter().flat_map(|v| (*v as f32).to_le_bytes()).collect();
            [
                (format!("layers.{i}.weight"), vec![w.nrows(), w.ncols()], wv),
                (format!("layers.{i}.bias"), vec![b.len()], bv),
            ]
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bufs
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), d)
                    .unwrap(),
            )
        })
        .collect();
    let bytes = safetensors::serialize(views, None).unwrap();
    let back = SeedModel::from_parts(&toml, &bytes).unwrap();
    assert!((mlp(&back).weights[0][(1, 2)] - mlp(&m).weights[0][(1, 2)]).abs() < 1e-6);
}

#[test]
fn the_auto_table_round_trips_and_its_errors_name_their_field() {
    let mut m = model();
    assert!(
        !m.to_parts().unwrap().0.contains("[auto]"),
        "defaults are not written"
    );
    m.auto.prior_horizontal_m[2][4] = 0.2375;
    m.auto.prior_vertical_m[3][0] = 0.1125;
    m.auto.ewma_weight = 0.5;
    m.auto.transition_s = 0.03;
    m.auto.physics_margin = 0.75;
    m.auto.sharpness = 3.0;
    let (toml, weights) = m.to_parts().unwrap();
    assert!(toml.contains("[auto]"), "{toml}");
    let back = SeedModel::from_parts(&toml, &weights).unwrap();
    assert_eq!(back.auto, m.auto);
    for (from, to, field) in [
        ("ewma_weight = 0.5", "ewma_weight = 1.5", "auto.ewma_weight"),
        ("sharpness = 3.0", "sharpness = -1.0", "auto.sharpness"),
        (
            "physics_margin = 0.75",
            "physics_margin = 1.5",
            "auto.physics_margin",
        ),
        (
            "transition_s = 0.03",
            "transition_s = nan",
            "auto.transition_s",
        ),
        ("0.2375", "-0.2375", "auto.prior_horizontal_m[2][4]"),
        ("0.1125", "0.0", "auto.prior_vertical_m[3][0]"),
    ] {
        assert!(toml.contains(from), "{from} in {toml}");
        let bad = toml.replacen(from, to, 1);
        let e = SeedModel::from_parts(&bad, &weights).unwrap_err();
        assert_eq!(invalid_field(e), field, "{to}");
    }
}

#[test]
fn fixed_auto_weights_round_trip_come_in_pairs_and_each_look_ahead_sums_to_one() {
    let mut m = model();
    // Horizontal: physics alone, but 0.25 seed / 0.75 parabola at 400 ms; vertical: seed_free.
    let mut h = [[0.0; 5]; 4];
    let mut v = [[0.0; 5]; 4];
    for k in 0..5 {
        h[2][k] = 1.0;
        v[1][k] = 1.0;
    }
    h[2][4] = 0.0;
    h[0][4] = 0.25;
    h[3][4] = 0.75;
    m.auto.fixed_weights = Some([h, v]);
    let (toml, weights) = m.to_parts().unwrap();
    assert!(toml.contains("weights_horizontal"), "{toml}");
    let back = SeedModel::from_parts(&toml, &weights).unwrap();
    assert_eq!(back.auto, m.auto);
    // Only one of the two tables: refused, naming it.
    let lines: Vec<&str> = toml.lines().collect();
    let without_vertical: String = lines
        .iter()
        .filter(|l| !l.starts_with("weights_vertical"))
        .map(|l| format!("{l}\n"))
        .collect();
    let e = SeedModel::from_parts(&without_vertical, &weights).unwrap_err();
    assert_eq!(invalid_field(e), "auto.weights_horizontal");
    // A look-ahead whose weights do not sum to 1, or a negative weight: refused, naming the cell.
    let line = lines
        .iter()
        .find(|l| l.starts_with("weights_horizontal"))
        .unwrap();
    let bad = toml.replacen(line, &line.replacen("0.75", "0.5", 1), 1);
    let e = SeedModel::from_parts(&bad, &weights).unwrap_err();
    assert_eq!(invalid_field(e), "auto.weights_horizontal[..][4]");
    let bad = toml.replacen(line, &line.replacen("0.25", "-0.25", 1), 1);
    let e = SeedModel::from_parts(&bad, &weights).unwrap_err();
    assert_eq!(invalid_field(e), "auto.weights_horizontal[0][4]");
}

#[test]
fn level_surface_round_trips_and_sets_the_frames_gravity() {
    use balltraj_predictor::model::{BounceParams, SurfacePlane};
    let mut m = model();
    assert_eq!(m.frame_gravity(), PredictOptions::default().gravity);
    let mut b = BounceParams::from_spec(&balltraj_predictor::physics::balls::TABLE_TENNIS);
    b.surface = Some(SurfacePlane {
        z0: 0.04,
        slope_x: -0.041,
        slope_y: -0.017,
    });
    m.bounce = Some(b);
    // Not declared level: gravity stays along -z, and the file says nothing about it.
    assert_eq!(m.frame_gravity(), PredictOptions::default().gravity);
    assert!(!m.to_parts().unwrap().0.contains("level_surface"));
    b.level_surface = true;
    m.bounce = Some(b);
    let g = m.frame_gravity();
    assert!(g[0] < -0.3 && g[1] < -0.1 && g[2] < -9.7, "{g:?}");
    let (toml, weights) = m.to_parts().unwrap();
    assert!(toml.contains("level_surface = true"), "{toml}");
    let back = SeedModel::from_parts(&toml, &weights).unwrap();
    assert_eq!(back, m);
    assert_eq!(back.frame_gravity(), g);
}

/// `[surfaces.<name>]`: named kinds of surface round-trip; they need a bounce model, a name of
/// a-z, 0-9, _ and -, and restitution and friction in range, each error naming the field.
#[test]
fn surface_kinds_round_trip_need_a_bounce_and_their_errors_name_their_field() {
    use balltraj_predictor::model::BounceParams;
    use balltraj_predictor::physics::bounce::Surface;
    let mut m = model();
    m.bounce = Some(BounceParams::from_spec(
        &balltraj_predictor::physics::balls::TENNIS,
    ));
    m.surfaces.insert(
        "clay".to_owned(),
        Surface {
            restitution: 0.78,
            friction: 0.65,
        },
    );
    let (toml, weights) = m.to_parts().unwrap();
    assert!(toml.contains("[surfaces.clay]"), "{toml}");
    let back = SeedModel::from_parts(&toml, &weights).unwrap();
    assert_eq!(back, m);
    assert!(!model().to_parts().unwrap().0.contains("surfaces"));
    let refuse = |from: &str, to: &str| {
        invalid_field(SeedModel::from_parts(&toml.replace(from, to), &weights).unwrap_err())
    };
    assert_eq!(
        refuse("friction = 0.65", "friction = -1.0"),
        "surfaces.clay.friction"
    );
    assert_eq!(
        refuse("restitution = 0.78", "restitution = nan"),
        "surfaces.clay.restitution"
    );
    assert_eq!(
        refuse("[surfaces.clay]", "[surfaces.Clay]"),
        "surfaces.Clay"
    );
    let mut no_bounce = m.clone();
    no_bounce.bounce = None;
    assert_eq!(
        invalid_field(no_bounce.to_parts().unwrap_err()),
        "surfaces.clay"
    );
    // An unknown key in a kind is refused too.
    assert!(
        SeedModel::from_parts(
            &toml.replace("friction = 0.65", "friction = 0.65\nspin = 1"),
            &weights
        )
        .is_err()
    );
}

#[test]
fn the_rebound_correction_round_trips_needs_a_bounce_and_its_errors_name_their_field() {
    use balltraj_predictor::model::BounceParams;
    use balltraj_predictor::rebound_correction::{FEATURE_NAMES, FEATURES, ReboundCorrection};
    let correction = ReboundCorrection {
        crossing_z: 0.25,
        features: FEATURE_NAMES.iter().map(|s| s.to_string()).collect(),
        mean: [0.1; FEATURES],
        scale: [2.0; FEATURES],
        intercept: [0.01, -0.2],
        length: 0.5,
        linear: 1.0,
        max_norm: 1.5,
        rows: vec![[0.3; FEATURES], [-0.7; FEATURES]],
        alpha: vec![[0.25, -0.5], [1e-3, 2.0]],
        observed_from_s: None,
        observed_below_s: None,
        points_from: None,
        points_below: None,
        residual_std: None,
        fit_scale: None,
        time_intercept: None,
        time_length: None,
        time_linear: None,
        time_max_s: None,
        time_alpha: None,
        time_spread_scale: None,
    };
    let mut m = model();
    m.rebound_correction = vec![correction.clone()];
    let e = m.to_parts().unwrap_err();
    assert_eq!(invalid_field(e), "rebound_correction");
    m.bounce = Some(BounceParams::from_spec(
        &balltraj_predictor::physics::balls::TABLE_TENNIS,
    ));
    let (toml, weights) = m.to_parts().unwrap();
    assert!(toml.contains("[rebound_correction]"), "{toml}");
    let back = SeedModel::from_parts(&toml, &weights).unwrap();
    assert_eq!(back, m);
    // A file of another feature set, or with a row too few coefficients, is refused by name.
    let bad = toml.replacen("\"drag_k\"", "\"spin\"", 1);
    let e = SeedModel::from_parts(&bad, &weights).unwrap_err();
    assert_eq!(invalid_field(e), "rebound_correction.features");
    let mut short = m.clone();
    short.rebound_correction[0].alpha.pop();
    assert_eq!(
        invalid_field(short.to_parts().unwrap_err()),
        "rebound_correction.alpha"
    );
    // Several corrections, one per range of observed durations, are an array of tables and round-trip.
    let mut staged = m.clone();
    staged.rebound_correction[0].observed_from_s = Some(0.3);
    let mut late = correction.clone();
    late.observed_below_s = Some(0.3);
    late.intercept = [0.0, 0.1];
    staged.rebound_correction.push(late);
    let (text, weights) = staged.to_parts().unwrap();
    assert_eq!(text.matches("[[rebound_correction]]").count(), 2, "{text}");
    assert_eq!(SeedModel::from_parts(&text, &weights).unwrap(), staged);
    // Overlapping ranges are refused, naming the correction.
    let overlapping = text.replacen("observed_below_s = 0.3", "observed_below_s = 0.4", 1);
    assert_eq!(
        invalid_field(SeedModel::from_parts(&overlapping, &weights).unwrap_err()),
        "rebound_correction[1].observed_from_s"
    );
    // Stages by points round-trip as integers; a negative count or an empty range is refused.
    let mut by_points = m.clone();
    by_points.rebound_correction[0].points_below = Some(25);
    let mut later = correction.clone();
    later.points_from = Some(25);
    by_points.rebound_correction.push(later);
    let (text, weights) = by_points.to_parts().unwrap();
    assert!(
        text.contains("points_below = 25\n") && text.contains("points_from = 25\n"),
        "{text}"
    );
    assert_eq!(SeedModel::from_parts(&text, &weights).unwrap(), by_points);
    let negative = text.replacen("points_from = 25", "points_from = -1", 1);
    let e = SeedModel::from_parts(&negative, &weights).unwrap_err();
    assert!(e.to_string().contains("points_from"), "{e}");
    let overlapping = text.replacen("points_from = 25", "points_from = 20", 1);
    assert_eq!(
        invalid_field(SeedModel::from_parts(&overlapping, &weights).unwrap_err()),
        "rebound_correction[1].points_from"
    );
    let empty = text.replacen("points_from = 25", "points_from = 25\npoints_below = 25", 1);
    assert_eq!(
        invalid_field(SeedModel::from_parts(&empty, &weights).unwrap_err()),
        "rebound_correction[1].points_below"
    );
    // The stated spread's learned keys round-trip; bad ones are refused by name.
    let mut spread = m.clone();
    spread.rebound_correction[0].fit_scale = Some(0.5);
    spread.rebound_correction[0].residual_std = Some([0.1, 0.25, 0.2]);
    spread.bounce.as_mut().unwrap().rebound_velocity_std = [0.3, 0.4, 0.5];
    spread.bounce.as_mut().unwrap().rebound_fit_scale = 0.44;
    let (text, weights) = spread.to_parts().unwrap();
    assert!(
        text.contains("fit_scale = 0.5")
            && text.contains("rebound_velocity_std")
            && text.contains("rebound_fit_scale = 0.44"),
        "{text}"
    );
    assert_eq!(SeedModel::from_parts(&text, &weights).unwrap(), spread);
    let mut bad = spread.clone();
    bad.rebound_correction[0].residual_std = Some([0.1, -0.25, 0.2]);
    assert_eq!(
        invalid_field(bad.to_parts().unwrap_err()),
        "rebound_correction.residual_std"
    );
    let mut bad = spread.clone();
    bad.rebound_correction[0].fit_scale = Some(f64::NAN);
    assert_eq!(
        invalid_field(bad.to_parts().unwrap_err()),
        "rebound_correction.fit_scale"
    );
    let mut bad = spread.clone();
    bad.bounce.as_mut().unwrap().rebound_velocity_std = [0.0, f64::INFINITY, 0.0];
    assert_eq!(
        invalid_field(bad.to_parts().unwrap_err()),
        "bounce.rebound_velocity_std"
    );
    for v in [-0.1, f64::NAN, 101.0] {
        let mut bad = spread.clone();
        bad.bounce.as_mut().unwrap().rebound_fit_scale = v;
        assert_eq!(
            invalid_field(bad.to_parts().unwrap_err()),
            "bounce.rebound_fit_scale"
        );
    }
    // The time spread's factors (twenty-fifth stop): round-trip, refused by name outside (0, 100].
    let mut timed = spread.clone();
    timed.rebound_correction[0].time_spread_scale = Some(0.9);
    timed.bounce.as_mut().unwrap().rebound_time_spread_scale = 1.05;
    let (text, weights) = timed.to_parts().unwrap();
    assert!(
        text.contains("time_spread_scale = 0.9")
            && text.contains("rebound_time_spread_scale = 1.05"),
        "{text}"
    );
    assert_eq!(SeedModel::from_parts(&text, &weights).unwrap(), timed);
    for v in [0.0, -1.0, f64::NAN, 101.0] {
        let mut bad = timed.clone();
        bad.bounce.as_mut().unwrap().rebound_time_spread_scale = v;
        assert_eq!(
            invalid_field(bad.to_parts().unwrap_err()),
            "bounce.rebound_time_spread_scale"
        );
        let mut bad = timed.clone();
        bad.rebound_correction[0].time_spread_scale = Some(v);
        assert_eq!(
            invalid_field(bad.to_parts().unwrap_err()),
            "rebound_correction.time_spread_scale"
        );
    }
    // Its default, 1, is not written, and a file without it reads as 1.
    spread.bounce.as_mut().unwrap().rebound_fit_scale = 1.0;
    let (text, weights) = spread.to_parts().unwrap();
    assert!(!text.contains("rebound_fit_scale"), "{text}");
    assert_eq!(
        SeedModel::from_parts(&text, &weights)
            .unwrap()
            .bounce
            .unwrap()
            .rebound_fit_scale,
        1.0
    );
    // Without the table the model is as before.
    m.rebound_correction = Vec::new();
    assert!(!m.to_parts().unwrap().0.contains("rebound_correction"));
}

/// A model of the ball's physics alone leaves out the seed network's three tables and takes no
/// weights; a file with some of the tables, or such a model given weights, is refused by name.
#[test]
fn a_model_without_the_seed_network_round_trips_and_half_a_network_is_named() {
    let mut m = model();
    m.net = None;
    let (toml, weights) = m.to_parts().unwrap();
    assert!(weights.is_empty());
    for table in ["[features]", "[targets]", "[mlp]"] {
        assert!(!toml.contains(table), "{toml}");
    }
    assert_eq!(SeedModel::from_parts(&toml, &[]).unwrap(), m);
    assert!(!m.serves(balltraj_predictor::Method::SeedMlp));
    assert!(m.serves(balltraj_predictor::Method::Physics));
    // Given weights anyway: refused, naming the file.
    match SeedModel::from_parts(&toml, b"stray") {
        Err(ModelError::Invalid { file, field, .. }) => {
            assert_eq!(
                (file, field.as_str()),
                ("weights.safetensors", "weights.safetensors")
            );
        }
        other => panic!("expected the stray weights to be refused, got {other:?}"),
    }
    // Each of the three tables left out alone: refused, naming it.
    let (full, weights) = model().to_parts().unwrap();
    for (table, name) in [
        ("[features]", "features"),
        ("[targets]", "targets"),
        ("[mlp]", "mlp"),
    ] {
        let start = full.find(&format!("\n{table}\n")).unwrap() + 1;
        let end = full[start + table.len()..]
            .find("\n[")
            .map_or(full.len(), |i| start + table.len() + i + 1);
        let cut = format!("{}{}", &full[..start], &full[end..]);
        assert_eq!(
            invalid_field(SeedModel::from_parts(&cut, &weights).unwrap_err()),
            name,
            "{cut}"
        );
    }
    // The network's tables without its weights: refused, naming the file.
    assert!(matches!(
        SeedModel::from_parts(&full, &[]),
        Err(ModelError::Weights(reason)) if reason.contains("needs the network")
    ));
}
