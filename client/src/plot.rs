//! SVG pictures of a replay (plotters): the error against remaining time, and for a few recordings
//! the observed points with the predicted trajectories drawn at several moments, side and top views.
use std::path::{Path, PathBuf};

use balltraj_predictor::Point;
use plotters::prelude::*;

use crate::accuracy::{AccuracyRow, query_index};
use crate::replay::ReplayedRecording;

/// Why a plot could not be written.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {reason}")]
pub struct PlotError {
    pub path: String,
    pub reason: String,
}

fn err(path: &Path, e: impl std::fmt::Display) -> PlotError {
    PlotError {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// Writes `error_vs_remaining.svg` and up to `flights` `flight_<name>.svg` into `dir`; returns the paths.
pub fn write_plots(
    dir: &Path,
    rows: &[AccuracyRow],
    replayed: &[ReplayedRecording],
    flights: usize,
    title: &str,
) -> Result<Vec<PathBuf>, PlotError> {
    std::fs::create_dir_all(dir).map_err(|e| err(dir, e))?;
    let mut written = vec![error_plot(dir, rows, title)?];
    let remaining: Vec<u32> = rows.iter().map(|r| r.remaining_ms).collect();
    for r in replayed
        .iter()
        .filter(|r| r.truth.is_some() && !r.predictions.is_empty())
        .take(flights)
    {
        written.push(flight_plot(dir, r, &remaining)?);
    }
    Ok(written)
}

/// A named curve of the error plot: its label, which value of a row it draws, its colour.
type Series = (&'static str, fn(&AccuracyRow) -> Option<f64>, RGBColor);

fn error_plot(dir: &Path, rows: &[AccuracyRow], title: &str) -> Result<PathBuf, PlotError> {
    let path = dir.join("error_vs_remaining.svg");
    let series: [Series; 4] = [
        ("horizontal median", |r| r.horizontal_median_m, BLUE),
        ("horizontal p90", |r| r.horizontal_p90_m, CYAN),
        ("3D median", |r| r.error3d_median_m, RED),
        ("3D p90", |r| r.error3d_p90_m, MAGENTA),
    ];
    let xmax = rows.iter().map(|r| r.remaining_ms).max().unwrap_or(400);
    let xmax = f64::from(xmax) * 1.125;
    let ymax = rows
        .iter()
        .flat_map(|r| series.iter().filter_map(move |(_, f, _)| f(r)))
        .fold(0.0f64, f64::max)
        .max(0.01)
        * 1.1;
    {
        let root = SVGBackend::new(&path, (800, 500)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&path, e))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!("{title}: landing error vs remaining time"),
                ("sans-serif", 20),
            )
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(xmax..0.0, 0.0..ymax)
            .map_err(|e| err(&path, e))?;
        chart
            .configure_mesh()
            .x_desc("remaining time before the last point p_l (ms)")
            .y_desc("error (m)")
            .draw()
            .map_err(|e| err(&path, e))?;
        for (name, f, color) in series {
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .filter_map(|r| f(r).map(|v| (f64::from(r.remaining_ms), v)))
                .collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(|e| err(&path, e))?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            chart
                .draw_series(pts.into_iter().map(|p| Circle::new(p, 4, color.filled())))
                .map_err(|e| err(&path, e))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&path, e))?;
        root.present().map_err(|e| err(&path, e))?;
    }
    Ok(path)
}

fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if lo > hi {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(0.05);
    (lo - pad, hi + pad)
}

const MOMENT_COLORS: [RGBColor; 5] = [
    RGBColor(230, 97, 1),
    RGBColor(200, 150, 0),
    RGBColor(0, 150, 80),
    RGBColor(0, 90, 200),
    RGBColor(120, 40, 160),
];

/// The closed outline of the 90 % ellipse of a horizontal covariance `[xx, xy, yy]` around `c`
/// (squared Mahalanobis distance 4.605), 48 points and the first again; `None` if the covariance is not positive
/// definite.
fn ellipse_90(c: &Point, cov: &[f64; 3]) -> Option<Vec<(f64, f64)>> {
    let [a, b, d] = *cov;
    let l00 = a.sqrt();
    let l10 = b / l00;
    let l11 = (d - l10 * l10).sqrt();
    if !(l00 > 0.0 && l11 > 0.0 && l10.is_finite()) {
        return None;
    }
    let r = (-2.0 * 0.1f64.ln()).sqrt();
    let mut ring: Vec<(f64, f64)> = (0..48)
        .map(|i| {
            let th = std::f64::consts::TAU * f64::from(i) / 48.0;
            let (u, v) = (r * th.cos(), r * th.sin());
            (c.x + l00 * u, c.y + l10 * u + l11 * v)
        })
        .collect();
    ring.push(ring[0]);
    Some(ring)
}

fn flight_plot(
    dir: &Path,
    r: &ReplayedRecording,
    remaining_ms: &[u32],
) -> Result<PathBuf, PlotError> {
    let stem = r
        .recording
        .name
        .trim_end_matches(".csv")
        .replace(|c: char| !c.is_ascii_alphanumeric() && c != '_', "_");
    let path = dir.join(format!("flight_{stem}.svg"));
    let pts = &r.recording.points;
    let Some(truth) = r.truth else {
        return Ok(path);
    };
    // The moments drawn: the predictions scored at each remaining time.
    let moments: Vec<(u32, &[Point], Option<balltraj_predictor::Landing>)> = remaining_ms
        .iter()
        .filter_map(|&ms| {
            let i = query_index(pts, &truth, f64::from(ms) * 1e-3)?;
            let p = r.predictions.get(&i)?;
            Some((ms, p.samples.as_slice(), p.landing))
        })
        .collect();
    // Side view: horizontal distance from the first point along the flight's horizontal direction.
    let first = pts[0];
    let (dx, dy) = (truth.p_l.x - first.x, truth.p_l.y - first.y);
    let norm = dx.hypot(dy).max(1e-9);
    let along = |p: &Point| ((p.x - first.x) * dx + (p.y - first.y) * dy) / norm;
    let all = || pts.iter().chain(moments.iter().flat_map(|m| m.1.iter()));
    let (s_lo, s_hi) = bounds(all().map(along));
    let (z_lo, z_hi) = bounds(all().map(|p| p.z));
    let (x_lo, x_hi) = bounds(all().map(|p| p.x));
    let (y_lo, y_hi) = bounds(all().map(|p| p.y));
    {
        let root = SVGBackend::new(&path, (1200, 500)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&path, e))?;
        let (left, right) = root.split_horizontally(600);
        let mut side = ChartBuilder::on(&left)
            .caption(
                format!("{}: side view", r.recording.name),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(s_lo..s_hi, z_lo..z_hi)
            .map_err(|e| err(&path, e))?;
        side.configure_mesh()
            .x_desc("along the flight (m)")
            .y_desc("z (m)")
            .draw()
            .map_err(|e| err(&path, e))?;
        let mut top = ChartBuilder::on(&right)
            .caption("top view", ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(x_lo..x_hi, y_lo..y_hi)
            .map_err(|e| err(&path, e))?;
        top.configure_mesh()
            .x_desc("x (m)")
            .y_desc("y (m)")
            .draw()
            .map_err(|e| err(&path, e))?;
        side.draw_series(
            pts.iter()
                .map(|p| Circle::new((along(p), p.z), 2, BLACK.filled())),
        )
        .map_err(|e| err(&path, e))?
        .label("observed")
        .legend(|(x, y)| Circle::new((x + 10, y), 3, BLACK.filled()));
        top.draw_series(
            pts.iter()
                .map(|p| Circle::new((p.x, p.y), 2, BLACK.filled())),
        )
        .map_err(|e| err(&path, e))?;
        for (k, (ms, samples, landing)) in moments.iter().enumerate() {
            let color = MOMENT_COLORS[k % MOMENT_COLORS.len()];
            side.draw_series(LineSeries::new(
                samples.iter().map(|p| (along(p), p.z)),
                color.stroke_width(2),
            ))
            .map_err(|e| err(&path, e))?
            .label(format!("predicted at {ms} ms before p_l"))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
            top.draw_series(LineSeries::new(
                samples.iter().map(|p| (p.x, p.y)),
                color.stroke_width(2),
            ))
            .map_err(|e| err(&path, e))?;
            if let Some(l) = landing {
                top.draw_series(std::iter::once(Cross::new(
                    (l.point.x, l.point.y),
                    6,
                    color.stroke_width(2),
                )))
                .map_err(|e| err(&path, e))?;
                // The stated 90 % ellipse of the landing, where the method states one.
                if let Some(ring) = l.uncertainty.and_then(|u| ellipse_90(&l.point, &u.cov_xy)) {
                    top.draw_series(std::iter::once(PathElement::new(
                        ring,
                        color.stroke_width(1),
                    )))
                    .map_err(|e| err(&path, e))?;
                }
            }
        }
        let pl = truth.p_l;
        side.draw_series(std::iter::once(TriangleMarker::new(
            (along(&pl), pl.z),
            8,
            RED.filled(),
        )))
        .map_err(|e| err(&path, e))?
        .label("p_l (truth)")
        .legend(|(x, y)| TriangleMarker::new((x + 10, y), 5, RED.filled()));
        top.draw_series(std::iter::once(TriangleMarker::new(
            (pl.x, pl.y),
            8,
            RED.filled(),
        )))
        .map_err(|e| err(&path, e))?;
        side.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 11))
            .draw()
            .map_err(|e| err(&path, e))?;
        root.present().map_err(|e| err(&path, e))?;
    }
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every point of the drawn ring lies on the stated 90 % contour of its covariance, and a
    /// covariance that is not positive definite draws nothing.
    #[test]
    fn the_landing_ellipse_is_the_stated_90_percent_contour() {
        let c = Point::new(0.0, 1.0, -2.0, 0.76);
        let cov = [4e-4, -1e-4, 1e-4];
        let u = balltraj_predictor::LandingUncertainty {
            cov_xy: cov,
            time_std: 0.0,
        };
        let ring = ellipse_90(&c, &cov).expect("a ring");
        assert_eq!(ring.len(), 49);
        assert_eq!(ring.first(), ring.last());
        for (x, y) in ring {
            let d2 = u.mahalanobis2(x - c.x, y - c.y).expect("regular");
            assert!((d2 - 4.605_170_185_988_091).abs() < 1e-9, "{d2}");
        }
        assert_eq!(ellipse_90(&c, &[1e-4, 1e-4, 1e-4]), None);
        assert_eq!(ellipse_90(&c, &[0.0, 0.0, 1e-4]), None);
    }
}
