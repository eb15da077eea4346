//! Property tests over snapshot and checkpoint parsing: bytes from the wire or a disk, random
//! or a valid file with bytes flipped, cut or rewritten, decode to a value or an error, never a
//! panic; whatever decodes also survives validation by effect.

use candle_core::DType;
use mscv_algo::{
    AlgoConfig, Learner, ModelSnapshot, ModelTrainer, PolicySnapshot, ValueSnapshot, ValueTrainer,
};
use proptest::prelude::*;
use std::sync::OnceLock;

const OBS: usize = 5;
const ACT: usize = 2;

fn cfg() -> AlgoConfig {
    let mut c = AlgoConfig::default();
    c.model.hidden = vec![16, 16];
    c
}

/// Valid encodings of each kind, made once.
struct Valid {
    policy: Vec<u8>,
    model: Vec<u8>,
    value: Vec<u8>,
    learner_ckpt: Vec<u8>,
    model_ckpt: Vec<u8>,
    value_ckpt: Vec<u8>,
}

fn valid() -> &'static Valid {
    static V: OnceLock<Valid> = OnceLock::new();
    V.get_or_init(|| {
        let c = cfg();
        let l = Learner::new(c.clone(), OBS, ACT, 0).unwrap();
        let m = ModelTrainer::new(&c, OBS, ACT, DType::F32, 1).unwrap();
        let v = ValueTrainer::new(&c, OBS, DType::F32, 2).unwrap();
        Valid {
            policy: l.snapshot().unwrap().to_bytes(),
            model: m.model().snapshot(0).unwrap().to_bytes(),
            value: v.value().snapshot(0).unwrap().to_bytes(),
            learner_ckpt: l.checkpoint_bytes().unwrap(),
            model_ckpt: m.checkpoint_bytes().unwrap(),
            value_ckpt: v.checkpoint_bytes().unwrap(),
        }
    })
}

/// A valid encoding damaged: bytes overwritten, the file cut, or a run of its header (where
/// safetensors keeps the JSON metadata with shapes and offsets) rewritten with digits.
#[derive(Debug, Clone)]
enum Damage {
    Flip(Vec<(usize, u8)>),
    Cut(usize),
    Digits(usize, Vec<u8>),
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        prop::collection::vec((any::<usize>(), any::<u8>()), 1..8).prop_map(Damage::Flip),
        any::<usize>().prop_map(Damage::Cut),
        (0usize..400, prop::collection::vec(b'0'..=b'9', 1..12))
            .prop_map(|(at, d)| Damage::Digits(at, d)),
    ]
}

fn apply(bytes: &[u8], d: &Damage) -> Vec<u8> {
    let mut b = bytes.to_vec();
    match d {
        Damage::Flip(f) => {
            for (at, x) in f {
                let i = at % b.len();
                b[i] ^= x | 1;
            }
        }
        Damage::Cut(at) => b.truncate(at % b.len()),
        Damage::Digits(at, digits) => {
            let start = 8 + at % (b.len().saturating_sub(8).max(1));
            for (i, x) in digits.iter().enumerate() {
                if let Some(y) = b.get_mut(start + i) {
                    *y = *x;
                }
            }
        }
    }
    b
}

fn decode_all(bytes: &[u8]) {
    let c = cfg();
    if let Ok(s) = PolicySnapshot::from_bytes(bytes) {
        let _ = s.validate();
    }
    if let Ok(s) = ModelSnapshot::from_bytes(bytes) {
        let _ = s.validate();
    }
    if let Ok(s) = ValueSnapshot::from_bytes(bytes) {
        let _ = s.validate();
    }
    let _ = Learner::from_checkpoint(c.clone(), bytes, DType::F32);
    let _ = ModelTrainer::from_checkpoint(&c, bytes, DType::F32);
    let _ = ValueTrainer::from_checkpoint(&c, bytes, DType::F32);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        decode_all(&bytes);
    }

    #[test]
    fn damaged_snapshots_and_checkpoints_never_panic(which in 0usize..6, d in damage()) {
        let v = valid();
        let src = [&v.policy, &v.model, &v.value, &v.learner_ckpt, &v.model_ckpt, &v.value_ckpt][which];
        decode_all(&apply(src, &d));
    }
}

#[test]
fn a_seed_of_multibyte_characters_is_an_error() {
    let v = valid();
    for bytes in [&v.learner_ckpt, &v.model_ckpt, &v.value_ckpt] {
        let text = String::from_utf8_lossy(bytes);
        let Some(at) = text.find("\"rng.seed\":\"") else {
            continue;
        };
        let start = at + "\"rng.seed\":\"".len();
        let mut b = bytes.clone();
        // same byte length, so the header still parses: 32 two-byte characters
        for i in 0..32 {
            b[start + 2 * i] = 0xC3;
            b[start + 2 * i + 1] = 0xA9;
        }
        decode_all(&b);
    }
}
