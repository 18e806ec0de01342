//! Recordings and data sets on disk: one CSV per trajectory (a header naming `t,x,y,z` in any order,
//! extra columns ignored), a data set directory with optional `dataset.toml` and `surface.csv`.
//! Parsing is split from file reading (`parse_recording` takes text) so that broken files are unit-tested
//! without a disk. A bad file is an error naming the file and line; the other files of a data set still
//! load. The replay and the trainer both read data through `load_dataset`.
//!
//! Units: `--time-unit` / `--length-unit` convert the recording CSVs only; `dataset.toml` and
//! `surface.csv` are SI (metres) as the data set format says.
use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use balltraj_predictor::Point;

/// Unit of the `t` column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TimeUnit {
    #[default]
    Seconds,
    Milliseconds,
}

/// Unit of the `x,y,z` columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LengthUnit {
    #[default]
    Metres,
    Millimetres,
}

impl FromStr for TimeUnit {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "s" => Ok(TimeUnit::Seconds),
            "ms" => Ok(TimeUnit::Milliseconds),
            other => Err(format!("unknown time unit `{other}` (expected s or ms)")),
        }
    }
}

impl FromStr for LengthUnit {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "m" => Ok(LengthUnit::Metres),
            "mm" => Ok(LengthUnit::Millimetres),
            other => Err(format!("unknown length unit `{other}` (expected m or mm)")),
        }
    }
}

/// The units of a data set's recording CSVs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Units {
    pub time: TimeUnit,
    pub length: LengthUnit,
}

impl Units {
    fn time_scale(self) -> f64 {
        match self.time {
            TimeUnit::Seconds => 1.0,
            TimeUnit::Milliseconds => 1e-3,
        }
    }
    fn length_scale(self) -> f64 {
        match self.length {
            LengthUnit::Metres => 1.0,
            LengthUnit::Millimetres => 1e-3,
        }
    }
}

/// Why one recording could not be read. Every variant names the file; line numbers are 1-based.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RecordingError {
    #[error("{file}: cannot read: {reason}")]
    Io { file: String, reason: String },
    #[error("{file}: no header line")]
    Empty { file: String },
    #[error("{file}:1: header has no column `{column}` (found: {found})")]
    MissingColumn {
        file: String,
        column: &'static str,
        found: String,
    },
    #[error("{file}:{line}: expected at least {expected} fields, found {found}")]
    TooFewFields {
        file: String,
        line: usize,
        expected: usize,
        found: usize,
    },
    #[error("{file}:{line}: column `{column}`: `{value}` is not a number")]
    NonNumeric {
        file: String,
        line: usize,
        column: &'static str,
        value: String,
    },
    #[error("{file}:{line}: column `{column}`: {value} is not finite")]
    NonFinite {
        file: String,
        line: usize,
        column: &'static str,
        value: f64,
    },
    #[error("{file}:{line}: time does not increase: t={t} after t={previous}")]
    TimeNotIncreasing {
        file: String,
        line: usize,
        t: f64,
        previous: f64,
    },
    #[error("{file}: header only, no points")]
    NoPoints { file: String },
}

/// Why a data set as a whole could not be read (as opposed to one of its recordings).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DatasetError {
    #[error("{dir}: cannot list the data set: {reason}")]
    Io { dir: String, reason: String },
    #[error("{file}: {reason}")]
    DatasetToml { file: String, reason: String },
    #[error("{file}:{line}: {reason}")]
    SurfaceCsv {
        file: String,
        line: usize,
        reason: String,
    },
    #[error("{dir}: no .csv recordings found (looked in {dir}/recordings and {dir})")]
    NoRecordings { dir: String },
}

/// One trajectory read from a CSV, in SI.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// File name (for example `shot_0001.csv`), the key of `surface.csv` and of reports.
    pub name: String,
    pub path: PathBuf,
    /// Increasing in t; t as recorded (need not start at 0).
    pub points: Vec<Point>,
    /// Height of the ball's centre at the surface for this recording: `surface.csv`, else
    /// `dataset.toml`'s `surface_z`, else 0.
    pub surface_z: f64,
}

/// The `[dataset]` table of `dataset.toml`; every field optional.
#[derive(Debug, Clone, PartialEq, Default, serde::Deserialize, serde::Serialize)]
pub struct DatasetMeta {
    #[serde(default)]
    pub name: Option<String>,
    #[serde(default)]
    pub ball_type: Option<String>,
    #[serde(default)]
    pub surface_z: Option<f64>,
    #[serde(default)]
    pub rate_hz: Option<f64>,
    #[serde(default)]
    pub source: Option<String>,
    #[serde(default)]
    pub licence: Option<String>,
}

#[derive(Debug, serde::Deserialize)]
struct DatasetToml {
    #[serde(default)]
    dataset: DatasetMeta,
}

/// A data set: its metadata and one result per recording file, sorted by file name.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub dir: PathBuf,
    pub meta: DatasetMeta,
    pub files: Vec<Result<Recording, RecordingError>>,
}

impl Dataset {
    /// The recordings that loaded.
    pub fn recordings(&self) -> impl Iterator<Item = &Recording> {
        self.files.iter().filter_map(|f| f.as_ref().ok())
    }
    /// The errors of the files that did not.
    pub fn failures(&self) -> impl Iterator<Item = &RecordingError> {
        self.files.iter().filter_map(|f| f.as_ref().err())
    }
    pub fn files_failed(&self) -> usize {
        self.failures().count()
    }
}

const COLUMNS: [&str; 4] = ["t", "x", "y", "z"];

/// Parses the text of one recording CSV named `file`. `surface_z` is set to 0 (the data set fills it).
pub fn parse_recording(file: &str, text: &str, units: Units) -> Result<Vec<Point>, RecordingError> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let Some((_, header)) = lines.next() else {
        return Err(RecordingError::Empty {
            file: file.to_string(),
        });
    };
    let names: Vec<String> = header
        .split(',')
        .map(|h| {
            h.trim()
                .trim_matches('"')
                .trim_start_matches('\u{feff}')
                .to_ascii_lowercase()
        })
        .collect();
    let mut index = [0usize; 4];
    for (slot, column) in index.iter_mut().zip(COLUMNS) {
        *slot = names.iter().position(|n| n == column).ok_or_else(|| {
            RecordingError::MissingColumn {
                file: file.to_string(),
                column,
                found: names.join(","),
            }
        })?;
    }
    // Invariant: `index` holds four positions found in `names`, so the max exists.
    let needed = index.iter().max().copied().unwrap_or(0) + 1;
    let (ts, ls) = (units.time_scale(), units.length_scale());
    let mut points = Vec::new();
    let mut previous: Option<f64> = None;
    for (i, line) in lines {
        let line_no = i + 1;
        let fields: Vec<&str> = line.split(',').collect();
        if fields.len() < needed {
            return Err(RecordingError::TooFewFields {
                file: file.to_string(),
                line: line_no,
                expected: needed,
                found: fields.len(),
            });
        }
        let mut v = [0.0f64; 4];
        for ((value, &col), column) in v.iter_mut().zip(&index).zip(COLUMNS) {
            let raw = fields[col].trim();
            let parsed: f64 = raw.parse().map_err(|_| RecordingError::NonNumeric {
                file: file.to_string(),
                line: line_no,
                column,
                value: raw.to_string(),
            })?;
            if !parsed.is_finite() {
                return Err(RecordingError::NonFinite {
                    file: file.to_string(),
                    line: line_no,
                    column,
                    value: parsed,
                });
            }
            *value = parsed;
        }
        let t = v[0] * ts;
        if let Some(prev) = previous
            && t <= prev
        {
            return Err(RecordingError::TimeNotIncreasing {
                file: file.to_string(),
                line: line_no,
                t,
                previous: prev,
            });
        }
        previous = Some(t);
        points.push(Point::new(t, v[1] * ls, v[2] * ls, v[3] * ls));
    }
    if points.is_empty() {
        return Err(RecordingError::NoPoints {
            file: file.to_string(),
        });
    }
    Ok(points)
}

/// Reads one recording file; `surface_z` as given.
pub fn load_recording(
    path: &Path,
    units: Units,
    surface_z: f64,
) -> Result<Recording, RecordingError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string());
    let shown = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| RecordingError::Io {
        file: shown.clone(),
        reason: e.to_string(),
    })?;
    let points = parse_recording(&shown, &text, units)?;
    Ok(Recording {
        name,
        path: path.to_path_buf(),
        points,
        surface_z,
    })
}

/// Parses the text of `surface.csv` (`recording,surface_z`, metres) into a map from file name.
pub fn parse_surface_csv(file: &str, text: &str) -> Result<HashMap<String, f64>, DatasetError> {
    let mut map = HashMap::new();
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        return Ok(map);
    };
    let names: Vec<String> = header
        .split(',')
        .map(|h| h.trim().to_ascii_lowercase())
        .collect();
    let find = |col: &str| {
        names
            .iter()
            .position(|n| n == col)
            .ok_or_else(|| DatasetError::SurfaceCsv {
                file: file.to_string(),
                line: 1,
                reason: format!("header has no column `{col}`"),
            })
    };
    let (ri, zi) = (find("recording")?, find("surface_z")?);
    for (i, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let err = |reason: String| DatasetError::SurfaceCsv {
            file: file.to_string(),
            line: i + 1,
            reason,
        };
        let (Some(rec), Some(z)) = (fields.get(ri), fields.get(zi)) else {
            return Err(err(format!("expected at least {} fields", ri.max(zi) + 1)));
        };
        let z: f64 = z
            .parse()
            .map_err(|_| err(format!("surface_z `{z}` is not a number")))?;
        if !z.is_finite() {
            return Err(err(format!("surface_z {z} is not finite")));
        }
        map.insert(rec.to_string(), z);
    }
    Ok(map)
}

/// Parses the text of `dataset.toml`.
pub fn parse_dataset_toml(file: &str, text: &str) -> Result<DatasetMeta, DatasetError> {
    let parsed: DatasetToml = toml::from_str(text).map_err(|e| DatasetError::DatasetToml {
        file: file.to_string(),
        reason: e.to_string(),
    })?;
    Ok(parsed.dataset)
}

/// Loads a data set directory: recordings from `dir/recordings/*.csv` if that folder exists, else
/// `dir/*.csv` (except `surface.csv`); `dataset.toml` and `surface.csv` when present. A broken
/// recording becomes an `Err` entry in `files`; a broken `dataset.toml` or `surface.csv`, or a data set
/// with no CSV at all, fails the whole load.
pub fn load_dataset(dir: &Path, units: Units) -> Result<Dataset, DatasetError> {
    let shown = dir.display().to_string();
    let meta = match std::fs::read_to_string(dir.join("dataset.toml")) {
        Ok(text) => parse_dataset_toml(&dir.join("dataset.toml").display().to_string(), &text)?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => DatasetMeta::default(),
        Err(e) => {
            return Err(DatasetError::Io {
                dir: shown,
                reason: format!("dataset.toml: {e}"),
            });
        }
    };
    let surfaces = match std::fs::read_to_string(dir.join("surface.csv")) {
        Ok(text) => parse_surface_csv(&dir.join("surface.csv").display().to_string(), &text)?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => HashMap::new(),
        Err(e) => {
            return Err(DatasetError::Io {
                dir: shown,
                reason: format!("surface.csv: {e}"),
            });
        }
    };
    let rec_dir = if dir.join("recordings").is_dir() {
        dir.join("recordings")
    } else {
        dir.to_path_buf()
    };
    let entries = std::fs::read_dir(&rec_dir).map_err(|e| DatasetError::Io {
        dir: rec_dir.display().to_string(),
        reason: e.to_string(),
    })?;
    let mut paths: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x.eq_ignore_ascii_case("csv")))
        .filter(|p| !(rec_dir == dir && p.file_name().is_some_and(|n| n == "surface.csv")))
        .collect();
    paths.sort();
    if paths.is_empty() {
        return Err(DatasetError::NoRecordings { dir: shown });
    }
    let default_surface = meta.surface_z.unwrap_or(0.0);
    let files = paths
        .iter()
        .map(|p| {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let surface = surfaces.get(&name).copied().unwrap_or(default_surface);
            load_recording(p, units, surface)
        })
        .collect();
    Ok(Dataset {
        dir: dir.to_path_buf(),
        meta,
        files,
    })
}

impl fmt::Display for Units {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = match self.time {
            TimeUnit::Seconds => "s",
            TimeUnit::Milliseconds => "ms",
        };
        let l = match self.length {
            LengthUnit::Metres => "m",
            LengthUnit::Millimetres => "mm",
        };
        write!(f, "{t},{l}")
    }
}

/// Drops the table whose header is `lines[at]` from a model.toml being rewritten line by line into
/// `out`: the comment lines right above it (already in `out`) are popped and its body is skipped.
/// Returns `(keep, next)`: `next` is the next table's header (or the end) and `lines[keep..next]` the
/// comment lines right above it, which belong to that table and are for the caller to copy back.
pub fn drop_toml_table(lines: &[&str], at: usize, out: &mut Vec<String>) -> (usize, usize) {
    while out.last().is_some_and(|p| p.trim_start().starts_with('#')) {
        out.pop();
    }
    let mut next = at + 1;
    while next < lines.len() && !is_toml_table_header(lines[next]) {
        next += 1;
    }
    let mut keep = next;
    while keep > at + 1 && lines[keep - 1].trim_start().starts_with('#') {
        keep -= 1;
    }
    (keep, next)
}

/// Whether a line of a TOML file the project writes (model.toml) is a table header: `[name]` or
/// `[[name]]`, the name bare or dotted (`bounce.map`), surrounding blanks allowed. Rows of an array
/// (`[1.0, 2.0]`, `[[0.1]]`, `["a"]`) are not. The one rule of every command that rewrites one table
/// of a model file in place (`bounce-map`, `rebound-correction`, `calibrate-auto --write`).
pub fn is_toml_table_header(line: &str) -> bool {
    let t = line.trim();
    let name = t
        .strip_prefix("[[")
        .and_then(|r| r.strip_suffix("]]"))
        .or_else(|| t.strip_prefix('[').and_then(|r| r.strip_suffix(']')));
    name.is_some_and(|k| {
        k.starts_with(|c: char| c.is_ascii_alphabetic() || c == '_')
            && k.chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const SI: Units = Units {
        time: TimeUnit::Seconds,
        length: LengthUnit::Metres,
    };

    #[test]
    fn columns_in_any_order_with_extras_and_units() {
        let text = "frame,z,x,t,y\n0,1000,2000,1500,3000\n1,900,2100,1510,3050\n";
        let pts = parse_recording(
            "a.csv",
            text,
            Units {
                time: TimeUnit::Milliseconds,
                length: LengthUnit::Millimetres,
            },
        )
        .unwrap();
        assert_eq!(pts.len(), 2);
        assert_eq!(pts[0], Point::new(1.5, 2.0, 3.0, 1.0));
        assert!((pts[1].t - 1.51).abs() < 1e-12 && (pts[1].z - 0.9).abs() < 1e-12);
    }

    #[test]
    fn missing_column_names_file_and_column() {
        let err = parse_recording("b.csv", "t,x,z\n0,1,2\n", SI).unwrap_err();
        assert_eq!(
            err,
            RecordingError::MissingColumn {
                file: "b.csv".into(),
                column: "y",
                found: "t,x,z".into()
            }
        );
        assert_eq!(
            err.to_string(),
            "b.csv:1: header has no column `y` (found: t,x,z)"
        );
    }

    #[test]
    fn non_numeric_value_names_line_and_column() {
        let err = parse_recording("c.csv", "t,x,y,z\n0,1,2,3\n0.1,1,abc,3\n", SI).unwrap_err();
        assert_eq!(
            err.to_string(),
            "c.csv:3: column `y`: `abc` is not a number"
        );
    }

    #[test]
    fn non_increasing_time_is_refused_with_its_line() {
        let err =
            parse_recording("d.csv", "t,x,y,z\n0,1,2,3\n0.1,1,2,3\n0.1,1,2,3\n", SI).unwrap_err();
        assert_eq!(
            err,
            RecordingError::TimeNotIncreasing {
                file: "d.csv".into(),
                line: 4,
                t: 0.1,
                previous: 0.1
            }
        );
    }

    #[test]
    fn nan_short_rows_and_empty_files_are_errors() {
        assert!(matches!(
            parse_recording("e.csv", "t,x,y,z\n0,NaN,2,3\n", SI),
            Err(RecordingError::NonFinite {
                line: 2,
                column: "x",
                ..
            })
        ));
        assert!(matches!(
            parse_recording("f.csv", "t,x,y,z\n0,1,2\n", SI),
            Err(RecordingError::TooFewFields {
                line: 2,
                expected: 4,
                found: 3,
                ..
            })
        ));
        assert!(matches!(
            parse_recording("g.csv", "", SI),
            Err(RecordingError::Empty { .. })
        ));
        assert!(matches!(
            parse_recording("h.csv", "t,x,y,z\n", SI),
            Err(RecordingError::NoPoints { .. })
        ));
    }

    #[test]
    fn dataset_loads_good_files_and_reports_bad_ones() {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("recordings");
        std::fs::create_dir(&rec).unwrap();
        std::fs::write(rec.join("a.csv"), "t,x,y,z\n10,0,0,1\n10.01,0,0,0.9\n").unwrap();
        std::fs::write(rec.join("b.csv"), "t,x,y\n0,0,0\n").unwrap();
        std::fs::write(rec.join("c.csv"), "t,x,y,z\n0,0,0,1\n").unwrap();
        std::fs::write(rec.join("notes.txt"), "not a recording").unwrap();
        std::fs::write(
            dir.path().join("dataset.toml"),
            "[dataset]\nball_type = \"tennis\"\nsurface_z = 0.033\nrate_hz = 100\n",
        )
        .unwrap();
        std::fs::write(
            dir.path().join("surface.csv"),
            "recording,surface_z\nc.csv,-0.05\n",
        )
        .unwrap();
        let ds = load_dataset(dir.path(), SI).unwrap();
        assert_eq!(ds.meta.ball_type.as_deref(), Some("tennis"));
        assert_eq!(ds.meta.rate_hz, Some(100.0));
        assert_eq!(ds.files.len(), 3);
        assert_eq!(ds.files_failed(), 1);
        let good: Vec<(&str, f64, usize)> = ds
            .recordings()
            .map(|r| (r.name.as_str(), r.surface_z, r.points.len()))
            .collect();
        assert_eq!(good, vec![("a.csv", 0.033, 2), ("c.csv", -0.05, 1)]);
        let err = ds.failures().next().unwrap().to_string();
        assert!(err.contains("b.csv:1: header has no column `z`"), "{err}");
    }

    #[test]
    fn csvs_directly_in_the_directory_and_broken_surface_csv() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("x.csv"), "t,x,y,z\n0,0,0,1\n").unwrap();
        std::fs::write(
            dir.path().join("surface.csv"),
            "recording,surface_z\nx.csv,0.02\n",
        )
        .unwrap();
        let ds = load_dataset(dir.path(), SI).unwrap();
        assert_eq!(ds.files.len(), 1, "surface.csv is not a recording");
        assert_eq!(ds.recordings().next().unwrap().surface_z, 0.02);
        std::fs::write(
            dir.path().join("surface.csv"),
            "recording,surface_z\nx.csv,low\n",
        )
        .unwrap();
        let err = load_dataset(dir.path(), SI).unwrap_err();
        assert!(
            matches!(err, DatasetError::SurfaceCsv { line: 2, .. }),
            "{err}"
        );
        let empty = tempfile::tempdir().unwrap();
        assert!(matches!(
            load_dataset(empty.path(), SI),
            Err(DatasetError::NoRecordings { .. })
        ));
    }
}
