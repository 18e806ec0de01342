//! Per-court bounce surfaces (`--courts FILE`): each court's vision system has its own world frame,
//! and its table or court is rarely level in it, so the plane a ball bounces on belongs to the court.
//! Read and validated once at start; the per-point path only looks a court up.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use balltraj_predictor::bounce_predict::TablePlane;
use balltraj_predictor::model::SurfacePlane;
use balltraj_predictor::rebound::validate_surface;

/// Why the courts file was refused (the server does not start).
#[derive(Debug, thiserror::Error)]
pub enum CourtsError {
    #[error("--courts {path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("--courts {path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
}

/// The courts file as written: `[courts.<court_id>]` tables of `z0`, `slope_x`, `slope_y`.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CourtsFile {
    #[serde(default)]
    courts: HashMap<String, SurfacePlane>,
}

/// Court id -> surface plane (the ball centre's contact plane).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Courts {
    surfaces: HashMap<String, TablePlane>,
}

impl Courts {
    /// Reads and validates a courts file.
    pub fn load(path: &Path) -> Result<Self, CourtsError> {
        let text = std::fs::read_to_string(path).map_err(|source| CourtsError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text).map_err(|reason| CourtsError::Invalid {
            path: path.to_owned(),
            reason,
        })
    }

    /// Parses the text of a courts file; the error names the court and the field.
    pub fn parse(text: &str) -> Result<Self, String> {
        let file: CourtsFile = toml::from_str(text).map_err(|e| e.to_string())?;
        let mut surfaces = HashMap::with_capacity(file.courts.len());
        for (court, s) in file.courts {
            if court.is_empty() {
                return Err("a court id is empty".to_owned());
            }
            let plane = s.plane();
            validate_surface(&plane).map_err(|e| format!("court `{court}`: {e}"))?;
            surfaces.insert(court, plane);
        }
        Ok(Self { surfaces })
    }

    /// The surface of `court`, if the file names it.
    pub fn surface(&self, court: &str) -> Option<TablePlane> {
        self.surfaces.get(court).copied()
    }

    pub fn len(&self) -> usize {
        self.surfaces.len()
    }

    pub fn is_empty(&self) -> bool {
        self.surfaces.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn courts_parse_and_bad_planes_are_named() {
        let c = Courts::parse(
            "[courts.centre]\nz0 = 0.78\nslope_x = -0.04\nslope_y = 0.01\n[courts.level]\nz0 = 0.02\n",
        )
        .expect("parses");
        assert_eq!(c.len(), 2);
        assert_eq!(
            c.surface("centre"),
            Some(TablePlane {
                a: 0.78,
                b: -0.04,
                c: 0.01
            })
        );
        assert_eq!(c.surface("level"), Some(TablePlane::level(0.02)));
        assert_eq!(c.surface("other"), None);
        let steep = Courts::parse("[courts.wall]\nz0 = 0.0\nslope_x = 2.0\n").unwrap_err();
        assert!(
            steep.starts_with("court `wall`: surface is tilted more than 45 degrees"),
            "{steep}"
        );
        let nan = Courts::parse("[courts.c]\nz0 = nan\n").unwrap_err();
        assert_eq!(nan, "court `c`: surface.z0 is NaN, not a finite number");
        let typo = Courts::parse("[courts.c]\nz0 = 0.0\nslope = 0.1\n").unwrap_err();
        assert!(typo.contains("unknown field `slope`"), "{typo}");
        assert!(Courts::parse("").expect("empty file").is_empty());
    }
}
