# The cluster as a Docker Swarm stack: `docker stack deploy -c deploy/swarm/stack.yml mscv`.
#
# Learner, replay, the model trainer and two shared-memory actors run on one node (a
# placement constraint on the node label mscv.role=main; replay and its actors share the
# node's /dev/shm and an iceoryx2 folder by bind mounts, as swarm services cannot share an IPC
# namespace); `remote-actor` replicas run on the nodes MSCV_REMOTE_ACTOR_NODES selects (default
# any; `node.role == worker` keeps them off the main node), spread over them, and send segments
# over gRPC. The token is the Docker secret `mscv_token` (make it first: `openssl rand -hex 24
# | docker secret create mscv_token -`). All gRPC between the services is TLS: the secrets
# mscv_tls_ca, mscv_tls_cert and mscv_tls_key (make them with `deploy/swarm/tls-secrets.sh`).
# Services use DNS round robin (endpoint_mode: dnsrr): the virtual-IP mode needs the kernel's
# IPVS, which some hosts lack. The learner's and replay's ports are published on the node
# itself (mode: host).
#
# MSCV_IMAGE (default mscv:latest) names the image; MSCV_SHM_DIR (default /dev/shm) and
# MSCV_IOX_DIR (default /tmp/mscv-iceoryx2) the node's folders replay and its actors share;
# MSCV_SECRET and MSCV_TLS_SECRETS other names for the token's and the TLS secrets.
version: "3.8"

# TLS on every server and client (the same variables in every process, the health probes
# included): the overlay network crosses machines, and the token must not travel in clear
x-tls-env: &tls-env
  MSCV_TLS_CA: /run/secrets/mscv_tls_ca
  MSCV_TLS_CERT: /run/secrets/mscv_tls_cert
  MSCV_TLS_KEY: /run/secrets/mscv_tls_key
  # HTTP/2 pings every 5 s (answer within 10 s) on every client connection: a link cut between
  # nodes stalls a call on TCP's retransmission backoff, which doubles up to minutes; the pings
  # declare such a connection dead within 15 s, and the reconnect after the link is back takes
  # one round trip
  MSCV_GRPC_KEEPALIVE_SECS: "5"

x-service: &service
  image: ${MSCV_IMAGE:-mscv:latest}
  user: "10001:10001"
  environment: *tls-env
  secrets:
    - mscv_token
    - mscv_tls_ca
    - mscv_tls_cert
    # the key readable by the containers' user only
    - source: mscv_tls_key
      uid: "10001"
      gid: "10001"
      mode: 0400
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
      <<: *tls-env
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
      <<: *tls-env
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
      placement:
        constraints:
          - ${MSCV_REMOTE_ACTOR_NODES:-node.platform.os == linux}
        preferences:
          - spread: node.id
      restart_policy:
        condition: any
      # a new image one task at a time: the other actors and the main node's keep training
      update_config:
        parallelism: 1
        delay: 5s
        order: stop-first
        failure_action: rollback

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
  # made by tls-secrets.sh: the CA's certificate, and a server certificate for the services'
  # names (learner, replay, model-trainer, policy-server, localhost, 127.0.0.1) with its key
  mscv_tls_ca:
    external: true
    name: ${MSCV_TLS_SECRETS:-mscv_tls}_ca
  mscv_tls_cert:
    external: true
    name: ${MSCV_TLS_SECRETS:-mscv_tls}_cert
  mscv_tls_key:
    external: true
    name: ${MSCV_TLS_SECRETS:-mscv_tls}_key
