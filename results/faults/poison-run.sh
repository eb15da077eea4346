#!/usr/bin/env bash
# Default MSCV on Hopper as `learner --actors 2` with a token, to a return of 2000, once
# untouched and once poisoned: after iteration AT (default 3) the `poison` tool sends the
# finite-but-absurd payloads of docs/FAULTS.md rows 72, 75 and 76 (an Insert of rewards 1e30, a
# model imagining rewards of 1e38, a value function biased by 1e15, a snapshot without a value
# network). Prints, per seed, the iteration each run reached 2000 at and what the poisoned run's
# services answered. Needs `cargo build --release --workspace` (the poison tool is in harness).
# Usage: results/faults/poison-run.sh [SEEDS...]   (default 0 1 2; BIN, AT, MAX_ITERS, OUT)
set -u
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
BIN=${BIN:-target/release}
AT=${AT:-3}
MAX_ITERS=${MAX_ITERS:-120}
OUT=${OUT:-/tmp/mscv-poison}
TOKEN=poison-run-token
SEEDS=("${@:-0 1 2}")
# shellcheck disable=SC2206
SEEDS=(${SEEDS[@]})
mkdir -p "$OUT"
port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
rows() { local n=1; [ -f "$1/metrics.csv" ] && n=$(wc -l < "$1/metrics.csv"); echo $((n - 1)); }
# the first iteration whose batch return reached 2000, or "not reached"
reached() {
  awk -F, 'NR==1 { for (i = 1; i <= NF; i++) if ($i == "charts/episode_return") c = i; next }
           c && $c >= 2000 { print $1; found = 1; exit } END { if (!found) print "not reached" }' \
    "$1/metrics.csv"
}
run() { # seed kind
  local seed=$1 kind=$2
  local dir="$OUT/$kind-s$seed" lp rp mp cfg
  rm -rf "$dir"
  lp=$(port); rp=$(port); mp=$(port)
  cfg="$OUT/$kind-s$seed.toml"
  printf '[cluster]\nreplay_port = %s\nmodel_port = %s\n' "$rp" "$mp" > "$cfg"
  MSCV_TOKEN=$TOKEN "$BIN/learner" --actors 2 --seed "$seed" --iterations "$MAX_ITERS" \
    --target-return 2000 --config "$cfg" --run-dir "$dir" --listen "127.0.0.1:$lp" \
    --no-progress > "$dir.out" 2> "$dir.err" &
  local l=$!
  if [ "$kind" = poisoned ]; then
    while [ "$(rows "$dir")" -lt "$AT" ]; do sleep 1; kill -0 $l 2>/dev/null || break; done
    MSCV_TOKEN=$TOKEN "$BIN/poison" --learner "127.0.0.1:$lp" --replay "127.0.0.1:$rp" \
      --model "127.0.0.1:$mp" > "$dir.poison" 2>&1
    sed 's/^/    /' "$dir.poison"
  fi
  wait $l
  local rc=$?
  local collapsed
  collapsed=$(awk -F, 'NR==1 { for (i = 1; i <= NF; i++) if ($i == "health/collapsed") c = i; next }
                       c && $c > 0 { n++ } END { print n + 0 }' "$dir/metrics.csv")
  echo "seed $seed $kind: exit $rc, 2000 reached at iteration $(reached "$dir"), $(rows "$dir") iterations, $collapsed flagged collapsed"
}
for seed in "${SEEDS[@]}"; do
  run "$seed" untouched
  run "$seed" poisoned
done
