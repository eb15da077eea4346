# A table1 grid (tasks x algorithms x seeds, with --config, --batch-steps, --budget ... as the
# harness takes them) as a Docker Swarm replicated job: one task per run, each `table1 --index`
# of its task slot, every run directory on one volume. Once the job is complete, `table1
# --report-only` with the same arguments over that volume writes the table (deploy/README.md,
# "A grid of runs, one job per run").
#
#   ARGS="--tasks=Swimmer-v5,Hopper-v5 --algos=mscv,trpo --seeds=0,1,2"
#   export MSCV_GRID_ARGS="$ARGS" MSCV_GRID_RUNS=$(target/release/table1 --list $ARGS | wc -l)
#   docker stack deploy -c deploy/swarm/grid.yml grid
#
# MSCV_GRID_ARGS: table1's arguments, split into words by the shell (no --out: the volume is
#   the output folder, /var/lib/mscv in the containers; a --config file must be inside it,
#   e.g. --config=/var/lib/mscv/study.toml).
# MSCV_GRID_RUNS (required): the grid's size, the job's replicas; `table1 --list` prints one
#   line per run.
# MSCV_GRID_PER_NODE (default 1): runs at a time on one node. Compose files cannot set a job's
#   max_concurrent (`docker service create --max-concurrent` can): the swarm creates every task
#   at once and those beyond this limit wait, pending, until a run on their node ends.
# MSCV_GRID_ATTEMPTS (default 3): starts per run; a failed run is started again in its slot and
#   resumes from its checkpoint.
# MSCV_GRID_VOLUME_TYPE, _OPTS, _DEVICE: the local volume driver's mount options for the `runs`
#   volume. Left out, it is a plain named volume, which each node makes for itself: fine on one
#   node only. Across nodes every task must see one filesystem, e.g. NFS:
#     MSCV_GRID_VOLUME_TYPE=nfs MSCV_GRID_VOLUME_OPTS=addr=10.0.0.5,rw,nfsvers=4
#     MSCV_GRID_VOLUME_DEVICE=:/export/mscv-grid
#   or, on one node, a folder of the host: TYPE=none OPTS=bind DEVICE=/srv/mscv-grid. Either
#   must be writable by UID 10001, the containers' user.
# MSCV_IMAGE (default mscv:latest): the image (deploy/build-images.sh), present on every node.
version: "3.9"

services:
  run:
    image: ${MSCV_IMAGE:-mscv:latest}
    user: "10001:10001"
    # an init process reaps the learner's children; table1 passes SIGTERM on to the learner,
    # which checkpoints at its next iteration boundary
    init: true
    stop_grace_period: 2m
    entrypoint:
      - sh
      - -c
      - exec table1 --out=/var/lib/mscv $$TABLE1_ARGS
    environment:
      TABLE1_ARGS: ${MSCV_GRID_ARGS:-}
      # the task's slot, 0 to N-1; the swarm renders slot 0 as the node's ID, which table1
      # recognizes from TABLE1_SWARM_NODE
      TABLE1_SWARM_SLOT: "{{.Task.Slot}}"
      TABLE1_SWARM_NODE: "{{.Node.ID}}"
      NO_COLOR: "1"
    volumes:
      - runs:/var/lib/mscv
    deploy:
      mode: replicated-job
      replicas: ${MSCV_GRID_RUNS:?set MSCV_GRID_RUNS to the number of runs of the grid}
      placement:
        max_replicas_per_node: ${MSCV_GRID_PER_NODE:-1}
      restart_policy:
        condition: on-failure
        delay: 10s
        max_attempts: ${MSCV_GRID_ATTEMPTS:-3}

volumes:
  runs:
    driver_opts:
      type: ${MSCV_GRID_VOLUME_TYPE:-}
      o: ${MSCV_GRID_VOLUME_OPTS:-}
      device: ${MSCV_GRID_VOLUME_DEVICE:-}
