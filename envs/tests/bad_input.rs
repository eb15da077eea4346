//! Bad input gets a clear error and leaves the environment as it was.

use mscv_envs::{EnvBuilder, EnvError, EnvId, VecEnv, make, make_with_assets};

/// A fresh, empty folder for one test, removed when it drops (also when the test fails).
fn scratch_dir() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

/// Everything a failed call must not change.
fn snapshot(env: &mscv_envs::Env) -> (Vec<f64>, Vec<f64>, Vec<f64>, usize, bool, f64) {
    (
        env.obs().to_vec(),
        env.qpos().to_vec(),
        env.qvel().to_vec(),
        env.elapsed_steps(),
        env.is_running(),
        env.data().time(),
    )
}

/// A Hopper a few steps into an episode.
fn running_hopper() -> mscv_envs::Env {
    let mut env = make("Hopper-v5").unwrap();
    env.reset(Some(3));
    for _ in 0..3 {
        env.step(&[0.1, -0.1, 0.2]).unwrap();
    }
    env
}

/// After a rejected call, the next valid step gives what it gives on an untouched twin.
fn assert_untouched_by(bad: impl FnOnce(&mut mscv_envs::Env) -> EnvError) -> EnvError {
    let mut env = running_hopper();
    let mut twin = running_hopper();
    let before = snapshot(&env);
    let err = bad(&mut env);
    assert_eq!(
        snapshot(&env),
        before,
        "state changed by a rejected call: {err}"
    );
    let a = env.step(&[0.3, 0.2, -0.4]).unwrap();
    let b = twin.step(&[0.3, 0.2, -0.4]).unwrap();
    assert_eq!(a, b);
    assert_eq!(env.obs(), twin.obs());
    err
}

#[test]
fn action_of_wrong_length_is_rejected_without_stepping() {
    let err = assert_untouched_by(|env| env.step(&[0.0, 0.0]).unwrap_err());
    assert!(
        matches!(
            err,
            EnvError::Length {
                what: "action",
                expected: 3,
                got: 2
            }
        ),
        "{err}"
    );
    assert_eq!(err.to_string(), "action has length 2, expected 3");
}

#[test]
fn nan_action_is_rejected_without_stepping() {
    let err = assert_untouched_by(|env| env.step(&[0.0, f64::NAN, 0.0]).unwrap_err());
    assert!(
        matches!(
            err,
            EnvError::NonFinite {
                what: "action",
                index: 1,
                ..
            }
        ),
        "{err}"
    );
    assert_eq!(err.to_string(), "action[1] is NaN; values must be finite");
}

#[test]
fn infinite_action_is_rejected_without_stepping() {
    let err = assert_untouched_by(|env| env.step(&[f64::NEG_INFINITY, 0.0, 0.0]).unwrap_err());
    assert!(matches!(err, EnvError::NonFinite { index: 0, .. }), "{err}");
    assert!(err.to_string().contains("-inf"), "{err}");
}

#[test]
fn state_of_wrong_length_or_nan_is_rejected_without_resetting() {
    let err = assert_untouched_by(|env| env.reset_to_state(&[0.0; 5], &[0.0; 6]).unwrap_err());
    assert!(
        matches!(
            err,
            EnvError::Length {
                what: "qpos",
                expected: 6,
                got: 5
            }
        ),
        "{err}"
    );
    let err = assert_untouched_by(|env| {
        let mut qvel = [0.0; 6];
        qvel[4] = f64::NAN;
        env.reset_to_state(&[0.0, 1.25, 0.0, 0.0, 0.0, 0.0], &qvel)
            .unwrap_err()
    });
    assert!(
        matches!(
            err,
            EnvError::NonFinite {
                what: "qvel",
                index: 4,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn out_of_range_actions_are_accepted_and_cost_unclamped() {
    let mut env = make("Hopper-v5").unwrap();
    env.reset(Some(0));
    let outcome = env.step(&[3.0, -2.0, 0.0]).unwrap();
    // MuJoCo clamps the control, the cost sees the raw action: 1e-3 * (9 + 4 + 0)
    assert_eq!(outcome.terms.get("reward_ctrl"), Some(-(1e-3 * 13.0)));
    assert_eq!(env.data().ctrl(), &[3.0, -2.0, 0.0]);
}

#[test]
fn stepping_before_reset_is_an_error() {
    let mut env = make("Reacher-v5").unwrap();
    let err = env.step(&[0.0, 0.0]).unwrap_err();
    assert!(matches!(err, EnvError::NeedsReset), "{err}");
    assert_eq!(
        err.to_string(),
        "episode is over or not started; call reset before step"
    );
}

#[test]
fn stepping_after_the_episode_ended_is_an_error_until_reset() {
    let mut env = EnvBuilder::new(EnvId::Swimmer)
        .max_episode_steps(3)
        .build()
        .unwrap();
    env.reset(Some(1));
    let flags: Vec<_> = (0..3)
        .map(|_| env.step(&[0.5, -0.5]).unwrap().truncated)
        .collect();
    assert_eq!(flags, [false, false, true]);
    let before = snapshot(&env);
    assert!(matches!(env.step(&[0.5, -0.5]), Err(EnvError::NeedsReset)));
    assert_eq!(snapshot(&env), before);
    env.reset(None);
    assert!(env.step(&[0.5, -0.5]).is_ok());
}

#[test]
fn unknown_id_error_lists_the_known_ids() {
    let err = make("Humanoid-v5").unwrap_err();
    assert_eq!(
        err.to_string(),
        "unknown env id 'Humanoid-v5'; known ids: Hopper-v5, Walker2d-v5, Swimmer-v5, \
         Reacher-v5, HalfCheetah-v5, Ant-v5"
    );
}

#[test]
fn missing_model_file_names_the_path_and_the_fix() {
    let scratch = scratch_dir();
    let dir = scratch.path();
    let err = make_with_assets("Walker2d-v5", dir).unwrap_err();
    match &err {
        EnvError::ModelNotFound { path } => assert_eq!(path, &dir.join("walker2d_v5.xml")),
        other => panic!("expected ModelNotFound, got {other}"),
    }
    assert!(err.to_string().contains("scripts/setup.sh"), "{err}");
}

#[test]
fn corrupt_model_file_reports_mujocos_parse_error() {
    let scratch = scratch_dir();
    let dir = scratch.path();
    std::fs::write(
        dir.join("hopper.xml"),
        "<mujoco><worldbody><body name='torso'>",
    )
    .unwrap();
    let err = make_with_assets("Hopper-v5", dir).unwrap_err();
    let EnvError::ModelLoad { path, message } = &err else {
        panic!("expected ModelLoad, got {err}");
    };
    assert_eq!(path, &dir.join("hopper.xml"));
    // MuJoCo's XML parser names the problem and the line
    assert!(message.to_lowercase().contains("xml"), "{message}");
    assert!(
        err.to_string().starts_with("could not load model "),
        "{err}"
    );
}

#[test]
fn a_model_of_another_task_is_rejected() {
    let walker = EnvBuilder::new(EnvId::Walker2d).load_model().unwrap();
    let err = EnvBuilder::new(EnvId::Hopper)
        .build_with_model(walker)
        .unwrap_err();
    assert!(
        matches!(
            err,
            EnvError::ModelMismatch {
                id: "Hopper-v5",
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("nq"), "{err}");
}

#[test]
fn zero_step_time_limit_is_rejected() {
    let err = EnvBuilder::new(EnvId::Ant)
        .max_episode_steps(0)
        .build()
        .unwrap_err();
    assert!(matches!(err, EnvError::InvalidOption(_)), "{err}");
}

#[test]
fn vec_env_rejects_a_bad_batch_before_stepping_any_env() {
    let builder = EnvBuilder::new(EnvId::Hopper);
    let mut vec_env = VecEnv::new(&builder, 4, 2, 9).unwrap();
    let obs = vec_env.obs().to_vec();

    let err = vec_env.step(&[0.0; 11]).unwrap_err();
    assert!(
        matches!(
            err,
            EnvError::Length {
                what: "batch of actions",
                expected: 12,
                got: 11
            }
        ),
        "{err}"
    );

    let mut actions = vec![0.1; 12];
    actions[3 * 3 + 2] = f64::INFINITY;
    let err = vec_env.step(&actions).unwrap_err();
    assert_eq!(
        err.to_string(),
        "env 3: action[2] is inf; values must be finite"
    );
    assert_eq!(vec_env.obs(), &obs[..]);
    assert!(vec_env.episode_lengths().iter().all(|&l| l == 0));
    for i in 0..4 {
        assert_eq!(vec_env.env(i).elapsed_steps(), 0);
    }
}

#[test]
fn vec_env_needs_an_env_and_a_thread() {
    let builder = EnvBuilder::new(EnvId::Hopper);
    assert!(matches!(
        VecEnv::new(&builder, 0, 1, 0),
        Err(EnvError::InvalidOption(_))
    ));
    assert!(matches!(
        VecEnv::new(&builder, 1, 0, 0),
        Err(EnvError::InvalidOption(_))
    ));
}
