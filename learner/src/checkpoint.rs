//! Learner checkpoints: weights, optimizer state, version and seed in one safetensors file,
//! written atomically (temp file, fsync, rename), so a crash never leaves a torn checkpoint
//! and PyTorch can read the weights from it too.
//!
//! [`save_rotating`] keeps the last N (`A.safetensors` newest, then `A.1.safetensors`, ...);
//! [`load_newest_good`] resumes from the newest one that loads and reports the ones it
//! skipped. A checkpoint with a non-finite value is never written.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};
use skysep_sim::model::{NetSpec, VERSION_KEY, WeightsError};
use skysep_sim::policy::Ppoa2cWeights;
use tch::{Device, Tensor};

use crate::adam::Adam;
use crate::net::{Ppoa2cNet, tensor_to_vec};
use crate::ppo::{PpoConfig, Trainer};

const KIND_KEY: &str = "skysep.kind";
const KIND: &str = "learner-checkpoint/1";

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// File system error.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The path.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// The file is not a learner checkpoint.
    #[error("checkpoint {path}: {message}")]
    Format {
        /// The path.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// The trainer holds a non-finite value; it is not written.
    #[error("checkpoint {path}: `{tensor}` holds a non-finite value; not written")]
    NonFinite {
        /// The path.
        path: String,
        /// Which tensor.
        tensor: String,
    },
    /// Its weights are not a valid network.
    #[error("checkpoint {path}: {source}")]
    Weights {
        /// The path.
        path: String,
        /// The error.
        source: WeightsError,
    },
}

/// What a checkpoint holds besides tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    /// Policy version.
    pub version: u64,
    /// Network sizes.
    pub spec: NetSpec,
    /// Hyperparameters.
    pub cfg: PpoConfig,
    /// Shuffling seed.
    pub seed: u64,
    /// Free-form labels (fleet, config, ...), kept as given.
    pub labels: HashMap<String, String>,
}

fn bytes_of(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Writes `trainer` to `path` atomically, with `labels` in the metadata.
pub fn save(
    trainer: &Trainer,
    labels: &HashMap<String, String>,
    path: &Path,
) -> Result<(), CheckpointError> {
    let io = |source| CheckpointError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut floats: Vec<(String, Vec<usize>, Vec<f32>)> = trainer.net.export();
    let numel = trainer.net.numel() as usize;
    floats.push(("adam.m".into(), vec![numel], tensor_to_vec(&trainer.adam.m)));
    floats.push(("adam.v".into(), vec![numel], tensor_to_vec(&trainer.adam.v)));
    // The last line of defence: a checkpoint that would not load must not replace one that
    // does.
    if let Some((n, _, _)) = floats
        .iter()
        .find(|(_, _, d)| d.iter().any(|x| !x.is_finite()))
    {
        return Err(CheckpointError::NonFinite {
            path: path.display().to_string(),
            tensor: n.clone(),
        });
    }
    let tensors: Vec<(String, Vec<usize>, Vec<u8>)> = floats
        .into_iter()
        .map(|(n, s, d)| (n, s, bytes_of(&d)))
        .collect();
    let mut meta: HashMap<String, String> = labels
        .iter()
        .map(|(k, v)| (format!("label.{k}"), v.clone()))
        .collect();
    meta.insert(KIND_KEY.into(), KIND.into());
    meta.insert(VERSION_KEY.into(), trainer.version.to_string());
    meta.insert("adam.t".into(), trainer.adam.t.to_string());
    meta.insert("seed".into(), trainer.seed.to_string());
    meta.insert(
        "net_spec".into(),
        serde_json::to_string(&trainer.net.spec).unwrap_or_default(),
    );
    meta.insert(
        "ppo_config".into(),
        serde_json::to_string(&trainer.cfg).unwrap_or_default(),
    );
    let views = tensors
        .iter()
        .map(|(n, s, b)| {
            safetensors::tensor::TensorView::new(Dtype::F32, s.clone(), b).map(|v| (n.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| CheckpointError::Format {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
    let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| CheckpointError::Format {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    f.write_all(&bytes).map_err(io)?;
    f.sync_all().map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// The path of the `k`-th older checkpoint beside `path` (`k` = 0 is `path` itself):
/// `runs/A.safetensors` → `runs/A.1.safetensors`.
pub fn older(path: &Path, k: usize) -> PathBuf {
    if k == 0 {
        return path.to_path_buf();
    }
    let stem = path
        .file_stem()
        .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
    let name = match path.extension() {
        Some(ext) => format!("{stem}.{k}.{}", ext.to_string_lossy()),
        None => format!("{stem}.{k}"),
    };
    path.with_file_name(name)
}

/// [`save`], keeping the `keep` newest checkpoints: the one at `path` moves to
/// [`older`]`(path, 1)` and so on, the oldest beyond `keep` is removed. `keep` ≤ 1 is
/// [`save`] alone.
pub fn save_rotating(
    trainer: &Trainer,
    labels: &HashMap<String, String>,
    path: &Path,
    keep: usize,
) -> Result<(), CheckpointError> {
    // Written to a temp file first: a failed write rotates nothing.
    let fresh = path.with_extension("new.safetensors");
    save(trainer, labels, &fresh)?;
    let io = |p: &Path, source| CheckpointError::Io {
        path: p.display().to_string(),
        source,
    };
    for k in (1..keep.max(1)).rev() {
        let from = older(path, k - 1);
        if from.exists() {
            std::fs::rename(&from, older(path, k)).map_err(|e| io(&from, e))?;
        }
    }
    std::fs::rename(&fresh, path).map_err(|e| io(path, e))
}

/// The newest checkpoint among `path`, [`older`]`(path, 1)`, ... (up to `keep` of them) that
/// loads, with its path and, for each newer one that did not, why. `Ok(None)` when none
/// exists; an error when some exist and none loads.
#[allow(clippy::type_complexity)]
pub fn load_newest_good(
    path: &Path,
    keep: usize,
    device: Device,
) -> Result<Option<(Trainer, Checkpoint, PathBuf, Vec<CheckpointError>)>, Vec<CheckpointError>> {
    let mut skipped = Vec::new();
    for k in 0..keep.max(1) {
        let p = older(path, k);
        if !p.exists() {
            continue;
        }
        match load(&p, device) {
            Ok((t, c)) => return Ok(Some((t, c, p, skipped))),
            Err(e) => skipped.push(e),
        }
    }
    if skipped.is_empty() {
        Ok(None)
    } else {
        Err(skipped)
    }
}

/// Reads a checkpoint into a trainer on `device`.
pub fn load(path: &Path, device: Device) -> Result<(Trainer, Checkpoint), CheckpointError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io {
        path: p.clone(),
        source,
    })?;
    let fmt = |message: String| CheckpointError::Format {
        path: p.clone(),
        message,
    };
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| fmt(e.to_string()))?;
    let meta = header.metadata().clone().unwrap_or_default();
    if meta.get(KIND_KEY).map(String::as_str) != Some(KIND) {
        return Err(fmt(format!(
            "not a skysep learner checkpoint (missing {KIND_KEY} = {KIND})"
        )));
    }
    let get = |k: &str| {
        meta.get(k)
            .ok_or_else(|| fmt(format!("metadata lacks `{k}`")))
    };
    let version: u64 = get(VERSION_KEY)?
        .parse()
        .map_err(|e| fmt(format!("{VERSION_KEY}: {e}")))?;
    let t: i64 = get("adam.t")?
        .parse()
        .map_err(|e| fmt(format!("adam.t: {e}")))?;
    let seed: u64 = get("seed")?
        .parse()
        .map_err(|e| fmt(format!("seed: {e}")))?;
    let spec: NetSpec =
        serde_json::from_str(get("net_spec")?).map_err(|e| fmt(format!("net_spec: {e}")))?;
    let cfg: PpoConfig =
        serde_json::from_str(get("ppo_config")?).map_err(|e| fmt(format!("ppo_config: {e}")))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| fmt(e.to_string()))?;
    let read = |name: &str, want: &[usize]| -> Result<Vec<f32>, CheckpointError> {
        let v = st
            .tensor(name)
            .map_err(|_| fmt(format!("lacks tensor `{name}`")))?;
        if v.dtype() != Dtype::F32 || v.shape() != want {
            return Err(fmt(format!(
                "tensor `{name}` is {:?} {:?}, expected F32 {want:?}",
                v.dtype(),
                v.shape()
            )));
        }
        Ok(v.data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    };
    let mut tensors = Vec::new();
    for (name, shape) in spec.tensor_shapes() {
        let data = read(name, &shape)?;
        tensors.push((name.to_string(), shape, data));
    }
    // Same validation as weights from the network (finite values, consistent sizes).
    Ppoa2cWeights::from_tensors(&tensors, version).map_err(|source| CheckpointError::Weights {
        path: p.clone(),
        source,
    })?;
    let net = Ppoa2cNet::from_tensors(spec, &tensors, device);
    let numel = net.numel() as usize;
    let mut adam = Adam::new(net.numel(), cfg.lr, device);
    adam.m = Tensor::from_slice(&read("adam.m", &[numel])?).to_device(device);
    adam.v = Tensor::from_slice(&read("adam.v", &[numel])?).to_device(device);
    adam.t = t;
    let labels = meta
        .iter()
        .filter_map(|(k, v)| k.strip_prefix("label.").map(|k| (k.to_string(), v.clone())))
        .collect();
    Ok((
        Trainer {
            net,
            adam,
            cfg,
            version,
            seed,
            pending: Vec::new(),
        },
        Checkpoint {
            version,
            spec,
            cfg,
            seed,
            labels,
        },
    ))
}
