//! Property tests over config parsing and a run directory's checkpoint state: any text is a
//! config or an error, any bytes in `state.json` or `LATEST` are a checkpoint or a skip.

use mscv_learner::TrainConfig;
use mscv_learner::checkpoint::{CheckpointError, Checkpoints};
use proptest::prelude::*;

const VALID: &str = r#"
env = "Hopper-v5"
algo = "mscv"
seed = 3
iterations = 20
batch_steps = 5000

[algorithm]
gamma = 0.995

[algorithm.mscv]
preset = "paper"
k_max = 2

[collect]
num_envs = 4
"#;

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn any_text_is_a_config_or_an_error(text in "\\PC{0,200}") {
        if let Ok(c) = TrainConfig::from_toml_str(&text) {
            let _ = c.validate();
        }
    }

    #[test]
    fn edited_configs_are_configs_or_errors(at in 0usize..VALID.len(), insert in "[ -~\n]{0,24}", cut in 0usize..8) {
        let mut text = VALID.to_string();
        let at = (0..=at).rev().find(|&i| text.is_char_boundary(i)).unwrap_or(0);
        let end = (at + cut).min(text.len());
        let end = (end..=text.len()).find(|&i| text.is_char_boundary(i)).unwrap_or(text.len());
        text.replace_range(at..end, &insert);
        if let Ok(c) = TrainConfig::from_toml_str(&text) {
            let _ = c.validate();
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn any_state_or_latest_bytes_are_a_checkpoint_or_a_clear_error(
        state in prop::collection::vec(any::<u8>(), 0..200),
        latest in prop::collection::vec(any::<u8>(), 0..40),
        name in "iter-[0-9]{1,8}|iter-x|[a-z]{1,6}",
    ) {
        let tmp = tempfile::tempdir().unwrap();
        let run = tmp.path();
        let dir = run.join("checkpoints").join(&name);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("state.json"), &state).unwrap();
        std::fs::write(run.join("checkpoints/LATEST"), &latest).unwrap();
        match Checkpoints::new(run).latest() {
            Ok(_) | Err(CheckpointError::None(_)) | Err(CheckpointError::NoneUsable { .. }) => {}
            Err(e) => prop_assert!(false, "unexpected error kind: {e}"),
        }
    }
}
