//! Per-court bounce surfaces (`--courts FILE`): each court's vision system has its own world frame,
//! and its table or court is rarely level in it, so the plane a ball bounces on belongs to the court.
//! Read and validated once at start; the per-point path only looks a court up.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use balltraj_predictor::bounce_predict::TablePlane;
use balltraj_predictor::model::{SurfacePlane, validate_surface_kind_name};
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

/// The courts file as written: `[courts.<court_id>]` tables of `z0`, `slope_x`, `slope_y` (the
/// plane; `z0` may be left out with the slopes, for a court that names only its kind) and `kind`.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CourtsFile {
    #[serde(default)]
    courts: HashMap<String, CourtEntry>,
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CourtEntry {
    z0: Option<f64>,
    slope_x: Option<f64>,
    slope_y: Option<f64>,
    kind: Option<String>,
}

/// One court: its surface plane (the ball centre's contact plane), when the file gives one, and the
/// kind of surface it is (a model's `[surfaces.<name>]`: `clay`, `grass`), when it names one.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Court {
    pub plane: Option<TablePlane>,
    pub kind: Option<String>,
}

/// Court id -> its surface.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Courts {
    courts: HashMap<String, Court>,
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
        let mut courts = HashMap::with_capacity(file.courts.len());
        for (court, e) in file.courts {
            if court.is_empty() {
                return Err("a court id is empty".to_owned());
            }
            let plane = match (e.z0, e.slope_x, e.slope_y) {
                (Some(z0), sx, sy) => {
                    let plane = SurfacePlane {
                        z0,
                        slope_x: sx.unwrap_or(0.0),
                        slope_y: sy.unwrap_or(0.0),
                    }
                    .plane();
                    validate_surface(&plane).map_err(|e| format!("court `{court}`: {e}"))?;
                    Some(plane)
                }
                (None, None, None) => None,
                (None, _, _) => {
                    return Err(format!(
                        "court `{court}`: a slope without z0 (the plane needs its height)"
                    ));
                }
            };
            if let Some(k) = &e.kind {
                validate_surface_kind_name(k).map_err(|e| format!("court `{court}`: kind: {e}"))?;
            }
            if plane.is_none() && e.kind.is_none() {
                return Err(format!(
                    "court `{court}`: names neither a plane (z0, slope_x, slope_y) nor a kind"
                ));
            }
            courts.insert(
                court,
                Court {
                    plane,
                    kind: e.kind,
                },
            );
        }
        Ok(Self { courts })
    }

    /// `court`, if the file names it.
    pub fn court(&self, court: &str) -> Option<&Court> {
        self.courts.get(court)
    }

    /// The surface plane of `court`, if the file gives one.
    pub fn surface(&self, court: &str) -> Option<TablePlane> {
        self.courts.get(court).and_then(|c| c.plane)
    }

    /// The (court, kind) pairs whose kind no model of `registry` names (`[surfaces.<kind>]`), in
    /// court order: a typo, or a kind whose models are not loaded. Said at start-up.
    pub fn kinds_no_model_names<'a>(
        &'a self,
        registry: &crate::registry::Registry,
    ) -> Vec<(&'a str, &'a str)> {
        let mut out: Vec<(&str, &str)> = self
            .courts
            .iter()
            .filter_map(|(id, c)| c.kind.as_deref().map(|k| (id.as_str(), k)))
            .filter(|(_, k)| {
                !registry
                    .models()
                    .any(|(_, m)| m.model.surfaces.contains_key(*k))
            })
            .collect();
        out.sort_unstable();
        out
    }

    pub fn len(&self) -> usize {
        self.courts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.courts.is_empty()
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

    #[test]
    fn a_court_may_name_its_kind_of_surface_with_or_without_a_plane() {
        let c = Courts::parse(
            "[courts.clay1]\nz0 = 0.03\nkind = \"clay\"\n[courts.grass]\nkind = \"grass\"\n",
        )
        .expect("parses");
        let clay = c.court("clay1").expect("named");
        assert_eq!(clay.plane, Some(TablePlane::level(0.03)));
        assert_eq!(clay.kind.as_deref(), Some("clay"));
        let grass = c.court("grass").expect("named");
        assert_eq!((grass.plane, grass.kind.as_deref()), (None, Some("grass")));
        assert_eq!(c.surface("grass"), None);
        let bad = Courts::parse("[courts.c]\nkind = \"Red Clay\"\n").unwrap_err();
        assert!(
            bad.starts_with("court `c`: kind: a surface kind is"),
            "{bad}"
        );
        let empty = Courts::parse("[courts.c]\n").unwrap_err();
        assert!(empty.contains("names neither a plane"), "{empty}");
        let slope = Courts::parse("[courts.c]\nslope_x = 0.1\n").unwrap_err();
        assert!(slope.contains("a slope without z0"), "{slope}");
    }

    /// A kind no shipped model names is reported at start-up (a typo in the file, say); a kind the
    /// tennis model names is not.
    #[test]
    fn a_kind_no_model_names_is_reported() {
        let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
        let scan = crate::registry::Registry::load(&models).expect("the shipped models load");
        let c = Courts::parse(
            "[courts.a]\nkind = \"clay\"\n[courts.b]\nkind = \"cley\"\n[courts.c]\nz0 = 0.0\n",
        )
        .expect("parses");
        assert_eq!(c.kinds_no_model_names(&scan.registry), vec![("b", "cley")]);
    }
}
