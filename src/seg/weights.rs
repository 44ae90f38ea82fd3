//! Weights files: tch `VarStore` safetensors with the model config beside them (same stem, `.toml`
//! or `.json`), a run folder standing for its best weights, and a load that checks every tensor
//! name and shape against the model the config builds before any value is copied.
use super::config::{SegConfigError, SegModelConfig};
use super::model::YoloSeg;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use tch::nn::VarStore;
use tch::{Device, Tensor};

/// Errors locating, checking or loading weights (one line each, naming the file and tensor).
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("{0}: no such weights file or run folder")]
    NotFound(String),
    #[error("{dir}: run folder without best.safetensors or last.safetensors")]
    EmptyRun { dir: String },
    #[error("{weights}: no config beside it ({stem}.toml or {stem}.json)")]
    NoConfig { weights: String, stem: String },
    /// A JSON model config that does not parse (`what`: "not JSON" or "model").
    #[error("{path}: {what}")]
    ConfigJson {
        path: String,
        what: &'static str,
        #[source]
        source: serde_json::Error,
    },
    /// A TOML model config that cannot be read or parsed.
    #[error(transparent)]
    ConfigToml(#[from] crate::util::TomlFileError),
    #[error("{path}: invalid model config: {err}")]
    InvalidConfig { path: String, err: SegConfigError },
    #[error("{path}: not a safetensors file ({msg})")]
    Header { path: String, msg: String },
    /// The header of a safetensors file cannot be read.
    #[error("{path}: not a safetensors file (cannot read the {what})")]
    HeaderRead {
        path: String,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// The header of a safetensors file, or one tensor's entry in it (`what`), is not valid JSON.
    #[error("{path}: not a safetensors file ({what})")]
    HeaderJson {
        path: String,
        what: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: tensor {tensor} has shape {got:?}, the model of {config} expects {expected:?}")]
    Shape {
        path: String,
        tensor: String,
        got: Vec<i64>,
        expected: Vec<i64>,
        config: String,
    },
    #[error("{path}: tensor {tensor} is missing (the model of {config} has it)")]
    Missing {
        path: String,
        tensor: String,
        config: String,
    },
    #[error("{path}: tensor {tensor} is not part of the model of {config}")]
    Unexpected {
        path: String,
        tensor: String,
        config: String,
    },
    #[error("{path}: tensor {tensor} has dtype {dtype}, expected a float type")]
    Dtype {
        path: String,
        tensor: String,
        dtype: String,
    },
    #[error("{path}: tensor {tensor} holds {bad} non-finite values (NaN or infinity): the weights are damaged")]
    NonFinite { path: String, tensor: String, bad: i64 },
    #[error("{path}: {err}")]
    Io { path: String, err: std::io::Error },
    #[error("{path}: {err}")]
    Tch { path: String, err: tch::TchError },
}

/// A weights file and the config file beside it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WeightsPath {
    pub weights: PathBuf,
    pub config: PathBuf,
}

impl WeightsPath {
    /// Resolves `--weights`: a `.safetensors` file (config: same stem `.toml`, else `.json`), or a
    /// run folder (its `best.safetensors`, else `last.safetensors`).
    pub fn resolve(path: &Path) -> Result<Self, WeightsError> {
        let weights = if path.is_dir() {
            ["best.safetensors", "last.safetensors"]
                .iter()
                .map(|f| path.join(f))
                .find(|p| p.is_file())
                .ok_or_else(|| WeightsError::EmptyRun {
                    dir: path.display().to_string(),
                })?
        } else if path.is_file() {
            path.to_path_buf()
        } else {
            return Err(WeightsError::NotFound(path.display().to_string()));
        };
        let config = ["toml", "json"]
            .iter()
            .map(|ext| weights.with_extension(ext))
            .find(|p| p.is_file())
            .ok_or_else(|| WeightsError::NoConfig {
                weights: weights.display().to_string(),
                stem: weights
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default(),
            })?;
        Ok(Self { weights, config })
    }
}

/// Reads the model config of a config file: a TOML or JSON file whose `model` table is a
/// [`SegModelConfig`] (a training config or the config written beside weights), or a bare
/// `SegModelConfig`. Unknown keys of the model table are rejected.
pub fn load_model_config(path: &Path) -> Result<SegModelConfig, WeightsError> {
    let ps = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|err| WeightsError::Io { path: ps.clone(), err })?;
    let json = |what, source| WeightsError::ConfigJson {
        path: ps.clone(),
        what,
        source,
    };
    let cfg: SegModelConfig = if path.extension().is_some_and(|e| e == "json") {
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| json("not JSON", e))?;
        let table = v.get("model").cloned().unwrap_or(v);
        SegModelConfig::deserialize(table).map_err(|e| json("model", e))?
    } else {
        /// A file with a `[model]` table among others (a training config).
        #[derive(Deserialize)]
        struct WithModel {
            model: SegModelConfig,
        }
        // Parsed from the text each time (not from a table), so errors keep their line.
        let v: toml::Table = crate::util::parse_toml(&text, path)?;
        if v.contains_key("model") {
            crate::util::parse_toml::<WithModel>(&text, path)?.model
        } else {
            crate::util::parse_toml(&text, path)?
        }
    };
    cfg.validate()
        .map_err(|err| WeightsError::InvalidConfig { path: ps, err })?;
    Ok(cfg)
}

/// Name, dtype and shape of a tensor in a safetensors header.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct TensorInfo {
    pub dtype: String,
    pub shape: Vec<i64>,
}

/// Reads only the header of a safetensors file: tensor name → dtype and shape.
pub fn read_header(path: &Path) -> Result<BTreeMap<String, TensorInfo>, WeightsError> {
    let ps = path.display().to_string();
    let header_err = |msg: String| WeightsError::Header { path: ps.clone(), msg };
    let mut f = std::fs::File::open(path).map_err(|err| WeightsError::Io { path: ps.clone(), err })?;
    let file_len = f
        .metadata()
        .map_err(|err| WeightsError::Io { path: ps.clone(), err })?
        .len();
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(|source| WeightsError::HeaderRead {
        path: ps.clone(),
        what: "header length",
        source,
    })?;
    let n = u64::from_le_bytes(len);
    if n == 0 || n > file_len.saturating_sub(8) || n > 100_000_000 {
        return Err(header_err(format!(
            "header length {n} does not fit a file of {file_len} bytes"
        )));
    }
    let mut buf = vec![0u8; n as usize];
    f.read_exact(&mut buf).map_err(|source| WeightsError::HeaderRead {
        path: ps.clone(),
        what: "header",
        source,
    })?;
    let json = |what: String, source| WeightsError::HeaderJson {
        path: ps.clone(),
        what,
        source,
    };
    let raw: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(&buf).map_err(|e| json("header is not JSON".into(), e))?;
    raw.into_iter()
        .filter(|(k, _)| k != "__metadata__")
        .map(|(k, v)| {
            let info: TensorInfo = serde_json::from_value(v).map_err(|e| json(format!("tensor {k}"), e))?;
            Ok((k, info))
        })
        .collect()
}

/// Checks a weights file's tensors against the variables of `vs`: every variable present with
/// the same shape, no extra tensor, float dtypes only. `config` names the config in messages.
pub(super) fn check_tensors(vs: &VarStore, weights: &Path, config: &str) -> Result<(), WeightsError> {
    let header = read_header(weights)?;
    let path = weights.display().to_string();
    let vars = vs.variables();
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    for name in names {
        let expected = vars[name].size();
        match header.get(name) {
            None => {
                return Err(WeightsError::Missing {
                    path,
                    tensor: name.clone(),
                    config: config.to_string(),
                });
            }
            Some(info) if info.shape != expected => {
                return Err(WeightsError::Shape {
                    path,
                    tensor: name.clone(),
                    got: info.shape.clone(),
                    expected,
                    config: config.to_string(),
                });
            }
            Some(info) if !matches!(info.dtype.as_str(), "F32" | "F16" | "BF16" | "F64") => {
                return Err(WeightsError::Dtype {
                    path,
                    tensor: name.clone(),
                    dtype: info.dtype.clone(),
                });
            }
            Some(_) => {}
        }
    }
    if let Some(extra) = header.keys().find(|k| !vars.contains_key(*k)) {
        return Err(WeightsError::Unexpected {
            path,
            tensor: extra.clone(),
            config: config.to_string(),
        });
    }
    Ok(())
}

/// Loads checked weights into `vs` (values become fp32, whatever the file holds).
pub(super) fn load_into(vs: &mut VarStore, weights: &Path, config: &str) -> Result<(), WeightsError> {
    check_tensors(vs, weights, config)?;
    let path = weights.display().to_string();
    vs.load(weights).map_err(|err| WeightsError::Tch {
        path: path.clone(),
        err,
    })?;
    vs.float();
    if let Some((tensor, bad)) = first_non_finite(&vs.variables()) {
        return Err(WeightsError::NonFinite { path, tensor, bad });
    }
    Ok(())
}

/// The first tensor (by name) with a NaN or infinite value, and how many it has: weights that
/// would make every output NaN are refused at load time, not acted upon.
pub(super) fn first_non_finite(vars: &std::collections::HashMap<String, Tensor>) -> Option<(String, i64)> {
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    names.into_iter().find_map(|name| {
        let t = &vars[name];
        if !t.is_floating_point() {
            return None;
        }
        let bad = t.isfinite().logical_not().sum(tch::Kind::Int64).int64_value(&[]);
        (bad > 0).then(|| (name.clone(), bad))
    })
}

/// Saves `vs` as safetensors atomically (temporary file in the same folder, then rename).
pub fn save_atomic(vs: &VarStore, path: &Path) -> Result<(), WeightsError> {
    let ps = path.display().to_string();
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|err| WeightsError::Io {
        path: dir.display().to_string(),
        err,
    })?;
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{stem}.tmp{}.safetensors", std::process::id()));
    vs.save(&tmp).map_err(|err| WeightsError::Tch {
        path: tmp.display().to_string(),
        err,
    })?;
    std::fs::rename(&tmp, path).map_err(|err| WeightsError::Io { path: ps, err })
}

/// A model built from the config beside its weights, with the weights loaded (eval use).
pub struct LoadedModel {
    pub vs: VarStore,
    pub model: YoloSeg,
    pub config: SegModelConfig,
    pub paths: WeightsPath,
}

impl std::fmt::Debug for LoadedModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoadedModel")
            .field("config", &self.config)
            .field("paths", &self.paths)
            .finish()
    }
}

impl LoadedModel {
    /// Resolves `path` ([`WeightsPath::resolve`]), reads the config, builds the model on `device`,
    /// checks and loads the weights.
    pub fn load(path: &Path, device: Device) -> Result<Self, WeightsError> {
        let paths = WeightsPath::resolve(path)?;
        let config = load_model_config(&paths.config)?;
        let mut vs = VarStore::new(device);
        let model = YoloSeg::new(&vs.root(), &config);
        load_into(&mut vs, &paths.weights, &paths.config.display().to_string())?;
        vs.freeze();
        Ok(Self {
            vs,
            model,
            config,
            paths,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_lists_tensors_and_mismatch_names_the_tensor() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SegModelConfig::n(3).with_imgsz(64);
        let vs = VarStore::new(Device::Cpu);
        let _m = YoloSeg::new(&vs.root(), &cfg);
        let w = dir.path().join("m.safetensors");
        save_atomic(&vs, &w).unwrap();
        let header = read_header(&w).unwrap();
        assert_eq!(header["model.0.conv.weight"].shape, vec![16, 3, 3, 3]);
        assert_eq!(header.len(), vs.variables().len());
        check_tensors(&vs, &w, "m.toml").unwrap();

        let other = VarStore::new(Device::Cpu);
        let _m2 = YoloSeg::new(&other.root(), &SegModelConfig::n(5).with_imgsz(64));
        let err = check_tensors(&other, &w, "m.toml").unwrap_err().to_string();
        assert!(err.contains("model.23.cv3.0.2") && err.contains("[5"), "{err}");
    }

    #[test]
    fn resolve_and_config_beside() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            WeightsPath::resolve(dir.path()),
            Err(WeightsError::EmptyRun { .. })
        ));
        let w = dir.path().join("best.safetensors");
        std::fs::write(&w, b"x").unwrap();
        assert!(matches!(
            WeightsPath::resolve(dir.path()),
            Err(WeightsError::NoConfig { .. })
        ));
        std::fs::write(
            dir.path().join("best.toml"),
            "seed = 1\n[model]\nscale = \"n\"\nnum_classes = 7\nimgsz = 256\n",
        )
        .unwrap();
        let p = WeightsPath::resolve(dir.path()).unwrap();
        assert_eq!(p.weights, w);
        assert_eq!(load_model_config(&p.config).unwrap(), SegModelConfig::n(7));
        let bare = dir.path().join("bare.json");
        std::fs::write(&bare, r#"{"scale": "s", "num_classes": 2, "imgsz": 128}"#).unwrap();
        assert_eq!(load_model_config(&bare).unwrap(), SegModelConfig::s(2).with_imgsz(128));
        assert!(read_header(&w).is_err(), "a 1-byte file is no safetensors");
    }
}
