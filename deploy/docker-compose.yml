# The local cluster as containers: learner, replay, model-trainer, two actors, and a
# serve-only policy-server replica.
#
#   deploy/build-images.sh          # once: base image, binaries, the mscv image, a token in .env
#   cd deploy && docker compose up  # (Compose v1: docker-compose up)
#
# Settings: the files in ./config (or MSCV_CONFIG_DIR), and these variables (from the shell or
# deploy/.env): MSCV_ENV (task, default Hopper-v5), MSCV_ALGO (mscv or trpo), MSCV_PORT (the
# learner's port on the host's loopback, default 50051; 0 lets the engine pick a free one, which
# `docker compose port learner 50051` prints), MSCV_TOKEN (guards PublishPolicy,
# Insert, PublishModel and RollBack), MSCV_IMAGE (default mscv:latest), MSCV_METRICS_PORT (the learner's
# Prometheus /metrics on the host's loopback, default 9100). Every service serves /metrics on
# port 9100 inside the compose network (prometheus.yml here scrapes them all). More actors:
# `docker compose up --scale actor=4`.

x-service: &service
  image: ${MSCV_IMAGE:-mscv:latest}
  user: "10001:10001"
  init: true
  environment:
    # required: build-images.sh writes one into deploy/.env
    MSCV_TOKEN: ${MSCV_TOKEN:?set MSCV_TOKEN, or run deploy/build-images.sh to write one into deploy/.env}
    RUST_LOG: ${RUST_LOG:-info}
    # plain log lines: container logs are no terminal
    NO_COLOR: "1"

x-health: &health
  interval: 2s
  timeout: 3s
  retries: 30

services:
  learner:
    <<: *service
    command:
      - learner
      - --config=/etc/mscv/learner.toml
      - --env=${MSCV_ENV:-Hopper-v5}
      - --algo=${MSCV_ALGO:-mscv}
      # inside the compose network; the host sees the port on loopback only (below)
      - --listen=0.0.0.0:50051
      - --run-dir=/var/lib/mscv/learner
      # a restarted learner continues from its last checkpoint (a fresh volume starts fresh)
      - --resume
      - --no-progress
      - --metrics-listen=0.0.0.0:9100
    # a finished run exits 0 and stays down; a crash is restarted and resumes
    restart: on-failure
    ports:
      - "127.0.0.1:${MSCV_PORT:-50051}:50051"
      - "127.0.0.1:${MSCV_METRICS_PORT:-9100}:9100"
    expose: ["9100"]
    volumes:
      - ${MSCV_CONFIG_DIR:-./config}:/etc/mscv:ro
      - state:/var/lib/mscv
    healthcheck:
      <<: *health
      test: ["CMD", "grpc-health", "127.0.0.1:50051"]

  replay:
    <<: *service
    command:
      - replay
      - --config=/etc/mscv/replay.toml
      - --env=${MSCV_ENV:-Hopper-v5}
      - --metrics-listen=0.0.0.0:9100
    restart: unless-stopped
    expose: ["9100"]
    # the actors join this IPC namespace, and with it this /dev/shm: iceoryx2's segments live
    # there (Docker's default 64 MB is too small for them)
    ipc: shareable
    shm_size: 1gb
    volumes:
      - ${MSCV_CONFIG_DIR:-./config}:/etc/mscv:ro
      - iceoryx2:/tmp/iceoryx2
    healthcheck:
      <<: *health
      test: ["CMD", "grpc-health", "127.0.0.1:50052"]

  model-trainer:
    <<: *service
    command:
      - model-trainer
      - --config=/etc/mscv/model-trainer.toml
      - --learner-config=/etc/mscv/learner.toml
      - --env=${MSCV_ENV:-Hopper-v5}
      - --metrics-listen=0.0.0.0:9100
    restart: unless-stopped
    expose: ["9100"]
    volumes:
      - ${MSCV_CONFIG_DIR:-./config}:/etc/mscv:ro
      - state:/var/lib/mscv
    healthcheck:
      <<: *health
      test: ["CMD", "grpc-health", "127.0.0.1:50053"]

  actor:
    <<: *service
    # each replica takes its actor id from its container's hostname (the container id), so that
    # replicas differ and a restarted container keeps its id
    entrypoint:
      - sh
      - -c
      - exec actor --actor-id $$((0x$$(cut -c1-7 /etc/hostname))) "$$@"
      - actor
    command:
      - --config=/etc/mscv/actor.toml
      - --env=${MSCV_ENV:-Hopper-v5}
      - --metrics-listen=0.0.0.0:9100
    restart: unless-stopped
    expose: ["9100"]
    scale: 2
    ipc: service:replay
    depends_on:
      replay:
        condition: service_healthy
    volumes:
      - ${MSCV_CONFIG_DIR:-./config}:/etc/mscv:ro
      - iceoryx2:/tmp/iceoryx2

  # serve-only replicas of the learner's policy (Act, GetPolicy, WatchPolicy, Status) for
  # clients inside the network: `docker compose up --scale policy-server=3`
  policy-server:
    <<: *service
    command:
      - policy-server
      - --upstream=learner:50051
      - --listen=0.0.0.0:50061
      - --metrics-listen=0.0.0.0:9100
    restart: unless-stopped
    scale: 1
    expose: ["50061", "9100"]
    healthcheck:
      <<: *health
      test: ["CMD", "grpc-health", "127.0.0.1:50061"]

volumes:
  # the learner's run directory (metrics, checkpoints) and the model trainer's checkpoints
  state:
  # iceoryx2's node and service files, shared by replay and the actors
  iceoryx2:
