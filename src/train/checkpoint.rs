//! The training checkpoint in `OUT/checkpoint/`: the parameters and Adam's two moment vectors
//! as little-endian f32 files, and `state.json` (steps, loss history, Adam's step count, and
//! the fingerprint of the data and options it is valid for). Written at every epoch's end,
//! each file whole and renamed into place, the state last, so a checkpoint is never read with
//! weights from another step than the one it names.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::dataset::Dataset;
use super::{EpochRecord, TrainError, TrainOptions, publish};

const PARAMS: &str = "params.f32";
const MOMENT1: &str = "adam_m.f32";
const MOMENT2: &str = "adam_v.f32";
const STATE: &str = "state.json";

/// What `state.json` keeps beside the vectors.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    pub fingerprint: Fingerprint,
    pub epochs: Vec<EpochRecord>,
    pub step_loss: Vec<f64>,
    pub step: u64,
}

/// The data and options a checkpoint is only valid for.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Fingerprint {
    pub manifests: Vec<String>,
    pub real_only: bool,
    pub batch: usize,
    pub input_size: u32,
    pub seed: u64,
    pub learning_rate: f64,
    pub val_fraction: f64,
    /// `--augment-images`; absent in checkpoints made before it existed (none had it).
    #[serde(default)]
    pub augment_images: bool,
}

impl Fingerprint {
    pub fn of(options: &TrainOptions, data: &Dataset) -> Fingerprint {
        Fingerprint {
            manifests: data
                .folders
                .iter()
                .map(|f| f.manifest_sha256.clone())
                .collect(),
            real_only: options.real_only,
            batch: options.batch,
            input_size: options.input_size,
            seed: options.seed,
            learning_rate: options.learning_rate,
            val_fraction: options.val_fraction,
            augment_images: options.augment_images,
        }
    }

    /// The first field that differs from `now`, as (flag, saved, now).
    fn difference(&self, now: &Fingerprint) -> Option<(&'static str, String, String)> {
        let pair =
            |a: &dyn std::fmt::Debug, b: &dyn std::fmt::Debug| (format!("{a:?}"), format!("{b:?}"));
        let fields: [(&'static str, bool, (String, String)); 8] = [
            (
                "--augment-images",
                self.augment_images != now.augment_images,
                pair(&self.augment_images, &now.augment_images),
            ),
            (
                "the shards (manifest SHA-256s)",
                self.manifests != now.manifests,
                pair(&self.manifests, &now.manifests),
            ),
            (
                "--real-only",
                self.real_only != now.real_only,
                pair(&self.real_only, &now.real_only),
            ),
            (
                "--batch",
                self.batch != now.batch,
                pair(&self.batch, &now.batch),
            ),
            (
                "--input-size",
                self.input_size != now.input_size,
                pair(&self.input_size, &now.input_size),
            ),
            ("--seed", self.seed != now.seed, pair(&self.seed, &now.seed)),
            (
                "--lr",
                self.learning_rate != now.learning_rate,
                pair(&self.learning_rate, &now.learning_rate),
            ),
            (
                "--val-fraction",
                self.val_fraction != now.val_fraction,
                pair(&self.val_fraction, &now.val_fraction),
            ),
        ];
        fields
            .into_iter()
            .find(|(_, differs, _)| *differs)
            .map(|(name, _, (saved, now))| (name, saved, now))
    }
}

/// Parameters and optimiser moments.
pub struct Vectors {
    pub params: Vec<f32>,
    pub moment1: Vec<f32>,
    pub moment2: Vec<f32>,
}

fn to_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn read_vector(path: &Path, len: usize) -> Result<Vec<f32>, TrainError> {
    let bytes = std::fs::read(path).map_err(|source| TrainError::Io {
        action: "read",
        path: path.to_path_buf(),
        source,
    })?;
    if bytes.len() != 4 * len {
        return Err(TrainError::Checkpoint {
            path: path.to_path_buf(),
            detail: format!(
                "{} bytes, expected {} ({len} float32 values for this network)",
                bytes.len(),
                4 * len
            ),
        });
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

pub fn save(dir: &Path, vectors: &Vectors, state: &CheckpointState) -> Result<(), TrainError> {
    std::fs::create_dir_all(dir).map_err(|source| TrainError::Io {
        action: "create",
        path: dir.to_path_buf(),
        source,
    })?;
    for (name, values) in [
        (PARAMS, &vectors.params),
        (MOMENT1, &vectors.moment1),
        (MOMENT2, &vectors.moment2),
    ] {
        publish(&dir.join(name), &to_bytes(values))?;
    }
    let path = dir.join(STATE);
    // Invariant: the state is plain data.
    let json = serde_json::to_vec(state).expect("serialisable state");
    publish(&path, &json)
}

/// Loads a checkpoint made with `fingerprint`'s data and options for a network of
/// `parameters` values.
pub fn load(
    dir: &Path,
    fingerprint: &Fingerprint,
    parameters: usize,
) -> Result<(Vectors, CheckpointState), TrainError> {
    let state_path = dir.join(STATE);
    let bytes = match std::fs::read(&state_path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(TrainError::NoCheckpoint {
                path: dir.to_path_buf(),
            });
        }
        Err(source) => {
            return Err(TrainError::Io {
                action: "read",
                path: state_path,
                source,
            });
        }
    };
    let state: CheckpointState =
        serde_json::from_slice(&bytes).map_err(|e| TrainError::Checkpoint {
            path: state_path.clone(),
            detail: format!("not a checkpoint state: {e}"),
        })?;
    if let Some((field, saved, now)) = state.fingerprint.difference(fingerprint) {
        return Err(TrainError::ResumeMismatch {
            path: dir.to_path_buf(),
            field,
            saved,
            now,
        });
    }
    let vectors = Vectors {
        params: read_vector(&dir.join(PARAMS), parameters)?,
        moment1: read_vector(&dir.join(MOMENT1), parameters)?,
        moment2: read_vector(&dir.join(MOMENT2), parameters)?,
    };
    Ok((vectors, state))
}

/// The parameters alone (for loading a trained network).
pub fn load_params(dir: &Path, parameters: usize) -> Result<Vec<f32>, TrainError> {
    read_vector(&dir.join(PARAMS), parameters)
}
