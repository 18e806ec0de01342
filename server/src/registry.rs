//! The model registry: reads `<root>/<ball_type>/<version>/{model.toml,weights.safetensors}` (no
//! weights file for a model of the ball's physics alone),
//! validates each model through `SeedModel::from_parts`, and hands out `Arc<SeedModel>`.
//! A reload builds a whole new map and swaps it in one step; sessions keep the `Arc` they started
//! with. File I/O happens here only at load time, never on the per-point path.
use std::cmp::Ordering;
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};

use balltraj_predictor::model::{ModelError, SeedModel};

/// File names inside one version directory.
pub const MODEL_TOML: &str = "model.toml";
pub const WEIGHTS: &str = "weights.safetensors";

/// Why the registry as a whole could not be (re)loaded, or a model was not found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RegistryError {
    #[error("cannot read registry directory {path}: {reason}")]
    Unreadable { path: PathBuf, reason: String },
    #[error("registry {path} holds no valid model ({refused} refused; see the log lines above)")]
    NoValidModel { path: PathBuf, refused: usize },
    #[error("no model for ball type `{ball_type}`")]
    UnknownBallType { ball_type: String },
    #[error("ball type `{ball_type}` has no version `{version}` loaded")]
    UnknownVersion { ball_type: String, version: String },
}

/// One model directory that was not loaded: the file at fault and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    pub file: PathBuf,
    pub reason: String,
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.file.display(), self.reason)
    }
}

/// A version directory name, ordered so that the newest is the greatest: names made of numbers
/// (`3`, `v1.10.2`) compare numerically and rank above any other name; other names compare
/// lexically among themselves. Total, unlike "numeric if both parse, else lexical".
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VersionKey {
    numeric: Option<Vec<u64>>,
    name: String,
}

impl VersionKey {
    pub fn new(name: &str) -> Self {
        let digits = name.strip_prefix('v').unwrap_or(name);
        let numeric: Option<Vec<u64>> = digits.split('.').map(|p| p.parse::<u64>().ok()).collect();
        Self {
            numeric,
            name: name.to_owned(),
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }
}

impl Ord for VersionKey {
    fn cmp(&self, other: &Self) -> Ordering {
        match (&self.numeric, &other.numeric) {
            (Some(a), Some(b)) => a.cmp(b).then_with(|| self.name.cmp(&other.name)),
            (Some(_), None) => Ordering::Greater,
            (None, Some(_)) => Ordering::Less,
            (None, None) => self.name.cmp(&other.name),
        }
    }
}

impl PartialOrd for VersionKey {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// A model that loaded, with the directory it came from.
#[derive(Debug, Clone)]
pub struct LoadedModel {
    pub model: Arc<SeedModel>,
    pub dir: PathBuf,
}

/// One immutable snapshot of the registry.
#[derive(Debug, Clone, Default)]
pub struct Registry {
    ball_types: BTreeMap<String, BTreeMap<VersionKey, LoadedModel>>,
}

/// What a scan of the registry directory produced.
#[derive(Debug)]
pub struct Scan {
    pub registry: Registry,
    pub refused: Vec<Refusal>,
}

impl Registry {
    /// Reads every `<root>/<ball_type>/<version>/`. Bad models are refused (each with a log line
    /// naming the file and the reason) and the rest still load. Errors only if the directory cannot
    /// be listed; an empty result is for the caller to judge (see [`Registry::load`]).
    pub fn scan(root: &Path) -> Result<Scan, RegistryError> {
        let unreadable = |e: std::io::Error| RegistryError::Unreadable {
            path: root.to_owned(),
            reason: e.to_string(),
        };
        let mut registry = Registry::default();
        let mut refused = Vec::new();
        for ball_dir in sorted_subdirs(root).map_err(unreadable)? {
            let Some(ball_type) = dir_name(&ball_dir) else {
                continue;
            };
            let versions = match sorted_subdirs(&ball_dir) {
                Ok(v) => v,
                Err(e) => {
                    refused.push(Refusal {
                        file: ball_dir.clone(),
                        reason: e.to_string(),
                    });
                    continue;
                }
            };
            for version_dir in versions {
                let Some(version) = dir_name(&version_dir) else {
                    continue;
                };
                match load_model(&version_dir, &ball_type, &version) {
                    Ok(model) => {
                        tracing::info!(ball_type, version, dir = %version_dir.display(), "model loaded");
                        registry
                            .ball_types
                            .entry(ball_type.clone())
                            .or_default()
                            .insert(
                                VersionKey::new(&version),
                                LoadedModel {
                                    model: Arc::new(model),
                                    dir: version_dir,
                                },
                            );
                    }
                    Err(refusal) => {
                        tracing::error!(file = %refusal.file.display(), reason = %refusal.reason, "model refused");
                        refused.push(refusal);
                    }
                }
            }
        }
        Ok(Scan { registry, refused })
    }

    /// Start-up load: like [`Registry::scan`], but a registry with no valid model is an error.
    pub fn load(root: &Path) -> Result<Scan, RegistryError> {
        let scan = Self::scan(root)?;
        if scan.registry.is_empty() {
            return Err(RegistryError::NoValidModel {
                path: root.to_owned(),
                refused: scan.refused.len(),
            });
        }
        Ok(scan)
    }

    pub fn is_empty(&self) -> bool {
        self.ball_types.is_empty()
    }

    /// The model for `ball_type`: the pinned `version`, or the newest when `version` is empty.
    pub fn resolve(
        &self,
        ball_type: &str,
        version: &str,
    ) -> Result<&Arc<SeedModel>, RegistryError> {
        let versions =
            self.ball_types
                .get(ball_type)
                .ok_or_else(|| RegistryError::UnknownBallType {
                    ball_type: ball_type.to_owned(),
                })?;
        let found = if version.is_empty() {
            versions.values().next_back()
        } else {
            versions.get(&VersionKey::new(version))
        };
        found
            .map(|m| &m.model)
            .ok_or_else(|| RegistryError::UnknownVersion {
                ball_type: ball_type.to_owned(),
                version: version.to_owned(),
            })
    }

    /// Every loaded model as (is_default, model), ball types in name order, versions oldest first.
    pub fn models(&self) -> impl Iterator<Item = (bool, &LoadedModel)> {
        self.ball_types.values().flat_map(|versions| {
            let newest = versions.len().saturating_sub(1);
            versions
                .values()
                .enumerate()
                .map(move |(i, m)| (i == newest, m))
        })
    }

    /// Keeps `previous`'s copy of every (ball type, version) that is still present on disk but was
    /// refused this time: a model broken in place keeps serving its last good load.
    fn keep_previous_of_refused(&mut self, previous: &Registry, refused: &[Refusal]) {
        for (ball_type, versions) in &previous.ball_types {
            for (key, loaded) in versions {
                let broken_now = refused.iter().any(|r| r.file.starts_with(&loaded.dir));
                let present = self
                    .ball_types
                    .get(ball_type)
                    .is_some_and(|v| v.contains_key(key));
                if broken_now && !present {
                    tracing::warn!(
                        ball_type,
                        version = key.name(),
                        "keeping the previous load of a refused model"
                    );
                    self.ball_types
                        .entry(ball_type.clone())
                        .or_default()
                        .insert(key.clone(), loaded.clone());
                }
            }
        }
    }
}

/// The live registry: a snapshot behind a lock that is read once per new trajectory (never per
/// point) and replaced whole by [`RegistryHandle::reload`].
#[derive(Debug)]
pub struct RegistryHandle {
    root: PathBuf,
    current: RwLock<Arc<Registry>>,
    /// Serialises reloads (RPC and SIGHUP may race); readers never take it.
    reloading: Mutex<()>,
}

impl RegistryHandle {
    pub fn new(root: PathBuf, registry: Registry) -> Self {
        Self {
            root,
            current: RwLock::new(Arc::new(registry)),
            reloading: Mutex::new(()),
        }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The snapshot now serving.
    pub fn current(&self) -> Arc<Registry> {
        // A poisoned lock only means a writer panicked after or before a whole-Arc store; the Arc
        // inside is still a complete snapshot.
        self.current
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Re-reads the directory and swaps in the result. Refused models are reported and the previous
    /// load of a refused (ball type, version) keeps serving; if nothing valid is found the old
    /// snapshot stays whole and the error is returned. Blocking file I/O: call from a blocking thread.
    pub fn reload(&self) -> Result<Vec<Refusal>, RegistryError> {
        let _serial = self.reloading.lock().unwrap_or_else(|e| e.into_inner());
        let previous = self.current();
        let Scan {
            mut registry,
            refused,
        } = Registry::scan(&self.root)?;
        registry.keep_previous_of_refused(&previous, &refused);
        if registry.is_empty() {
            return Err(RegistryError::NoValidModel {
                path: self.root.clone(),
                refused: refused.len(),
            });
        }
        *self.current.write().unwrap_or_else(|e| e.into_inner()) = Arc::new(registry);
        Ok(refused)
    }
}

fn dir_name(path: &Path) -> Option<String> {
    let name = path.file_name()?.to_str()?;
    // Hidden directories (.git, editors' scratch) are not models.
    (!name.starts_with('.')).then(|| name.to_owned())
}

fn sorted_subdirs(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut dirs = Vec::new();
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        if entry.file_type()?.is_dir() {
            dirs.push(entry.path());
        }
    }
    dirs.sort();
    Ok(dirs)
}

fn load_model(dir: &Path, ball_type: &str, version: &str) -> Result<SeedModel, Refusal> {
    let toml_path = dir.join(MODEL_TOML);
    let weights_path = dir.join(WEIGHTS);
    let refuse = |file: &Path, reason: String| Refusal {
        file: file.to_owned(),
        reason,
    };
    let toml =
        std::fs::read_to_string(&toml_path).map_err(|e| refuse(&toml_path, e.to_string()))?;
    // No weights file: a model of the ball's physics alone (its model.toml has no [mlp]; one that
    // has is refused by the parser, naming the missing file).
    let weights = match std::fs::read(&weights_path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(refuse(&weights_path, e.to_string())),
    };
    // A parser bug must not take the server down: a panic is refused like any other bad model.
    let parsed =
        std::panic::catch_unwind(|| SeedModel::from_parts(&toml, &weights)).map_err(|_| {
            refuse(
                &toml_path,
                "the model parser panicked (a bug); model refused".to_owned(),
            )
        })?;
    let model = parsed.map_err(|e| {
        let file = match &e {
            ModelError::Weights(_) => &weights_path,
            ModelError::Invalid { file, .. } if *file == WEIGHTS => &weights_path,
            _ => &toml_path,
        };
        refuse(file, e.to_string())
    })?;
    if model.ball_type != ball_type {
        return Err(refuse(
            &toml_path,
            format!(
                "ball_type is `{}` but the directory says `{ball_type}`",
                model.ball_type
            ),
        ));
    }
    if model.version != version {
        return Err(refuse(
            &toml_path,
            format!(
                "version is `{}` but the directory says `{version}`",
                model.version
            ),
        ));
    }
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_order_numerically_then_lexically() {
        let mut names = ["v10", "2", "v1.10", "v1.9", "beta", "alpha", "1"];
        names.sort_by_key(|n| VersionKey::new(n));
        assert_eq!(names, ["alpha", "beta", "1", "v1.9", "v1.10", "2", "v10"]);
    }

    #[test]
    fn missing_directory_is_unreadable() {
        let err = Registry::load(Path::new("/nonexistent/balltraj/registry")).unwrap_err();
        assert!(matches!(err, RegistryError::Unreadable { .. }), "{err}");
    }
}
