//! Training data: reads data set folders (`dataset.toml`, `recordings/*.csv` with header `t,x,y,z`,
//! optional `surface.csv` with per-recording surface heights, optional `shot_index.csv` with
//! cross-validation folds) and cuts every recording at its first bounce.
//!
//! Owns: file reading and parsing for the trainer, the bounce split, hold-out selection. Must not fit or
//! train anything.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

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

#[derive(Debug, Default, serde::Deserialize)]
struct DatasetToml {
    #[serde(default)]
    dataset: DatasetSection,
}

#[derive(Debug, Default, serde::Deserialize)]
struct DatasetSection {
    name: Option<String>,
    ball_type: Option<String>,
    surface_z: Option<f64>,
}

fn read(path: &Path) -> Result<String, TrainError> {
    std::fs::read_to_string(path).map_err(|e| TrainError::Io { path: path.to_path_buf(), reason: e.to_string() })
}

fn parse_err(path: &Path, line: usize, reason: impl Into<String>) -> TrainError {
    TrainError::Parse { path: path.to_path_buf(), line, reason: reason.into() }
}

/// Parses a `t,x,y,z` CSV (columns found by header name; other columns ignored). Times must increase.
pub fn parse_points(path: &Path, text: &str) -> Result<Vec<Point>, TrainError> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines.next().ok_or_else(|| parse_err(path, 1, "empty file (expected a header t,x,y,z)"))?;
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let find = |name: &str| {
        cols.iter().position(|c| c.eq_ignore_ascii_case(name)).ok_or_else(|| {
            parse_err(path, 1, format!("header {header:?} has no column {name:?} (expected t,x,y,z)"))
        })
    };
    let idx = [find("t")?, find("x")?, find("y")?, find("z")?];
    let mut points = Vec::new();
    for (i, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let mut v = [0.0; 4];
        for (k, &c) in idx.iter().enumerate() {
            let field = fields.get(c).ok_or_else(|| parse_err(path, i + 1, format!("has {} fields, needs column {}", fields.len(), c + 1)))?;
            v[k] = field
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| parse_err(path, i + 1, format!("{:?} is not a finite number", field)))?;
        }
        let p = Point::new(v[0], v[1], v[2], v[3]);
        if let Some(prev) = points.last().map(|q: &Point| q.t)
            && p.t <= prev
        {
            return Err(parse_err(path, i + 1, format!("time {} does not increase (previous {prev})", p.t)));
        }
        points.push(p);
    }
    Ok(points)
}

/// Reads `name,value` rows of a two-column-or-more CSV into a map keyed by the first column.
fn read_keyed_csv(path: &Path, key_col: &str, value_col: &str) -> Result<HashMap<String, String>, TrainError> {
    let text = read(path)?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines.next().ok_or_else(|| parse_err(path, 1, "empty file"))?;
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let k = cols.iter().position(|c| *c == key_col).ok_or_else(|| parse_err(path, 1, format!("no column {key_col:?}")))?;
    let v = cols.iter().position(|c| *c == value_col).ok_or_else(|| parse_err(path, 1, format!("no column {value_col:?}")))?;
    let mut out = HashMap::new();
    for (i, line) in lines {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        let (Some(key), Some(value)) = (f.get(k), f.get(v)) else {
            return Err(parse_err(path, i + 1, format!("has {} fields", f.len())));
        };
        // Keys are matched by file stem: `session3_b0.csv` and `shot_0000` both name a recording.
        let key = key.strip_suffix(".csv").unwrap_or(key);
        out.insert(key.to_string(), value.to_string());
    }
    Ok(out)
}

/// Reads one data set folder. Recordings are returned sorted by file name (a fixed order, so that
/// training is deterministic whatever order the file system lists them in).
pub fn load_dataset(dir: &Path) -> Result<(DatasetInfo, Vec<Recording>), TrainError> {
    let toml_path = dir.join("dataset.toml");
    let meta: DatasetToml = if toml_path.exists() {
        toml::from_str(&read(&toml_path)?).map_err(|e| parse_err(&toml_path, 0, e.to_string()))?
    } else {
        DatasetToml::default()
    };
    let folder_name = dir.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "data".into());
    let info = DatasetInfo {
        dir: dir.to_path_buf(),
        name: meta.dataset.name.unwrap_or(folder_name),
        ball_type: meta.dataset.ball_type,
        surface_z: meta.dataset.surface_z.unwrap_or(0.0),
    };
    let surface_path = dir.join("surface.csv");
    let surfaces = if surface_path.exists() { read_keyed_csv(&surface_path, "recording", "surface_z")? } else { HashMap::new() };
    let index_path = dir.join("shot_index.csv");
    let folds = if index_path.exists() { read_keyed_csv(&index_path, "shot_id", "cv_fold")? } else { HashMap::new() };

    let rec_dir = if dir.join("recordings").is_dir() { dir.join("recordings") } else { dir.to_path_buf() };
    let entries = std::fs::read_dir(&rec_dir).map_err(|e| TrainError::Io { path: rec_dir.clone(), reason: e.to_string() })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "csv") && p.is_file())
        .filter(|p| !matches!(p.file_name().and_then(|n| n.to_str()), Some("surface.csv" | "shot_index.csv")))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(TrainError::NoRecordings(rec_dir));
    }
    let mut recordings = Vec::with_capacity(files.len());
    for path in files {
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let points = parse_points(&path, &read(&path)?)?;
        let surface_z = match surfaces.get(&name) {
            Some(s) => s.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| {
                parse_err(&surface_path, 0, format!("surface_z {s:?} of {name} is not a finite number"))
            })?,
            None => info.surface_z,
        };
        let fold = match folds.get(&name) {
            Some(f) => Some(f.parse::<u32>().map_err(|_| parse_err(&index_path, 0, format!("cv_fold {f:?} of {name} is not a number")))?),
            None => None,
        };
        recordings.push(Recording { dataset: info.name.clone(), name, points, surface_z, fold });
    }
    Ok((info, recordings))
}

/// Index of the first bounce: the first local minimum of z where the ball was falling at more than
/// 0.3 m/s and then rises at more than 0.3 m/s (velocities over up to two samples either side, which a
/// few millimetres of tracking noise at 100-300 Hz cannot fake), within 0.3 m of the surface height.
/// A free flight has no other local minimum of height.
pub fn first_bounce(points: &[Point], surface_z: f64) -> Option<usize> {
    let n = points.len();
    (1..n.saturating_sub(1)).find(|&i| {
        let (p, a, b) = (points[i], points[i - 1], points[i + 1]);
        if !(p.z <= a.z && p.z < b.z) || (p.z - surface_z).abs() > 0.3 {
            return false;
        }
        let before = points[i.saturating_sub(2)];
        let after = points[(i + 2).min(n - 1)];
        let vz_in = (p.z - before.z) / (p.t - before.t);
        let vz_out = (after.z - p.z) / (after.t - p.t);
        vz_in < -0.3 && vz_out > 0.3
    })
}

/// The pre-bounce flight of a recording: the points before its first bounce (the lowest point is
/// excluded: the contact happened within a frame of it), or the whole recording if it has no bounce.
pub fn pre_bounce(rec: &Recording, min_points: usize) -> Result<Vec<Point>, TrainError> {
    let end = first_bounce(&rec.points, rec.surface_z).unwrap_or(rec.points.len());
    if end < min_points {
        return Err(TrainError::NoPreBounce { recording: format!("{}/{}", rec.dataset, rec.name), points: end, needed: min_points });
    }
    Ok(rec.points[..end].to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn path() -> PathBuf {
        PathBuf::from("r.csv")
    }

    #[test]
    fn parses_points_by_header_name() {
        let pts = parse_points(&path(), "z,t,x,y,extra\n3,0.0,1,2,9\n4,0.5,1.5,2.5,9\n").expect("parses");
        assert_eq!(pts, vec![Point::new(0.0, 1.0, 2.0, 3.0), Point::new(0.5, 1.5, 2.5, 4.0)]);
    }

    #[test]
    fn parse_errors_name_file_and_line() {
        let e = parse_points(&path(), "t,x,y,z\n0,0,0,0\n0.1,0,abc,0\n").unwrap_err();
        assert_eq!(e, TrainError::Parse { path: path(), line: 3, reason: "\"abc\" is not a finite number".into() });
        let e = parse_points(&path(), "t,x,y\n0,0,0\n").unwrap_err();
        assert!(matches!(e, TrainError::Parse { line: 1, .. }), "{e}");
        let e = parse_points(&path(), "t,x,y,z\n0.2,0,0,0\n0.1,0,0,0\n").unwrap_err();
        assert!(matches!(e, TrainError::Parse { line: 3, .. }), "{e}");
        let e = parse_points(&path(), "t,x,y,z\n0.2,0,0,NaN\n").unwrap_err();
        assert!(matches!(e, TrainError::Parse { line: 2, .. }), "{e}");
    }

    /// A ball dropped from 1 m that bounces at t ~ 0.4515 s, sampled at 100 Hz.
    fn bouncing(surface: f64) -> Vec<Point> {
        let g = 9.81;
        let tb = (2.0 / g as f64).sqrt() * (1.0_f64 - surface).max(0.0).sqrt();
        (0..80)
            .map(|i| {
                let t = i as f64 * 0.01;
                let z = if t < tb { 1.0 - 0.5 * g * t * t } else { surface + 3.0 * (t - tb) - 0.5 * g * (t - tb).powi(2) };
                Point::new(t, 0.5 * t, 0.0, z)
            })
            .collect()
    }

    #[test]
    fn splits_at_the_first_bounce() {
        let pts = bouncing(0.0);
        let i = first_bounce(&pts, 0.0).expect("bounce found");
        // Contact at t = 0.4515 s: the lowest sample is t = 0.45 (z ~ 0.7 cm).
        assert_eq!(i, 45);
        let rec = Recording { dataset: "d".into(), name: "r".into(), points: pts, surface_z: 0.0, fold: None };
        assert_eq!(pre_bounce(&rec, 10).expect("has a flight").len(), 45);
        // A surface far from the lowest point is not a bounce: the whole recording is the flight.
        assert_eq!(first_bounce(&rec.points, 1.5), None);
    }

    #[test]
    fn too_short_flight_is_a_typed_error() {
        let pts = bouncing(0.0);
        let rec = Recording { dataset: "d".into(), name: "r".into(), points: pts[..3].to_vec(), surface_z: 0.0, fold: None };
        assert_eq!(pre_bounce(&rec, 10), Err(TrainError::NoPreBounce { recording: "d/r".into(), points: 3, needed: 10 }));
    }

    #[test]
    fn loads_a_dataset_folder_in_name_order() {
        let dir = tempfile::tempdir().expect("tempdir");
        std::fs::create_dir(dir.path().join("recordings")).expect("mkdir");
        std::fs::write(dir.path().join("dataset.toml"), "[dataset]\nname = \"toy\"\nball_type = \"throw\"\nsurface_z = 0.1\n").expect("write");
        std::fs::write(dir.path().join("surface.csv"), "recording,surface_z\ns1_b.csv,-0.05\n").expect("write");
        std::fs::write(dir.path().join("recordings/s2_a.csv"), "t,x,y,z\n0,0,0,1\n0.1,1,0,1\n").expect("write");
        std::fs::write(dir.path().join("recordings/s1_b.csv"), "t,x,y,z\n0,0,0,1\n").expect("write");
        let (info, recs) = load_dataset(dir.path()).expect("loads");
        assert_eq!(info.name, "toy");
        assert_eq!(info.ball_type.as_deref(), Some("throw"));
        assert_eq!(recs.iter().map(|r| r.name.as_str()).collect::<Vec<_>>(), vec!["s1_b", "s2_a"]);
        assert_eq!(recs[0].surface_z, -0.05);
        assert_eq!(recs[1].surface_z, 0.1);
        assert_eq!(recs[0].session(), "s1");
    }
}
