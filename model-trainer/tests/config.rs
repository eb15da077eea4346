//! The config as a process reads it: a TOML file, flags over it, errors that name the field.

mod common;

use std::path::PathBuf;

use clap::Parser;
use mscv_model_trainer::config::env_dims;
use mscv_model_trainer::{Args, Error};
use mscv_runtime::config_file::ConfigFileError;

/// `text` in a file of a directory named after `tag`, removed when the guard drops.
fn write(tag: &str, text: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = common::temp_dir(tag);
    let path = dir.path().join("model-trainer.toml");
    std::fs::write(&path, text).unwrap();
    (dir, path)
}

fn args(extra: &[&str]) -> Args {
    Args::try_parse_from(std::iter::once("model-trainer").chain(extra.iter().copied())).unwrap()
}

#[test]
fn a_bad_config_file_is_an_error_naming_the_field() {
    let cases = [
        ("unknown", "publish_evry = 10\n", "publish_evry"),
        ("nested", "[algorithm.value]\nw_maxx = 2.0\n", "w_maxx"),
        ("typed", "min_replay_steps = \"lots\"\n", "min_replay_steps"),
        (
            "range",
            "[algorithm.model]\nwindow = 0\n",
            "algorithm.model.window",
        ),
        ("env", "env = \"Hopper-v9\"\n", "env"),
    ];
    for (tag, text, field) in cases {
        let (_dir, path) = write(tag, text);
        let a = args(&["--config", path.to_str().unwrap()]);
        let err = a.resolve().unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains(field), "{tag}: {msg}");
        assert!(
            matches!(
                err,
                Error::ConfigFile(ConfigFileError::Parse { .. }) | Error::Config { .. }
            ),
            "{tag}: {err:?}"
        );
    }
    let missing = args(&["--config", "/nonexistent/model-trainer.toml"]);
    assert!(matches!(
        missing.resolve(),
        Err(Error::ConfigFile(ConfigFileError::Read { .. }))
    ));
}

#[test]
fn flags_override_the_file_and_the_file_overrides_defaults() {
    let (_dir, path) = write(
        "override",
        "seed = 3\npublish_every = 7\nlearner = \"10.0.0.1:50051\"\nlisten = \"0.0.0.0:6000\"\n[algorithm.model]\npretrain_steps = 11\n",
    );
    // beyond loopback without a token: refused unless running open is asked for
    let e = args(&["--config", path.to_str().unwrap()])
        .resolve()
        .unwrap_err()
        .to_string();
    assert!(e.contains("listen") && e.contains("token"), "{e}");
    let c = args(&[
        "--config",
        path.to_str().unwrap(),
        "--seed",
        "9",
        "--train-value",
        "false",
        "--allow-open",
    ])
    .resolve()
    .unwrap();
    assert!(c.allow_open);
    assert_eq!(c.seed, 9);
    assert_eq!(c.publish_every, 7);
    assert_eq!(c.learner, "10.0.0.1:50051");
    assert_eq!(c.algorithm.model.pretrain_steps, 11);
    assert!(!c.train_value);
    assert_eq!(c.replay, "127.0.0.1:50052");
    assert_eq!(c.listen.to_string(), "0.0.0.0:6000");
    let c = args(&[
        "--pretrain-steps",
        "5",
        "--obs-dim",
        "4",
        "--act-dim",
        "2",
        "--env",
        "Mine-v0",
    ])
    .resolve()
    .unwrap();
    assert_eq!(c.algorithm.model.pretrain_steps, 5);
    assert_eq!(c.dims().unwrap(), (4, 2));
}

#[test]
fn the_dimension_table_matches_the_environments() {
    for id in mscv_envs::EnvId::ALL {
        assert_eq!(
            env_dims(id.name()),
            Some((id.obs_dim(), id.act_dim())),
            "{}",
            id.name()
        );
    }
}

#[test]
fn the_learners_file_configures_env_seed_and_algorithm() {
    // a learner file: its own keys (batch_steps, [collect], ...) are not this process's
    let (_learner_dir, learner) = write(
        "learner",
        "env = \"Walker2d-v5\"\nseed = 4\nbatch_steps = 25000\n[collect]\nnum_envs = 8\n\
         [algorithm]\ngamma = 0.99\n[algorithm.model]\nwindow = 3\nminibatch = 128\n",
    );
    let (_own_dir, own) = write(
        "own",
        "publish_every = 9\n[algorithm.model]\nminibatch = 64\n",
    );
    let c = args(&[
        "--learner-config",
        learner.to_str().unwrap(),
        "--config",
        own.to_str().unwrap(),
    ])
    .resolve()
    .unwrap();
    assert_eq!(c.env, "Walker2d-v5");
    assert_eq!(c.seed, 4);
    assert_eq!(c.algorithm.gamma, 0.99);
    assert_eq!(c.algorithm.model.window, 3, "kept from the learner's file");
    assert_eq!(c.algorithm.model.minibatch, 64, "this process's file wins");
    assert_eq!(c.publish_every, 9);
    assert_eq!(c.dims().unwrap(), (17, 6));

    let (_bad_dir, bad) = write(
        "learner-bad",
        "batch_steps = 5\n[algorithm.trpo]\nmax_kll = 0.1\n",
    );
    let err = args(&["--learner-config", bad.to_str().unwrap()])
        .resolve()
        .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("max_kll") && msg.contains("learner-bad"),
        "{msg}"
    );
}
