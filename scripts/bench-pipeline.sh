#!/usr/bin/env bash
# Whole-pipeline throughput: the same short TRPO run on Hopper-v5 three ways, one after the other
# on the same machine: `learner --in-process`, `learner --actors 1`, `learner --actors 2`. Reads
# each run's metrics.csv and summary.json (and the actors' logs for the steps they collected),
# samples the load average every second, and writes the table to docs/bench-pipeline.md.
#
# Usage: scripts/bench-pipeline.sh [--iterations N] [--batch-steps N] [--seed N] [--repeats N]
#            [--bin-dir DIR] [--out FILE] [--keep]
# --repeats runs the three wirings N times in turn, so that a change in the machine's load
# shows as a difference between repeats rather than between wirings.
# The binaries must be built first: cargo build --release (DIR defaults to target/release, or
# $CARGO_TARGET_DIR/release when that is set).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

ITERATIONS=10
BATCH=5000
SEED=0
REPEATS=1
BIN_DIR="${CARGO_TARGET_DIR:-$ROOT/target}/release"
OUT="$ROOT/docs/bench-pipeline.md"
KEEP=0
ARGS="$*"
while [[ $# -gt 0 ]]; do
    case "$1" in
        --iterations) ITERATIONS="$2"; shift 2 ;;
        --batch-steps) BATCH="$2"; shift 2 ;;
        --seed) SEED="$2"; shift 2 ;;
        --repeats) REPEATS="$2"; shift 2 ;;
        --bin-dir) BIN_DIR="$2"; shift 2 ;;
        --out) OUT="$2"; shift 2 ;;
        --keep) KEEP=1; shift ;;
        -h|--help) sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "bench-pipeline: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done
for b in learner replay actor; do
    [[ -x "$BIN_DIR/$b" ]] || { echo "bench-pipeline: $BIN_DIR/$b missing; run cargo build --release" >&2; exit 1; }
done

WORK="$(mktemp -d "${TMPDIR:-/tmp}/mscv-bench-pipeline.XXXXXX")"
cleanup() { [[ -n "${LOADPID:-}" ]] && kill "$LOADPID" 2>/dev/null || true; [[ "$KEEP" == 1 ]] || rm -rf "$WORK"; }
trap cleanup EXIT

# A port nobody listens on now, from a range the defaults (50051-50053) stay out of.
free_port() {
    local p
    while :; do
        p=$(( 40000 + RANDOM % 20000 ))
        if ! (exec 3<>"/dev/tcp/127.0.0.1/$p") 2>/dev/null; then echo "$p"; return; fi
    done
}

# Mean of a csv column over rows FROM.. (1-based, header excluded).
csv_mean() {
    awk -F, -v col="$2" -v from="$3" '
        NR == 1 { for (i = 1; i <= NF; i++) if ($i == col) c = i; next }
        NR - 1 >= from && $c != "" { s += $c; n++ }
        END { if (n) printf "%.3f", s / n; else printf "nan" }' "$1"
}
csv_last() {
    awk -F, -v col="$2" '
        NR == 1 { for (i = 1; i <= NF; i++) if ($i == col) c = i; next }
        { v = $c } END { printf "%s", v }' "$1"
}
json_num() { sed -n "s/.*\"$2\": *\([0-9.eE+-]*\).*/\1/p" "$1" | head -n1; }

ROWS=()
summary_line() { ROWS+=("$1"); }

run_one() {
    local name="$1"; shift
    local dir="$WORK/$name"
    local cfg="$WORK/$name.toml"
    cat >"$cfg" <<EOF
env = "Hopper-v5"
algo = "trpo"
seed = $SEED
iterations = $ITERATIONS
batch_steps = $BATCH
checkpoint_every = 0
eval_every = 0
run_dir = "$dir"

[cluster]
learner_port = $(free_port)
replay_port = $(free_port)
model_port = $(free_port)
EOF
    echo "bench-pipeline: $name: learner $* ($ITERATIONS iterations of $BATCH steps)" >&2
    local t0 t1
    t0=$(date +%s.%N)
    NO_COLOR=1 "$BIN_DIR/learner" --config "$cfg" --no-progress "$@" >"$WORK/$name.out" 2>&1 || {
        echo "bench-pipeline: $name failed; its output:" >&2; tail -n 40 "$WORK/$name.out" >&2; exit 1; }
    t1=$(date +%s.%N)
    local csv="$dir/metrics.csv" sum="$dir/summary.json"
    local steps wall proc iter iter_rest collect collect_rest update
    steps=$(json_num "$sum" env_steps)
    wall=$(json_num "$sum" wall_seconds)
    proc=$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.1f", b - a }')
    iter=$(csv_mean "$csv" time/iteration_s 1)
    iter_rest=$(csv_mean "$csv" time/iteration_s 2)
    collect_rest=$(csv_mean "$csv" time/collect_s 2)
    update=$(csv_mean "$csv" time/update_s 2)
    # steps the actors stepped, consumed or not (their "actor stopped" line); in process every
    # collected step is consumed
    local collected
    if compgen -G "$dir/logs/actor*.log" >/dev/null; then
        collected=$(cat "$dir"/logs/actor*.log | sed 's/\x1b\[[0-9;]*m//g' \
            | sed -n 's/.*actor stopped.* steps=\([0-9]*\).*/\1/p' | awk '{ s += $1 } END { print s + 0 }')
    else
        collected="$steps"
    fi
    local rate rate_rest collected_rate ret
    rate=$(awk -v s="$steps" -v w="$wall" 'BEGIN { printf "%.0f", s / w }')
    wall=$(awk -v w="$wall" 'BEGIN { printf "%.2f", w }')
    rate_rest=$(awk -v b="$BATCH" -v t="$iter_rest" 'BEGIN { printf "%.0f", b / t }')
    collected_rate=$(awk -v s="$collected" -v w="$proc" 'BEGIN { printf "%.0f", s / w }')
    ret=$(csv_last "$csv" charts/episode_return)
    echo "bench-pipeline: $name: $steps steps in $wall s ($rate/s), iteration ${iter_rest} s after the first" >&2
    summary_line "$name|$steps|$wall|$proc|$rate|$iter|$iter_rest|$rate_rest|$collect_rest|$update|$collected|$collected_rate|$ret"
}

LOADLOG="$WORK/load.log"
( while :; do echo "$(date +%s) $(cut -d' ' -f1-3 /proc/loadavg)"; sleep 1; done ) >"$LOADLOG" &
LOADPID=$!
LOAD_BEFORE=$(cut -d' ' -f1-3 /proc/loadavg)
START=$(date -u +%Y-%m-%dT%H:%MZ)

for rep in $(seq 1 "$REPEATS"); do
    run_one "in-process.$rep" --in-process
    run_one "actors-1.$rep" --actors 1
    run_one "actors-2.$rep" --actors 2
done

kill "$LOADPID" 2>/dev/null || true
LOADPID=
LOAD_AFTER=$(cut -d' ' -f1-3 /proc/loadavg)
read -r LOAD_MIN LOAD_MEAN LOAD_MAX < <(awk '{ v = $2; s += v; n++; if (n == 1 || v < lo) lo = v; if (v > hi) hi = v }
    END { printf "%.2f %.2f %.2f\n", lo, s / n, hi }' "$LOADLOG")
CPU="$(sed -n 's/^model name[[:space:]]*: //p' /proc/cpuinfo | head -n1)"
CORES="$(nproc)"

BEGIN_MARK="<!-- bench-pipeline:begin -->"
END_MARK="<!-- bench-pipeline:end -->"
BLOCK="$WORK/block.md"
{
    echo "$BEGIN_MARK"
    echo "Written by \`scripts/bench-pipeline.sh\`; edit outside the markers."
    echo
    echo "- command: \`cargo build --release && scripts/bench-pipeline.sh${ARGS:+ $ARGS}\`"
    echo "- started $START; machine: $CPU, $CORES cores"
    echo "- load average (1 min) sampled every second during the runs: min $LOAD_MIN, mean $LOAD_MEAN, max $LOAD_MAX; before $LOAD_BEFORE, after $LOAD_AFTER"
    echo "- each run: TRPO, Hopper-v5, seed $SEED, $ITERATIONS iterations of $BATCH steps, no evaluation, one checkpoint at the end; default \`[collect]\` (8 envs per actor, 2 stepper threads)"
    echo
    echo "| repeat | wiring | steps consumed | wall (summary.json, s) | process wall (s) | consumed steps/s | vs in-process | iteration (s), mean | iteration (s), after the first | steps/s, after the first | vs in-process | waiting for / collecting the batch (s) | update (s) | steps stepped by actors | stepped steps/s (process wall) | last batch return |"
    echo "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    base_rate=""; base_rest=""
    for r in "${ROWS[@]}"; do
        IFS='|' read -r name steps wall proc rate iter iter_rest rate_rest collect update collected crate ret <<<"$r"
        # each repeat's wirings divide by that repeat's in-process run
        [[ "$name" == in-process.* ]] && { base_rate="$rate"; base_rest="$rate_rest"; }
        ratio=$(awk -v a="$rate" -v b="$base_rate" 'BEGIN { printf "%.2f", a / b }')
        ratio_rest=$(awk -v a="$rate_rest" -v b="$base_rest" 'BEGIN { printf "%.2f", a / b }')
        case "${name%.*}" in
            in-process) label="\`learner --in-process\`" ;;
            actors-1) label="\`learner --actors 1\`" ;;
            actors-2) label="\`learner --actors 2\`" ;;
        esac
        printf '| %s | %s | %s | %s | %s | %s | %sx | %s | %s | %s | %sx | %s | %s | %s | %s | %.1f |\n' \
            "${name##*.}" "$label" "$steps" "$wall" "$proc" "$rate" "$ratio" "$iter" "$iter_rest" "$rate_rest" "$ratio_rest" \
            "$collect" "$update" "$collected" "$crate" "$ret"
    done
    echo "$END_MARK"
} >"$BLOCK"

if [[ -f "$OUT" ]] && grep -q "$BEGIN_MARK" "$OUT" && grep -q "$END_MARK" "$OUT"; then
    awk -v block="$BLOCK" -v b="$BEGIN_MARK" -v e="$END_MARK" '
        $0 == b { while ((getline l < block) > 0) print l; skip = 1; next }
        $0 == e { skip = 0; next }
        !skip { print }' "$OUT" >"$WORK/out.md"
    cp "$WORK/out.md" "$OUT"
else
    { echo "# Pipeline benchmark"; echo; cat "$BLOCK"; } >"$OUT"
fi
cat "$BLOCK"
echo "bench-pipeline: wrote $OUT" >&2
