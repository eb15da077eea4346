//! Checkpoints: what a restarted model trainer resumes from.
//!
//! A checkpoint directory holds three files, each replaced atomically (temp file, fsync,
//! rename, fsync of the directory), so that a crash leaves the old or the new file, never half
//! of one:
//!
//! - `model-trainer.safetensors`: [`ModelTrainer::checkpoint_bytes`] (model, statistics, Adam
//!   state, RNG, update count);
//! - `value-trainer.safetensors`: [`ValueTrainer::checkpoint_bytes`], when the value is trained;
//! - `state.json`: [`State`], rewritten at every publication, so that a restarted trainer never
//!   reuses a snapshot version it already published (watchers must never see a version twice).
//!
//! The two trainer files are written one after the other, not as one transaction: after a crash
//! between them the value may be one checkpoint older than the model. They are independent
//! fits, so that costs at most `checkpoint_every` value updates.

use std::path::{Path, PathBuf};

use candle_core::DType;
use mscv_algo::AlgoConfig;
use mscv_algo::model::ModelTrainer;
use mscv_algo::value::ValueTrainer;
use serde::{Deserialize, Serialize};

use crate::error::Error;

const MODEL_FILE: &str = "model-trainer.safetensors";
const VALUE_FILE: &str = "value-trainer.safetensors";
const STATE_FILE: &str = "state.json";

/// The small part of the trainer's state that is not in the trainers' own files.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct State {
    /// The newest snapshot version this trainer published.
    pub snapshot_version: u64,
    /// Drawn at random by the first start and kept by every resume: the learner follows a
    /// trainer of another incarnation even when it counts from 1 again (lost checkpoints), and
    /// skips this one's old versions. 0: a state written before incarnations (a new one is
    /// drawn).
    #[serde(default)]
    pub incarnation: u64,
}

/// What a checkpoint directory held at start.
#[derive(Debug, Default)]
pub struct Resumed {
    pub model: Option<ModelTrainer>,
    pub value: Option<ValueTrainer>,
    pub state: State,
}

/// A checkpoint directory.
#[derive(Debug, Clone)]
pub struct CheckpointDir {
    dir: PathBuf,
}

/// Writes `bytes` to `path` atomically and durably ([`mscv_types::durable::write_atomic`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    mscv_types::durable::write_atomic(path, bytes).map_err(|e| Error::io(path, e))
}

fn read_if_present(path: &Path) -> Result<Option<Vec<u8>>, Error> {
    match std::fs::read(path) {
        Ok(b) => Ok(Some(b)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(path, e)),
    }
}

impl CheckpointDir {
    /// Creates the directory if needed.
    pub fn open(dir: &Path) -> Result<Self, Error> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        Ok(CheckpointDir { dir: dir.into() })
    }

    pub fn path(&self) -> &Path {
        &self.dir
    }

    /// Whatever the directory holds. A file that exists but does not decode is an error, not a
    /// silent fresh start: an operator should decide whether to delete it.
    pub fn load(&self, algo: &AlgoConfig, dtype: DType) -> Result<Resumed, Error> {
        let bad = |path: PathBuf, e: &dyn std::fmt::Display| Error::Checkpoint {
            path,
            reason: e.to_string(),
        };
        let mut out = Resumed::default();
        let p = self.dir.join(MODEL_FILE);
        if let Some(b) = read_if_present(&p)? {
            out.model =
                Some(ModelTrainer::from_checkpoint(algo, &b, dtype).map_err(|e| bad(p, &e))?);
        }
        let p = self.dir.join(VALUE_FILE);
        if let Some(b) = read_if_present(&p)? {
            out.value =
                Some(ValueTrainer::from_checkpoint(algo, &b, dtype).map_err(|e| bad(p, &e))?);
        }
        let p = self.dir.join(STATE_FILE);
        if let Some(b) = read_if_present(&p)? {
            out.state = serde_json::from_slice(&b).map_err(|e| bad(p, &e))?;
        }
        Ok(out)
    }

    /// Writes both trainers, then the state.
    pub fn save(
        &self,
        model: &ModelTrainer,
        value: Option<&ValueTrainer>,
        state: State,
    ) -> Result<(), Error> {
        write_atomic(&self.dir.join(MODEL_FILE), &model.checkpoint_bytes()?)?;
        if let Some(v) = value {
            write_atomic(&self.dir.join(VALUE_FILE), &v.checkpoint_bytes()?)?;
        }
        self.save_state(state)
    }

    pub fn save_state(&self, state: State) -> Result<(), Error> {
        let bytes = serde_json::to_vec(&state).expect("a struct of integers serializes");
        write_atomic(&self.dir.join(STATE_FILE), &bytes)
    }
}
