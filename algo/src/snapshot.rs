//! Safetensors encoding of every snapshot and checkpoint.
//!
//! One file format for all: safetensors with a string metadata map. Metadata holds
//! `mscv.kind` (what the file is), `mscv.format` (this layout's version), the snapshot version,
//! network sizes and activations, normalizer flags and a checksum (FNV-1a 64 over metadata and
//! tensor bytes) so that a flipped bit is a [`AlgoError::CorruptSnapshot`], not a silently
//! different network. Weights are f32; normalizer statistics and optimizer moments are f64.
//!
//! Tensor names: `<net>.<layer>.weight` (`[in, out]`), `<net>.<layer>.bias`, `log_std`,
//! `<norm>.mean`, `<norm>.var`, `<norm>.count`, `adam.m.<i>`, `adam.v.<i>`.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::DType;
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::adam::Adam;
use crate::config::AlgoConfig;
use crate::error::{AlgoError, Result};
use crate::model::{DynamicsModel, ModelSnapshot, ModelTrainer};
use crate::nets::{Activation, MlpWeights};
use crate::normalizer::RunningNorm;
use crate::policy::PolicySnapshot;
use crate::value::{ValueFunction, ValueSnapshot, ValueTrainer};

const FORMAT: &str = "1";

#[derive(Debug, Clone)]
enum Entry {
    F32(Vec<usize>, Vec<f32>),
    F64(Vec<usize>, Vec<f64>),
}

impl Entry {
    fn bytes(&self) -> Vec<u8> {
        match self {
            Entry::F32(_, v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Entry::F64(_, v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
}

/// A named set of tensors plus string metadata, checksummed.
#[derive(Debug, Clone, Default)]
pub(crate) struct Archive {
    meta: BTreeMap<String, String>,
    tensors: BTreeMap<String, Entry>,
}

fn fnv1a(hash: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *hash ^= b as u64;
        *hash = hash.wrapping_mul(0x100_0000_01b3);
    }
}

fn corrupt(msg: impl Into<String>) -> AlgoError {
    AlgoError::CorruptSnapshot(msg.into())
}

fn mismatch(msg: impl Into<String>) -> AlgoError {
    AlgoError::SnapshotMismatch(msg.into())
}

impl Archive {
    fn new(kind: &str) -> Self {
        let mut a = Archive::default();
        a.meta.insert("mscv.kind".into(), kind.into());
        a.meta.insert("mscv.format".into(), FORMAT.into());
        a
    }

    fn checksum(&self) -> u64 {
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        for (k, v) in &self.meta {
            if k != "mscv.checksum" {
                fnv1a(&mut h, k.as_bytes());
                fnv1a(&mut h, v.as_bytes());
            }
        }
        for (k, e) in &self.tensors {
            fnv1a(&mut h, k.as_bytes());
            fnv1a(&mut h, &e.bytes());
        }
        h
    }

    fn set(&mut self, key: &str, value: impl ToString) {
        self.meta.insert(key.into(), value.to_string());
    }

    fn get(&self, key: &str) -> Result<&str> {
        self.meta
            .get(key)
            .map(|s| s.as_str())
            .ok_or_else(|| mismatch(format!("missing metadata {key}")))
    }

    fn parse<T: std::str::FromStr>(&self, key: &str) -> Result<T> {
        self.get(key)?
            .parse()
            .map_err(|_| mismatch(format!("bad metadata {key}")))
    }

    fn put_f32(&mut self, name: &str, shape: Vec<usize>, data: Vec<f32>) {
        self.tensors.insert(name.into(), Entry::F32(shape, data));
    }

    fn put_f64(&mut self, name: &str, shape: Vec<usize>, data: Vec<f64>) {
        self.tensors.insert(name.into(), Entry::F64(shape, data));
    }

    fn f32(&self, name: &str, len: usize) -> Result<Vec<f32>> {
        match self.tensors.get(name) {
            Some(Entry::F32(_, v)) if v.len() == len => Ok(v.clone()),
            Some(_) => Err(mismatch(format!(
                "tensor {name} has the wrong dtype or size"
            ))),
            None => Err(mismatch(format!("missing tensor {name}"))),
        }
    }

    fn f64(&self, name: &str, len: usize) -> Result<Vec<f64>> {
        match self.tensors.get(name) {
            Some(Entry::F64(_, v)) if v.len() == len => Ok(v.clone()),
            Some(_) => Err(mismatch(format!(
                "tensor {name} has the wrong dtype or size"
            ))),
            None => Err(mismatch(format!("missing tensor {name}"))),
        }
    }

    fn put_mlp(&mut self, prefix: &str, w: &MlpWeights) {
        let sizes: Vec<String> = w.sizes.iter().map(|s| s.to_string()).collect();
        self.set(&format!("{prefix}.sizes"), sizes.join(","));
        self.set(&format!("{prefix}.activation"), w.activation.name());
        for l in 0..w.weights.len() {
            let (i, o) = (w.sizes[l], w.sizes[l + 1]);
            self.put_f32(
                &format!("{prefix}.{l}.weight"),
                vec![i, o],
                w.weights[l].clone(),
            );
            self.put_f32(&format!("{prefix}.{l}.bias"), vec![o], w.biases[l].clone());
        }
    }

    fn mlp(&self, prefix: &str) -> Result<MlpWeights> {
        let sizes: Vec<usize> = self
            .get(&format!("{prefix}.sizes"))?
            .split(',')
            .map(|s| s.parse())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| mismatch(format!("bad {prefix}.sizes")))?;
        if sizes.len() < 2 || sizes.contains(&0) {
            return Err(mismatch(format!("bad {prefix}.sizes")));
        }
        let activation = Activation::from_name(self.get(&format!("{prefix}.activation"))?)
            .ok_or_else(|| mismatch(format!("unknown {prefix}.activation")))?;
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        for l in 0..sizes.len() - 1 {
            let (i, o) = (sizes[l], sizes[l + 1]);
            weights.push(self.f32(&format!("{prefix}.{l}.weight"), i * o)?);
            biases.push(self.f32(&format!("{prefix}.{l}.bias"), o)?);
        }
        let w = MlpWeights {
            sizes,
            activation,
            weights,
            biases,
        };
        w.check()?;
        Ok(w)
    }

    fn put_norm(&mut self, prefix: &str, n: &RunningNorm) {
        self.set(&format!("{prefix}.enabled"), n.enabled);
        self.set(&format!("{prefix}.clip"), n.clip);
        let d = n.dim();
        self.put_f64(&format!("{prefix}.mean"), vec![d], n.mean().to_vec());
        self.put_f64(&format!("{prefix}.var"), vec![d], n.var().to_vec());
        self.put_f64(&format!("{prefix}.count"), vec![1], vec![n.count()]);
    }

    fn norm(&self, prefix: &str, dim: usize) -> Result<RunningNorm> {
        RunningNorm::from_parts(
            self.parse(&format!("{prefix}.enabled"))?,
            self.parse(&format!("{prefix}.clip"))?,
            self.f64(&format!("{prefix}.count"), 1)?[0],
            self.f64(&format!("{prefix}.mean"), dim)?,
            self.f64(&format!("{prefix}.var"), dim)?,
        )
    }

    fn put_adam(&mut self, adam: &Adam) {
        self.set("adam.step", adam.step);
        let parts = adam.split();
        self.set("adam.tensors", parts.len());
        for (i, (m, v)) in parts.into_iter().enumerate() {
            self.put_f64(&format!("adam.m.{i}"), vec![m.len()], m);
            self.put_f64(&format!("adam.v.{i}"), vec![v.len()], v);
        }
    }

    fn adam_into(&self, adam: &mut Adam) -> Result<()> {
        let lens = adam.segments().to_vec();
        if self.parse::<usize>("adam.tensors")? != lens.len() {
            return Err(mismatch(
                "optimizer state has a different number of tensors",
            ));
        }
        for (i, &len) in lens.iter().enumerate() {
            let m = self.f64(&format!("adam.m.{i}"), len)?;
            let v = self.f64(&format!("adam.v.{i}"), len)?;
            adam.set_segment(i, &m, &v);
        }
        adam.step = self.parse("adam.step")?;
        Ok(())
    }

    fn put_rng(&mut self, rng: &ChaCha8Rng) {
        let seed: String = rng.get_seed().iter().map(|b| format!("{b:02x}")).collect();
        self.set("rng.seed", seed);
        self.set("rng.stream", rng.get_stream());
        self.set("rng.word_pos", rng.get_word_pos());
    }

    fn rng(&self) -> Result<ChaCha8Rng> {
        use rand::SeedableRng;
        let hex = self.get("rng.seed")?;
        let mut seed = [0u8; 32];
        // 64 bytes of ASCII hex digits: byte offsets are then character boundaries, which a
        // crafted string of multi-byte characters would not give
        if hex.len() != 64 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(mismatch("bad rng.seed"));
        }
        for (i, s) in seed.iter_mut().enumerate() {
            *s = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16)
                .map_err(|_| mismatch("bad rng.seed"))?;
        }
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(self.parse("rng.stream")?);
        rng.set_word_pos(self.parse("rng.word_pos")?);
        Ok(rng)
    }

    fn encode(mut self) -> Vec<u8> {
        let sum = self.checksum();
        self.set("mscv.checksum", format!("{sum:016x}"));
        let bytes: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = self
            .tensors
            .iter()
            .map(|(k, e)| {
                let (dt, shape) = match e {
                    Entry::F32(s, _) => (Dtype::F32, s.clone()),
                    Entry::F64(s, _) => (Dtype::F64, s.clone()),
                };
                (k.clone(), dt, shape, e.bytes())
            })
            .collect();
        let views = bytes.iter().map(|(k, dt, shape, b)| {
            (
                k.as_str(),
                TensorView::new(*dt, shape.clone(), b)
                    .expect("sizes are consistent by construction"),
            )
        });
        let meta: HashMap<String, String> = self.meta.into_iter().collect();
        safetensors::serialize(views, Some(meta))
            .expect("serializing in-memory tensors cannot fail")
    }

    fn decode(bytes: &[u8], kind: &str) -> Result<Self> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(format!("{e:?}")))?;
        let (_, header) =
            SafeTensors::read_metadata(bytes).map_err(|e| corrupt(format!("{e:?}")))?;
        let mut a = Archive::default();
        if let Some(meta) = header.metadata() {
            a.meta = meta.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        }
        for (name, view) in st.tensors() {
            let shape = view.shape().to_vec();
            let data = view.data();
            let e = match view.dtype() {
                Dtype::F32 => Entry::F32(
                    shape,
                    data.chunks_exact(4)
                        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                ),
                Dtype::F64 => Entry::F64(
                    shape,
                    data.chunks_exact(8)
                        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                ),
                other => return Err(mismatch(format!("tensor {name} has dtype {other:?}"))),
            };
            a.tensors.insert(name, e);
        }
        let stored = a.get("mscv.checksum").map_err(|_| corrupt("no checksum"))?;
        if stored != format!("{:016x}", a.checksum()) {
            return Err(corrupt("checksum mismatch"));
        }
        let got = a.get("mscv.kind")?;
        if got != kind {
            return Err(mismatch(format!("expected a {kind} snapshot, got {got}")));
        }
        if a.get("mscv.format")? != FORMAT {
            return Err(mismatch(format!(
                "unsupported format {}",
                a.get("mscv.format")?
            )));
        }
        Ok(a)
    }
}

/// A restored network must have the shape the configuration asks for.
fn check_hidden(
    w: &MlpWeights,
    hidden: &[usize],
    activation: Activation,
    what: &str,
) -> Result<()> {
    let got = &w.sizes[1..w.sizes.len() - 1];
    if got != hidden || (w.sizes.len() > 2 && w.activation != activation) {
        return Err(mismatch(format!(
            "{what} has hidden {got:?} {}, the config asks for {hidden:?} {}",
            w.activation.name(),
            activation.name()
        )));
    }
    Ok(())
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(mscv_types::durable::write_atomic(path, bytes)?)
}

fn policy_into(a: &mut Archive, s: &PolicySnapshot) {
    a.set("version", s.version);
    a.put_mlp("mu", &s.mu);
    a.put_f32("log_std", vec![s.log_std.len()], s.log_std.clone());
    a.put_norm("obs_norm", &s.obs_norm);
}

fn policy_from(a: &Archive) -> Result<PolicySnapshot> {
    let mu = a.mlp("mu")?;
    let s = PolicySnapshot {
        version: a.parse("version")?,
        log_std: a.f32("log_std", mu.output_dim())?,
        obs_norm: a.norm("obs_norm", mu.input_dim())?,
        mu,
    };
    s.check()?;
    Ok(s)
}

/// The four ways in and out of a file for a snapshot kind: bytes (what crosses a process),
/// and a file written atomically. One definition, since the kinds differ only in their
/// archive's name and fields.
macro_rules! snapshot_io {
    ($name:ty, $kind:literal, $into:ident, $from:ident) => {
        impl $name {
            pub fn to_bytes(&self) -> Vec<u8> {
                let mut a = Archive::new($kind);
                $into(&mut a, self);
                a.encode()
            }

            pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
                $from(&Archive::decode(bytes, $kind)?)
            }

            pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
                write(path.as_ref(), &self.to_bytes())
            }

            pub fn load(path: impl AsRef<Path>) -> Result<Self> {
                Self::from_bytes(&std::fs::read(path)?)
            }
        }
    };
}

snapshot_io!(PolicySnapshot, "policy", policy_into, policy_from);

fn value_into(a: &mut Archive, s: &ValueSnapshot) {
    a.set("version", s.version);
    a.put_mlp("net", &s.net);
    a.put_mlp("target", &s.target);
    a.put_norm("obs_norm", &s.obs_norm);
    a.put_norm("ret_norm", &s.ret_norm);
}

fn value_from(a: &Archive) -> Result<ValueSnapshot> {
    let net = a.mlp("net")?;
    let s = ValueSnapshot {
        version: a.parse("version")?,
        target: a.mlp("target")?,
        obs_norm: a.norm("obs_norm", net.input_dim())?,
        ret_norm: a.norm("ret_norm", 1)?,
        net,
    };
    s.check()?;
    Ok(s)
}

snapshot_io!(ValueSnapshot, "value", value_into, value_from);

fn model_into(a: &mut Archive, s: &ModelSnapshot) {
    a.set("version", s.version);
    a.put_mlp("delta", &s.delta);
    a.put_mlp("reward", &s.reward);
    a.put_norm("obs_norm", &s.obs_norm);
    a.put_norm("delta_norm", &s.delta_norm);
}

fn model_from(a: &Archive) -> Result<ModelSnapshot> {
    let delta = a.mlp("delta")?;
    let n = delta.output_dim();
    let s = ModelSnapshot {
        version: a.parse("version")?,
        reward: a.mlp("reward")?,
        obs_norm: a.norm("obs_norm", n)?,
        delta_norm: a.norm("delta_norm", n)?,
        delta,
    };
    s.check()?;
    Ok(s)
}

snapshot_io!(ModelSnapshot, "model", model_into, model_from);

impl ValueTrainer {
    /// Everything needed to resume: value net, target, statistics, Adam state, RNG.
    pub fn checkpoint_bytes(&self) -> Result<Vec<u8>> {
        let mut a = Archive::new("value-trainer");
        value_into(&mut a, &self.value().snapshot(self.updates)?);
        a.put_adam(self.adam());
        a.put_rng(self.rng_state());
        Ok(a.encode())
    }

    /// Resumes from [`ValueTrainer::checkpoint_bytes`] with the hyperparameters of `cfg`.
    pub fn from_checkpoint(cfg: &AlgoConfig, bytes: &[u8], dtype: DType) -> Result<Self> {
        let a = Archive::decode(bytes, "value-trainer")?;
        let snap = value_from(&a)?;
        check_hidden(
            &snap.net,
            &cfg.value.hidden,
            cfg.value.activation,
            "value net",
        )?;
        let mut t = ValueTrainer::from_value(cfg, ValueFunction::from_snapshot(&snap, dtype)?, 0)?;
        t.updates = snap.version;
        let (_, adam, rng) = t.parts_mut();
        a.adam_into(adam)?;
        *rng = a.rng()?;
        Ok(t)
    }

    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        write(path.as_ref(), &self.checkpoint_bytes()?)
    }

    pub fn load(cfg: &AlgoConfig, path: impl AsRef<Path>, dtype: DType) -> Result<Self> {
        Self::from_checkpoint(cfg, &std::fs::read(path)?, dtype)
    }
}

impl ModelTrainer {
    /// Everything needed to resume: model, statistics, Adam state, RNG.
    pub fn checkpoint_bytes(&self) -> Result<Vec<u8>> {
        let mut a = Archive::new("model-trainer");
        model_into(&mut a, &self.model().snapshot(self.updates)?);
        a.put_adam(self.adam());
        a.put_rng(self.rng_state());
        Ok(a.encode())
    }

    /// Resumes from [`ModelTrainer::checkpoint_bytes`] with the hyperparameters of `cfg`.
    pub fn from_checkpoint(cfg: &AlgoConfig, bytes: &[u8], dtype: DType) -> Result<Self> {
        let a = Archive::decode(bytes, "model-trainer")?;
        let snap = model_from(&a)?;
        check_hidden(
            &snap.delta,
            &cfg.model.hidden,
            cfg.model.activation,
            "model delta net",
        )?;
        check_hidden(
            &snap.reward,
            &cfg.model.hidden,
            cfg.model.activation,
            "model reward head",
        )?;
        let mut t = ModelTrainer::from_model(cfg, DynamicsModel::from_snapshot(&snap, dtype)?, 0)?;
        t.updates = snap.version;
        let (_, adam, rng) = t.parts_mut();
        a.adam_into(adam)?;
        *rng = a.rng()?;
        Ok(t)
    }

    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        write(path.as_ref(), &self.checkpoint_bytes()?)
    }

    pub fn load(cfg: &AlgoConfig, path: impl AsRef<Path>, dtype: DType) -> Result<Self> {
        Self::from_checkpoint(cfg, &std::fs::read(path)?, dtype)
    }
}

/// Policy snapshot plus the learner's RNG: what a learner checkpoint holds.
pub(crate) fn encode_learner(policy: &PolicySnapshot, rng: &ChaCha8Rng) -> Vec<u8> {
    let mut a = Archive::new("learner");
    policy_into(&mut a, policy);
    a.put_rng(rng);
    a.encode()
}

pub(crate) fn decode_learner(
    bytes: &[u8],
    cfg: &AlgoConfig,
) -> Result<(PolicySnapshot, ChaCha8Rng)> {
    let a = Archive::decode(bytes, "learner")?;
    let snap = policy_from(&a)?;
    check_hidden(
        &snap.mu,
        &cfg.policy.hidden,
        cfg.policy.activation,
        "policy",
    )?;
    Ok((snap, a.rng()?))
}

pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    write(path, bytes)
}
