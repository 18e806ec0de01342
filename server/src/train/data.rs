//! Training data: reads data set folders (`dataset.toml`, `recordings/*.csv` with header `t,x,y,z`,
//! optional `surface.csv` with per-recording surface heights, optional `shot_index.csv` with
//! cross-validation folds) and cuts every recording at its first bounce.
//!
//! Owns: file reading and parsing for the trainer, the bounce split, hold-out selection. Must not fit or
//! train anything.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use balltraj_client::{accuracy, recording, recording::Units};
use balltraj_predictor::Point;

use super::TrainError;

/// One recording as read from disk.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// Data set name (`dataset.toml` `[dataset] name`, else the folder name).
    pub dataset: String,
    /// File stem, e.g. `shot_0003` or `session4_b12`.
    pub name: String,
    pub points: Vec<Point>,
    /// Height of the ball's centre at contact with the surface it first lands on, world z (metres).
    pub surface_z: f64,
    /// Cross-validation fold from `shot_index.csv`, if the data set has one.
    pub fold: Option<u32>,
}

impl Recording {
    /// The session a recording belongs to: the file stem up to its first `_` (`session4_b12` ->
    /// `session4`); recordings without `_` are their own session.
    pub fn session(&self) -> &str {
        self.name.split('_').next().unwrap_or(&self.name)
    }
}

/// A data set folder's description.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetInfo {
    pub dir: PathBuf,
    pub name: String,
    pub ball_type: Option<String>,
    pub surface_z: f64,
}

fn parse_err(path: &Path, line: usize, reason: impl Into<String>) -> TrainError {
    TrainError::Parse {
        path: path.to_path_buf(),
        line,
        reason: reason.into(),
    }
}

/// Reads `key,value` columns of a CSV with a header into a map keyed by file stem.
fn read_keyed_csv(
    path: &Path,
    key_col: &str,
    value_col: &str,
) -> Result<HashMap<String, String>, TrainError> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::Io {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines
        .next()
        .ok_or_else(|| parse_err(path, 1, "empty file"))?;
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let k = cols
        .iter()
        .position(|c| *c == key_col)
        .ok_or_else(|| parse_err(path, 1, format!("no column {key_col:?}")))?;
    let v = cols
        .iter()
        .position(|c| *c == value_col)
        .ok_or_else(|| parse_err(path, 1, format!("no column {value_col:?}")))?;
    let mut out = HashMap::new();
    for (i, line) in lines {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        let (Some(key), Some(value)) = (f.get(k), f.get(v)) else {
            return Err(parse_err(path, i + 1, format!("has {} fields", f.len())));
        };
        out.insert(
            key.strip_suffix(".csv").unwrap_or(key).to_string(),
            value.to_string(),
        );
    }
    Ok(out)
}

/// Reads one data set folder with the client's reader (`balltraj_client::recording`, the same one
/// replay uses), plus the cross-validation folds of `shot_index.csv` when present. Any file that does
/// not parse fails the load: training on part of a data set without saying so would be worse.
/// Recordings come sorted by file name (a fixed order: training must not depend on the file system).
pub fn load_dataset(dir: &Path) -> Result<(DatasetInfo, Vec<Recording>), TrainError> {
    let ds = recording::load_dataset(dir, Units::default())
        .map_err(|e| TrainError::Data(e.to_string()))?;
    if let Some(e) = ds.failures().next() {
        return Err(TrainError::Data(format!(
            "{e} ({} of {} files failed)",
            ds.files_failed(),
            ds.files.len()
        )));
    }
    let folder_name = dir
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "data".into());
    let info = DatasetInfo {
        dir: dir.to_path_buf(),
        name: ds.meta.name.clone().unwrap_or(folder_name),
        ball_type: ds.meta.ball_type.clone(),
        surface_z: ds.meta.surface_z.unwrap_or(0.0),
    };
    let index_path = dir.join("shot_index.csv");
    let folds = if index_path.exists() {
        read_keyed_csv(&index_path, "shot_id", "cv_fold")?
    } else {
        HashMap::new()
    };
    let mut recordings = Vec::with_capacity(ds.files.len());
    for r in ds.recordings() {
        let name = r.name.strip_suffix(".csv").unwrap_or(&r.name).to_string();
        let fold = match folds.get(&name) {
            // An empty fold: the shot is in no fold (not evaluated by the data set's authors).
            Some(f) if f.is_empty() => None,
            Some(f) => Some(f.parse::<u32>().map_err(|_| {
                parse_err(
                    &index_path,
                    0,
                    format!("cv_fold {f:?} of {name} is not a number"),
                )
            })?),
            None => None,
        };
        recordings.push(Recording {
            dataset: info.name.clone(),
            name,
            points: r.points.clone(),
            surface_z: r.surface_z,
            fold,
        });
    }
    Ok((info, recordings))
}

/// The pre-bounce flight of a recording: the points up to `p_l`, the last point before the first bounce
/// as the accuracy metric defines it (`balltraj_client::accuracy::first_bounce`, so that training and
/// evaluation cut flights identically), or the whole recording if it never bounces (a simulated flight
/// that stops at the landing plane).
pub fn pre_bounce(rec: &Recording, min_points: usize) -> Result<Vec<Point>, TrainError> {
    let end = accuracy::first_bounce(&rec.points, rec.surface_z)
        .map_or(rec.points.len(), |b| b.last_index + 1);
    if end < min_points {
        return Err(TrainError::NoPreBounce {
            recording: format!("{}/{}", rec.dataset, rec.name),
            points: end,
            needed: min_points,
        });
    }
    Ok(rec.points[..end].to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ball dropped from 1 m that bounces at t ~ 0.4515 s, sampled at 100 Hz.
    fn bouncing(surface: f64) -> Vec<Point> {
        let g: f64 = 9.81;
        let tb = (2.0 / g).sqrt() * (1.0_f64 - surface).max(0.0).sqrt();
        (0..80)
            .map(|i| {
                let t = i as f64 * 0.01;
                let z = if t < tb {
                    1.0 - 0.5 * g * t * t
                } else {
                    surface + 3.0 * (t - tb) - 0.5 * g * (t - tb).powi(2)
                };
                Point::new(t, 0.5 * t, 0.0, z)
            })
            .collect()
    }

    #[test]
    fn splits_before_the_first_bounce() {
        let rec = Recording {
            dataset: "d".into(),
            name: "r".into(),
            points: bouncing(0.0),
            surface_z: 0.0,
            fold: None,
        };
        // Contact at t = 0.4515 s: the lowest sample is t = 0.45 (z ~ 0.7 cm); p_l is the one before.
        let flight = pre_bounce(&rec, 10).expect("has a flight");
        assert_eq!(flight.len(), 45);
        assert_eq!(flight.last().map(|p| p.t), Some(0.44));
        // A surface far from the lowest point is not a bounce: the whole recording is the flight.
        let high = Recording {
            surface_z: 1.5,
            ..rec
        };
        assert_eq!(pre_bounce(&high, 10).expect("whole flight").len(), 80);
    }

    #[test]
    fn too_short_flight_is_a_typed_error() {
        let pts = bouncing(0.0);
        let rec = Recording {
            dataset: "d".into(),
            name: "r".into(),
            points: pts[..3].to_vec(),
            surface_z: 0.0,
            fold: None,
        };
        assert_eq!(
            pre_bounce(&rec, 10),
            Err(TrainError::NoPreBounce {
                recording: "d/r".into(),
                points: 3,
                needed: 10
            })
        );
    }

    #[test]
    fn loads_a_dataset_folder_in_name_order() {
        let dir = tempfile::tempdir().expect("tempdir");
        std::fs::create_dir(dir.path().join("recordings")).expect("mkdir");
        std::fs::write(
            dir.path().join("dataset.toml"),
            "[dataset]\nname = \"toy\"\nball_type = \"throw\"\nsurface_z = 0.1\n",
        )
        .expect("write");
        std::fs::write(
            dir.path().join("surface.csv"),
            "recording,surface_z\ns1_b.csv,-0.05\n",
        )
        .expect("write");
        std::fs::write(
            dir.path().join("shot_index.csv"),
            "shot_id,n_frames,used_in_evaluation,cv_fold\ns2_a,2,True,3\n",
        )
        .expect("write");
        std::fs::write(
            dir.path().join("recordings/s2_a.csv"),
            "t,x,y,z\n0,0,0,1\n0.1,1,0,1\n",
        )
        .expect("write");
        std::fs::write(dir.path().join("recordings/s1_b.csv"), "t,x,y,z\n0,0,0,1\n")
            .expect("write");
        let (info, recs) = load_dataset(dir.path()).expect("loads");
        assert_eq!(info.name, "toy");
        assert_eq!(info.ball_type.as_deref(), Some("throw"));
        assert_eq!(
            recs.iter().map(|r| r.name.as_str()).collect::<Vec<_>>(),
            vec!["s1_b", "s2_a"]
        );
        assert_eq!(recs[0].surface_z, -0.05);
        assert_eq!(recs[1].surface_z, 0.1);
        assert_eq!(recs[0].session(), "s1");
        assert_eq!((recs[0].fold, recs[1].fold), (None, Some(3)));
        std::fs::write(dir.path().join("recordings/s3.csv"), "t,x,y,z\n0,0,0,abc\n")
            .expect("write");
        let err = load_dataset(dir.path()).unwrap_err();
        assert!(
            matches!(&err, TrainError::Data(m) if m.contains("s3.csv")),
            "{err}"
        );
    }
}
