#!/usr/bin/env bash
# One model-trainer budget, MSCV in process, to a task's threshold on some seeds; then the
# iterations each seed took and the median model steps per batch.
#
# Usage (from the repository root, after cargo build --release):
#   results/budget/run.sh NAME CONFIG|"" ENV THRESHOLD SEED...
#   e.g. results/budget/run.sh model-50 results/budget/model-50.toml Hopper-v5 2000 0 1 2
# Runs go to $OUT (default runs/budget)/NAME-sSEED; a line per run is added to $OUT/results.txt.
# Iteration counts are deterministic per seed (in process), so runs may share the machine;
# their seconds may not.
set -euo pipefail
[[ $# -ge 5 ]] || { sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
learner="${LEARNER:-target/release/learner}"
out="${OUT:-runs/budget}"
name=$1 cfg=$2 env=$3 target=$4
shift 4
mkdir -p "$out"
for seed in "$@"; do
    dir="$out/$name-s$seed"
    rm -rf "$dir"
    config=()
    [[ -n "$cfg" ]] && config=(--config "$cfg")
    start=$(date +%s.%N)
    "$learner" --in-process --env "$env" --algo mscv --seed "$seed" "${config[@]}" \
        --eval-every 0 --checkpoint-every 0 --no-progress --run-dir "$dir" \
        --iterations 150 --target-return="$target" >"$dir.log" 2>&1
    end=$(date +%s.%N)
    python3 - "$dir" "$name" "$seed" "$start" "$end" >>"$out/results.txt" <<'PY'
import csv, json, statistics, sys
d, name, seed, start, end = sys.argv[1:]
s = json.load(open(f"{d}/summary.json"))
steps = [float(r["model/updates_since_batch"]) for r in csv.DictReader(open(f"{d}/metrics.csv"))]
print(f"{name} seed {seed}: iterations to threshold {s['iterations_to_threshold']}, "
      f"median model steps per batch {statistics.median(steps):.0f}, "
      f"{float(end) - float(start):.0f} s")
PY
    tail -1 "$out/results.txt"
done
