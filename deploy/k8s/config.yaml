# The processes' config files, the same as deploy/config/ (tests/k8s.rs checks that they
# are): the services find each other by the same names as in docker-compose.yml.
apiVersion: v1
kind: ConfigMap
metadata:
  name: mscv-config
data:
  learner.toml: |
    # The learner of the compose cluster; the file is `learner --config` (every field is documented
    # in the learner crate's `config` module). `env` and `algo` come from the compose file's
    # MSCV_ENV / MSCV_ALGO, so that all services agree on the task.
    seed = 0
    iterations = 500
    batch_steps = 5000
    checkpoint_every = 5
    eval_every = 10

    [cluster]
    # the learner only serves its policy and trains; replay, the model trainer and the actors are
    # containers of their own, reached by their service names on the compose network
    actors = 0
    replay_addr = "replay:50052"
    model_addr = "model-trainer:50053"
    # no file holds the token: it comes from MSCV_TOKEN
  replay.toml: |
    # Replay of the compose cluster (`replay --config`). The actors share its IPC namespace
    # (/dev/shm) and the iceoryx2 volume, and must use the same `run`.
    listen = "0.0.0.0:50052"
    run = "compose"
    learner_addr = "learner:50051"
    capacity_steps = 200000
    max_staleness = 10

    [rate_limiter.min_size]
    min_size = 1000
  model-trainer.toml: |
    # The model trainer of the compose cluster (`model-trainer --config`, with the learner's file as
    # `--learner-config` for the seed and the `[algorithm]` table).
    listen = "0.0.0.0:50053"
    learner = "learner:50051"
    replay = "replay:50052"
    # as `learner --actors N` sets it: Algorithm 1's n model updates per collected batch
    min_model_updates = 50
    # value steps per model update: the in-process 2000 value steps per batch of 50 model steps
    value_steps_per_model_step = 40
    publish_every = 50
    min_replay_steps = 5000
    checkpoint_dir = "/var/lib/mscv/model-trainer"
  actor.toml: |
    # Every actor of the compose cluster (`actor --config`); the compose file gives each one an
    # `--actor-id` from its container's hostname, so `--scale actor=N` needs no edit here.
    run = "compose"
    learner_addr = "learner:50051"
    num_envs = 8
    threads = 1
    segment_len = 500
    # the learner's batch_steps (learner.toml): at most one batch per policy version, then wait for
    # the next version instead of stepping on with one whose batch is full
    max_steps_per_version = 5000
