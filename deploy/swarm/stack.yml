# The cluster as a Docker Swarm stack: `docker stack deploy -c deploy/swarm/stack.yml mscv`.
#
# Learner, replay, the model trainer and two shared-memory actors run on one node (a
# placement constraint on the node label mscv.role=main; replay and its actors share the
# node's /dev/shm and an iceoryx2 folder by bind mounts, as swarm services cannot share an IPC
# namespace); `remote-actor` replicas may run on any node and send segments over gRPC. The
# token is the Docker secret `mscv_token` (make it first: `openssl rand -hex 24 | docker
# secret create mscv_token -`). Services use DNS round robin (endpoint_mode: dnsrr): the
# virtual-IP mode needs the kernel's IPVS, which some hosts lack. The learner's and replay's
# ports are published on the node itself (mode: host).
#
# MSCV_IMAGE (default mscv:latest) names the image; MSCV_SHM_DIR (default /dev/shm) and
# MSCV_IOX_DIR (default /tmp/mscv-iceoryx2) the node's folders replay and its actors share.
version: "3.8"

x-service: &service
  image: ${MSCV_IMAGE:-mscv:latest}
  user: "10001:10001"
  secrets:
    - mscv_token
  networks:
    - mscv

x-main-node: &main-node
  endpoint_mode: dnsrr
  placement:
    constraints:
      - node.labels.mscv.role == main
  restart_policy:
    condition: on-failure

# every process reads the token from the secret file
x-with-token: &with-token
  entrypoint:
    - sh
    - -c
    - MSCV_TOKEN="$$(cat /run/secrets/mscv_token)" exec "$$@"
    - with-token

services:
  learner:
    <<: [*service, *with-token]
    command:
      - learner
      - --config=/etc/mscv/learner.toml
      - --env=${MSCV_ENV:-Hopper-v5}
      - --algo=${MSCV_ALGO:-mscv}
      - --listen=0.0.0.0:50051
      - --run-dir=/var/lib/mscv/learner
      - --resume
      - --no-progress
      - --metrics-listen=0.0.0.0:9100
    ports:
      - target: 50051
        published: ${MSCV_PORT:-50051}
        mode: host
    configs:
      - source: learner
        target: /etc/mscv/learner.toml
    volumes:
      - state:/var/lib/mscv
    healthcheck:
      test: ["CMD", "grpc-health", "127.0.0.1:50051"]
      interval: 2s
      retries: 30
    deploy:
      <<: *main-node

  replay:
    <<: [*service, *with-token]
    command:
      - replay
      - --config=/etc/mscv/replay.toml
      - --env=${MSCV_ENV:-Hopper-v5}
      - --metrics-listen=0.0.0.0:9100
    ports:
      - target: 50052
        published: ${MSCV_REPLAY_PORT:-50052}
        mode: host
    configs:
      - source: replay
        target: /etc/mscv/replay.toml
    volumes: &shm
      - type: bind
        source: ${MSCV_SHM_DIR:-/dev/shm}
        target: /dev/shm
      - type: bind
        source: ${MSCV_IOX_DIR:-/tmp/mscv-iceoryx2}
        target: /tmp/iceoryx2
    healthcheck:
      test: ["CMD", "grpc-health", "127.0.0.1:50052"]
      interval: 2s
      retries: 30
    deploy:
      <<: *main-node

  model-trainer:
    <<: [*service, *with-token]
    command:
      - model-trainer
      - --config=/etc/mscv/model-trainer.toml
      - --learner-config=/etc/mscv/learner.toml
      - --env=${MSCV_ENV:-Hopper-v5}
      - --metrics-listen=0.0.0.0:9100
    configs:
      - source: model-trainer
        target: /etc/mscv/model-trainer.toml
      - source: learner
        target: /etc/mscv/learner.toml
    volumes:
      - state:/var/lib/mscv
    healthcheck:
      test: ["CMD", "grpc-health", "127.0.0.1:50053"]
      interval: 2s
      retries: 60
    deploy:
      <<: *main-node

  # the co-located actors, over shared memory; ids from the task's slot (1, 2, ...)
  actor:
    <<: *service
    entrypoint:
      - sh
      - -c
      - MSCV_TOKEN="$$(cat /run/secrets/mscv_token)" exec actor --actor-id "$$MSCV_SLOT" "$$@"
      - actor
    environment:
      MSCV_SLOT: "{{.Task.Slot}}"
    command:
      - --config=/etc/mscv/actor.toml
      - --env=${MSCV_ENV:-Hopper-v5}
    configs:
      - source: actor
        target: /etc/mscv/actor.toml
    volumes: *shm
    deploy:
      <<: *main-node
      replicas: 2

  # actors on any node, over gRPC Insert; ids 1000 + the task's slot
  remote-actor:
    <<: *service
    entrypoint:
      - sh
      - -c
      - MSCV_TOKEN="$$(cat /run/secrets/mscv_token)" exec actor --actor-id "$$((1000 + MSCV_SLOT))" "$$@"
      - actor
    environment:
      MSCV_SLOT: "{{.Task.Slot}}"
    command:
      - --config=/etc/mscv/actor.toml
      - --env=${MSCV_ENV:-Hopper-v5}
      - --transport=grpc
      - --replay-addr=replay:50052
    configs:
      - source: actor
        target: /etc/mscv/actor.toml
    deploy:
      endpoint_mode: dnsrr
      replicas: 1
      restart_policy:
        condition: any

networks:
  mscv:
    driver: overlay
    attachable: true

volumes:
  state:

configs:
  learner:
    file: ${MSCV_CONFIG_DIR:-../config}/learner.toml
  replay:
    file: ${MSCV_CONFIG_DIR:-../config}/replay.toml
  model-trainer:
    file: ${MSCV_CONFIG_DIR:-../config}/model-trainer.toml
  actor:
    file: ${MSCV_CONFIG_DIR:-../config}/actor.toml

secrets:
  mscv_token:
    external: true
    # MSCV_SECRET names another secret (tests use one of their own)
    name: ${MSCV_SECRET:-mscv_token}
