#!/usr/bin/env bash
# MSCV with default settings on Hopper, `learner --actors 2`, 20 iterations; kill -9 the model
# trainer three times, each at a random moment (seeded) after iterations 3, 8 and 13.
# Usage: results/faults/kill-model-trainer.sh  (BIN=target/debug to use a debug build)
set -u
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
DIR=${DIR:-/tmp/mscv-kills}
rm -rf "$DIR"
"${BIN:-target/release}/learner" --actors 2 --iterations 20 --run-dir "$DIR" --listen 127.0.0.1:0 > "$DIR.out" 2> "$DIR.err" &
L=$!
RANDOM=11
rows() { local n; n=$(wc -l < "$DIR/metrics.csv" 2>/dev/null) || n=1; echo $((n - 1)); }
for at in 3 8 13; do
  while [ "$(rows)" -lt $at ]; do sleep 1; kill -0 $L 2>/dev/null || break 2; done
  sleep $((RANDOM % 10))
  MT=$(pgrep -P $L -x model-trainer)
  echo "$(date +%T) kill: model-trainer $MT at iteration $(rows)"
  [ -n "$MT" ] && kill -9 $MT
done
wait $L; echo "learner exit $?"
echo "iterations logged: $(cut -d, -f1 "$DIR/metrics.csv" | tail -n +2 | tr '\n' ' ')"
grep -E -- "--- model-trainer start|trainer: pretraining |resumed from checkpoint" "$DIR/logs/model-trainer.log" \
    | sed -E 's/^([0-9T:.-]+)Z +INFO [a-z_:]+: /\1 /'

