//! In-process evaluation with the replay's metric (`balltraj_client::accuracy`, seed Sec. 5.2): for each
//! recording, the prediction made from the points up to `t_l - R` is scored against `p_l`, the last
//! point before the first bounce, with the landing plane at `z_l`. The same predictor code the server
//! runs makes every prediction; only the transport is skipped.
use std::collections::HashMap;

use balltraj_client::accuracy::{self, Accuracy, AccuracyRow, Answer, REMAINING_MS};
use balltraj_predictor::model::SeedModel;
use balltraj_predictor::{Method, Point, PredictOptions, Prediction, WarmStart, predict};

/// The metric of one method over a set of recordings.
#[derive(Debug, Clone, PartialEq)]
pub struct MethodAccuracy {
    pub method: Method,
    pub accuracy: Accuracy,
    pub rows: Vec<AccuracyRow>,
}

impl MethodAccuracy {
    /// (median, p90) of the horizontal landing error at `remaining_ms`, metres.
    pub fn horizontal(&self, remaining_ms: u32) -> Option<(f64, f64)> {
        let r = self.rows.iter().find(|r| r.remaining_ms == remaining_ms)?;
        Some((r.horizontal_median_m?, r.horizontal_p90_m?))
    }
}

/// Scores `method` of `model` on `recordings` (whole recordings with their bounce, and the surface
/// height of each).
pub fn evaluate(
    model: &SeedModel,
    recordings: &[(&[Point], f64)],
    method: Method,
) -> MethodAccuracy {
    let mut acc = Accuracy::default();
    let mut warm = WarmStart::default();
    for &(points, surface_z) in recordings {
        let Some(truth) = accuracy::first_bounce(points, surface_z) else {
            acc.add_unscored();
            continue;
        };
        let opts = PredictOptions {
            method,
            landing_z: truth.p_l.z,
            ..PredictOptions::default()
        };
        // Predict only at the points the metric asks about (one per remaining time).
        let mut answers: HashMap<usize, Option<Prediction>> = HashMap::new();
        for &r_ms in &REMAINING_MS {
            if let Some(i) = accuracy::query_index(points, &truth, f64::from(r_ms) * 1e-3) {
                answers.entry(i).or_insert_with(|| {
                    warm.reset();
                    let mut out = Prediction::default();
                    predict(model, &points[..=i], &opts, &mut warm, &mut out)
                        .ok()
                        .map(|()| out)
                });
            }
        }
        acc.add_flight(points, &truth, |i| match answers.get(&i) {
            Some(Some(p)) => Answer::Prediction(p),
            Some(None) => Answer::Failed,
            None => Answer::Missing,
        });
    }
    let rows = acc.rows();
    MethodAccuracy {
        method,
        accuracy: acc,
        rows,
    }
}

/// A markdown table of several methods: median / p90 horizontal error (mm) at 300, 200, 100, 50 ms.
pub fn markdown_table(results: &[MethodAccuracy]) -> String {
    let shown = [300u32, 200, 100, 50];
    let mut s = String::from("| method | flights |");
    for r in shown {
        s.push_str(&format!(" {r} ms median / p90 (mm) |"));
    }
    s.push_str("\n|---|---|");
    for _ in shown {
        s.push_str("---|");
    }
    s.push('\n');
    for m in results {
        s.push_str(&format!(
            "| {} | {} |",
            m.method.as_str(),
            m.accuracy.flights
        ));
        for r in shown {
            let row = m.rows.iter().find(|x| x.remaining_ms == r);
            match row.and_then(|x| {
                Some((
                    x.horizontal_median_m?,
                    x.horizontal_p90_m?,
                    x.n,
                    x.missing + x.unscorable,
                ))
            }) {
                Some((med, p90, n, missing)) => {
                    let miss = if missing > 0 {
                        format!(" ({missing} unanswered)")
                    } else {
                        String::new()
                    };
                    s.push_str(&format!(
                        " {:.0} / {:.0} (n={n}{miss}) |",
                        med * 1e3,
                        p90 * 1e3
                    ));
                }
                None => s.push_str(" n/a |"),
            }
        }
        s.push('\n');
    }
    s
}
