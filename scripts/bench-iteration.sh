#!/usr/bin/env bash
# One MSCV and one TRPO iteration of `learner --in-process`, phase by phase, from the time/*
# columns of their metrics.csv (medians over the iterations after the first, which holds
# MSCV's pretraining), and with --to-threshold the wall-clock of whole runs to the task's
# threshold against sb3-contrib's TRPO run one after the other on the same machine.
#
# Usage: scripts/bench-iteration.sh [--env ID] [--iterations N] [--repeats N] [--seeds 0,1,2]
#            [--to-threshold] [--sb3-python PATH] [--mscv-config FILE] [--bin-dir DIR] [--out FILE]
# --repeats runs TRPO and MSCV N times in turn and reports, per phase, the fastest run's
# median: on a shared or virtualized machine the speed of the host drifts by up to 2x
# between minutes, which one pair of runs would measure as a difference between the algorithms.
# --to-threshold trains every seed of both algorithms until the batch return reaches the
# threshold (Hopper-v5: 2000), and sb3-contrib's TRPO (../shared/anchors/sb3/run_trpo.py,
# with the python of its venv, --sb3-python) on the same seeds; it takes ~30 minutes on Hopper.
# --mscv-config gives MSCV's runs a config file (e.g. another model-trainer budget); TRPO's
# runs keep the defaults. Build first: cargo build --release. Run it with nothing else on the
# machine.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

ENV_ID=Hopper-v5
ITERATIONS=8
REPEATS=1
SEEDS=0
TO_THRESHOLD=0
SB3_PY=""
MSCV_CONFIG=""
SB3_SCRIPT="$ROOT/../shared/anchors/sb3/run_trpo.py"
BIN_DIR="${CARGO_TARGET_DIR:-$ROOT/target}/release"
OUT="$ROOT/docs/bench-iteration.md"
ARGS="$*"
while [[ $# -gt 0 ]]; do
    case "$1" in
        --env) ENV_ID="$2"; shift 2 ;;
        --iterations) ITERATIONS="$2"; shift 2 ;;
        --repeats) REPEATS="$2"; shift 2 ;;
        --seeds) SEEDS="$2"; shift 2 ;;
        --to-threshold) TO_THRESHOLD=1; shift ;;
        --sb3-python) SB3_PY="$2"; shift 2 ;;
        --mscv-config) MSCV_CONFIG="$(realpath "$2")"; shift 2 ;;
        --bin-dir) BIN_DIR="$2"; shift 2 ;;
        --out) OUT="$2"; shift 2 ;;
        -h|--help) sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "bench-iteration: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done
[[ -x "$BIN_DIR/learner" ]] || { echo "bench-iteration: $BIN_DIR/learner missing; run cargo build --release" >&2; exit 1; }
if [[ "$TO_THRESHOLD" == 1 ]]; then
    [[ -n "$SB3_PY" && -x "$SB3_PY" ]] || { echo "bench-iteration: --to-threshold needs --sb3-python (see ../shared/anchors/sb3/README.md)" >&2; exit 2; }
    [[ -f "$SB3_SCRIPT" ]] || { echo "bench-iteration: $SB3_SCRIPT missing" >&2; exit 1; }
fi

WORK="$(mktemp -d "${TMPDIR:-/tmp}/mscv-bench-iteration.XXXXXX")"
trap 'rm -rf "$WORK"' EXIT
LOAD_BEFORE="$(cut -d' ' -f1 /proc/loadavg)"

run_ours() { # algo seed dir extra-args...
    local algo="$1" seed="$2" dir="$3"; shift 3
    local start end
    if [[ "$algo" == mscv && -n "$MSCV_CONFIG" ]]; then set -- --config "$MSCV_CONFIG" "$@"; fi
    start=$(date +%s.%N)
    RUST_BACKTRACE=0 "$BIN_DIR/learner" --in-process --env "$ENV_ID" --algo "$algo" --seed "$seed" \
        --eval-every 0 --checkpoint-every 0 --no-progress --run-dir "$dir" "$@" >"$dir.log" 2>&1 \
        || { echo "bench-iteration: $algo seed $seed failed:" >&2; tail -3 "$dir.log" >&2; exit 1; }
    end=$(date +%s.%N)
    echo "$start $end" >"$dir.wall"
}

case "$ENV_ID" in
    Hopper-v5) THRESHOLD=2000 ;;
    Walker2d-v5) THRESHOLD=2500 ;;
    Swimmer-v5) THRESHOLD=90 ;;
    Reacher-v5) THRESHOLD=-7 ;;
    *) THRESHOLD="" ;;
esac
if [[ "$TO_THRESHOLD" == 1 && -z "$THRESHOLD" ]]; then
    echo "bench-iteration: no threshold known for $ENV_ID" >&2; exit 2
fi
IFS=, read -r -a SEED_LIST <<<"$SEEDS"
for rep in $(seq 1 "$REPEATS"); do
    for algo in trpo mscv; do
        echo "bench-iteration: $algo, $ITERATIONS iterations, seed ${SEED_LIST[0]}, repeat $rep" >&2
        run_ours "$algo" "${SEED_LIST[0]}" "$WORK/phases-$algo-r$rep" --iterations "$ITERATIONS"
    done
done

if [[ "$TO_THRESHOLD" == 1 ]]; then
    for seed in "${SEED_LIST[@]}"; do
        for algo in trpo mscv; do
            echo "bench-iteration: $algo seed $seed to the threshold" >&2
            run_ours "$algo" "$seed" "$WORK/wall-$algo-s$seed" --iterations 300 --target-return "$THRESHOLD"
        done
        echo "bench-iteration: sb3-contrib TRPO seed $seed to the threshold" >&2
        mkdir -p "$WORK/sb3"
        start=$(date +%s.%N)
        SB3_RESULTS="$WORK/sb3" "$SB3_PY" "$SB3_SCRIPT" "$ENV_ID" "$seed" --threads 1 >"$WORK/sb3-s$seed.log" 2>&1 \
            || { echo "bench-iteration: sb3 seed $seed failed:" >&2; tail -5 "$WORK/sb3-s$seed.log" >&2; exit 1; }
        end=$(date +%s.%N)
        echo "$start $end" >"$WORK/sb3-s$seed.wall"
    done
fi
LOAD_AFTER="$(cut -d' ' -f1 /proc/loadavg)"

python3 - "$WORK" "$ENV_ID" "$SEEDS" "$TO_THRESHOLD" "$OUT" "$ARGS" "$LOAD_BEFORE" "$LOAD_AFTER" "$(nproc)" "$MSCV_CONFIG" <<'PY'
import csv, glob, json, os, statistics, sys
work, env, seeds, to_threshold, out, args, load0, load1, cores, mscv_config = sys.argv[1:11]
mscv_config = f" (MSCV with `--config {os.path.basename(mscv_config)}`)" if mscv_config else ""
seeds = [int(s) for s in seeds.split(",")]

def rows(d):
    return list(csv.DictReader(open(os.path.join(d, "metrics.csv"))))

def med(rs, col):
    vals = [float(r[col]) for r in rs[1:] if r.get(col, "") not in ("", "nan")]
    return statistics.median(vals) if vals else float("nan")

phases = [
    ("time/collect_s", "collect (physics and acting)"),
    ("time/replay_s", "replay: insert and assemble the batch"),
    ("time/model_value_s", "model and off-policy value fits (MSCV)"),
    ("time/update_s", "policy update (TRPO step; MSCV's with the embedding and G2)"),
    ("time/value_fit_s", "on-policy value fit (TRPO)"),
    ("time/eval_s", "evaluation"),
    ("time/other_s", "everything else"),
    ("time/iteration_s", "**whole iteration**"),
]
def fastest(algo):
    # the repeat whose whole iteration has the smallest median
    runs = [rows(d) for d in sorted(glob.glob(f"{work}/phases-{algo}-r*")) if os.path.isdir(d)]
    return min(runs, key=lambda rs: med(rs, "time/iteration_s")), len(runs)
(t, repeats), (m, _) = fastest("trpo"), fastest("mscv")
md = [f"# One iteration, phase by phase, and wall-clock to the threshold\n",
      f"`scripts/bench-iteration.sh {args}`\n",
      f"`learner --in-process` on {env}, paper settings (batch 5000), the default config of each "
      f"algorithm{mscv_config}. Medians over iterations 2-{len(t)} of seed {seeds[0]}, seconds, of the "
      f"fastest of {repeats} runs of each (TRPO and MSCV in turn); the first iteration is left "
      f"out because MSCV pretrains its model in it. {cores} cores; load average {load0} before "
      f"the runs, {load1} after.\n",
      "| phase | TRPO (s) | MSCV (s) |", "|---|---:|---:|"]
for col, name in phases:
    md.append(f"| {name} | {med(t, col):.3f} | {med(m, col):.3f} |")
ti, mi = med(t, "time/iteration_s"), med(m, "time/iteration_s")
tc, mc = med(t, "time/collect_s"), med(m, "time/collect_s")
first = float(m[0]["time/model_value_s"])
md.append("")
md.append(f"- MSCV / TRPO per iteration: **{mi / ti:.2f}** (goal <= 2).")
md.append(f"- Non-physics over physics: TRPO {(ti - tc) / tc:.2f}, MSCV {(mi - mc) / mc:.2f} (goal <= 1).")
md.append(f"- MSCV's first iteration trains for {first:.1f} s: pretraining plus the first round.")
if to_threshold == "1":
    def wall(p):
        a, b = open(p).read().split()
        return float(b) - float(a)
    md.append("\n## Wall-clock to the threshold, against sb3-contrib's TRPO\n")
    md.append("Each seed: our TRPO, our MSCV, then sb3-contrib's TRPO (one torch thread, "
              "`run_trpo.py`), one after the other. Seconds of wall-clock from the command to its "
              "exit at the first iteration whose batch return reaches the threshold (each stops "
              "there), and that iteration.\n")
    md.append("| seed | TRPO s (iters) | MSCV s (iters) | sb3 TRPO s (iters) | MSCV / TRPO | sb3 / TRPO | sb3 / MSCV |")
    md.append("|---|---:|---:|---:|---:|---:|---:|")
    ratios = {"trpo": [], "mscv": [], "ours": []}
    for s in seeds:
        cells, secs = [], {}
        for algo in ("trpo", "mscv"):
            d = f"{work}/wall-{algo}-s{s}"
            summary = json.load(open(os.path.join(d, "summary.json")))
            it = summary.get("iterations_to_threshold")
            secs[algo] = wall(d + ".wall") if it is not None else float("nan")
            cells.append(f"{secs[algo]:.0f} ({it})")
        sb = glob.glob(f"{work}/sb3/*_s{s}_summary.json")
        sbs = json.load(open(sb[0])) if sb else {}
        sb_it = sbs.get("reached_at_iteration")
        # the process's wall-clock, imports included, as ours includes start-up
        sb_secs = wall(f"{work}/sb3-s{s}.wall") if sb_it is not None else float("nan")
        cells.append(f"{sb_secs:.0f} ({sb_it})")
        for algo in ("trpo", "mscv"):
            ratios[algo].append(sb_secs / secs[algo])
        ratios["ours"].append(secs["mscv"] / secs["trpo"])
        md.append(f"| {s} | " + " | ".join(cells) + f" | {secs['mscv'] / secs['trpo']:.2f} | {sb_secs / secs['trpo']:.1f}x | {sb_secs / secs['mscv']:.1f}x |")
    md.append("")
    md.append(f"Median MSCV / TRPO wall-clock to the threshold: **{statistics.median(ratios['ours']):.2f}** (goal <= 1.5).")
    md.append(f"Median sb3 / ours: TRPO **{statistics.median(ratios['trpo']):.1f}x** (goal >= 10), "
              f"MSCV **{statistics.median(ratios['mscv']):.1f}x** (goal >= 5).")
text = "\n".join(md) + "\n"
open(out, "w").write(text)
print(text)
PY
echo "bench-iteration: wrote $OUT" >&2
