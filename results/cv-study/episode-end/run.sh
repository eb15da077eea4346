#!/usr/bin/env bash
# Where episodes end: the numbers of results/cv-study/README.md, section 4.
# Usage: results/cv-study/episode-end/run.sh [quality|exact|curves|budget|all]   (from the repository root,
# after `cargo build --release --workspace`; BIN=target/debug for a dev build)
# Checkpoints go to $STUDY (default /tmp/study); the CSVs and curves into this folder.
set -euo pipefail
BIN="${BIN:-target/release}"
STUDY="${STUDY:-/tmp/study}"
OUT=results/cv-study/episode-end
what="${1:-all}"

checkpoint() { # task iterations
  local dir="$STUDY/$1-i$2"
  [ -d "$dir/checkpoints/$(printf "iter-%06d" "$2")" ] && return 0
  "$BIN/learner" --in-process --env "$1" --algo mscv --seed 0 --iterations "$2" \
    --checkpoint-every "$2" --eval-every 0 --no-progress --run-dir "$dir" >/dev/null
}

quality() { # task iteration
  local task="$1" it="$2" dir="$STUDY/$1-i$2"
  checkpoint "$task" "$it"
  # The default family (refined: GAE signal, optimal eta, refined value), paired with itself
  # without the control variate: cv_bias_z2 ~ 1.04 (50 batches) where the control variate is
  # unbiased.
  "$BIN/gradient-quality" --run-dir "$dir" --at "$it" --sizes 5000 --batches 50 \
    --reference-batches 60 --paired nocv \
    --variant mc:algo=trpo,gae_lambda=1 --variant trpo:algo=trpo \
    --variant nocv:control_variate=false --variant realized \
    --variant imagine:episode_end=imagine --variant continuation:episode_end=continuation \
    --variant imagine-fresh1:episode_end=imagine,noise=fresh,draws=1 \
    --variant imagine-fresh4:episode_end=imagine,noise=fresh,draws=4 \
    --variant imagine-fresh16:episode_end=imagine,noise=fresh,draws=16 \
    --out "$OUT/quality-$task-iter$it.csv"
  # The paper's estimator (k-step signal, paper eta rule, value not refined), where the control
  # variate carries most of the signal's variance.
  local p="signal=kstep,eta_rule=paper,refine_value=false"
  "$BIN/gradient-quality" --run-dir "$dir" --at "$it" --sizes 5000 --batches 50 \
    --reference-batches 60 --paired paper-nocv \
    --variant mc:algo=trpo,gae_lambda=1 --variant "paper-nocv:$p,control_variate=false" \
    --variant "paper:$p" --variant "paper-imagine:$p,episode_end=imagine" \
    --variant "paper-continuation:$p,episode_end=continuation" \
    --out "$OUT/quality-$task-iter$it-paper.csv"
}

exact() { # the perfect model at Hopper's iteration-3 checkpoint: 30 batches (a step of the
  # simulator's forward differences costs ~25x the learned model's)
  checkpoint Hopper-v5 3
  local dir="$STUDY/Hopper-v5-i3"
  "$BIN/gradient-quality" --run-dir "$dir" --at 3 --sizes 5000 --batches 30 \
    --reference-batches 60 --paired nocv \
    --variant mc:algo=trpo,gae_lambda=1 --variant nocv:control_variate=false \
    --variant imagine:episode_end=imagine --variant continuation:episode_end=continuation \
    --variant exact-imagine:episode_end=imagine,model=exact \
    --variant exact-continuation:episode_end=continuation,model=exact \
    --out "$OUT/quality-Hopper-v5-iter3-exact.csv"
  local p="signal=kstep,eta_rule=paper,refine_value=false"
  "$BIN/gradient-quality" --run-dir "$dir" --at 3 --sizes 5000 --batches 30 \
    --reference-batches 60 --paired paper-nocv \
    --variant mc:algo=trpo,gae_lambda=1 --variant "paper-nocv:$p,control_variate=false" \
    --variant "paper-continuation:$p,episode_end=continuation" \
    --variant "paper-exact-continuation:$p,episode_end=continuation,model=exact" \
    --out "$OUT/quality-Hopper-v5-iter3-paper-exact.csv"
  # Reacher, the task that never terminates: both families in one run (paper rows paired with
  # the default's eta = 0 only for the file's shape; their bias columns mean nothing)
  checkpoint Reacher-v5 3
  "$BIN/gradient-quality" --run-dir "$STUDY/Reacher-v5-i3" --at 3 --sizes 5000 --batches 30 \
    --reference-batches 60 --paired nocv \
    --variant mc:algo=trpo,gae_lambda=1 --variant nocv:control_variate=false \
    --variant continuation:episode_end=continuation \
    --variant exact-continuation:episode_end=continuation,model=exact \
    --variant "paper-nocv:$p,control_variate=false" \
    --variant "paper:$p,episode_end=imagine" \
    --variant "paper-exact:$p,episode_end=imagine,model=exact" \
    --out "$OUT/quality-Reacher-v5-iter3-exact.csv"
}

budget() { # Walker2d's model error and corr with the budget per step, and with its former one
  for b in per-batch per-step; do
    local cfg=()
    [ "$b" = per-batch ] && cfg=(--config results/cv-study/configs/walker-budget-per-batch.toml)
    "$BIN/learner" --in-process --env Walker2d-v5 --algo mscv --seed 0 --iterations 12 \
      --batch-steps 25000 --eval-every 0 --no-progress --checkpoint-every 100 "${cfg[@]}" \
      --run-dir "$OUT/walker-budget/$b" --restart >/dev/null
  done
}

curves() { # config name
  "$BIN/table1" --config "results/cv-study/configs/$1.toml" --algos mscv --tasks Hopper-v5 \
    --seeds 0,1,2 --jobs 1 --eval-every 0 --out "results/cv-study/curves/$1"
}

case "$what" in
  quality|exact|curves|budget|all) ;;
  *) echo "usage: $0 [quality|exact|curves|budget|all]" >&2; exit 2 ;;
esac
if [ "$what" = quality ] || [ "$what" = all ]; then
  quality Hopper-v5 3
  quality Walker2d-v5 3
  quality Reacher-v5 3
  quality Hopper-v5 20
fi
if [ "$what" = exact ] || [ "$what" = all ]; then
  exact
fi
if [ "$what" = curves ] || [ "$what" = all ]; then
  for c in refined-imagine refined-continuation paper-imagine paper-continuation \
    refined-continuation-exact; do
    curves "$c"
  done
fi
if [ "$what" = curves ] || [ "$what" = all ]; then
  # one build for the three rows that are compared in section 4.4's last table
  curves refined-realized
  "$BIN/table1" --config results/cv-study/configs/refined-continuation.toml --algos mscv \
    --tasks Hopper-v5 --seeds 0,1,2 --jobs 1 --eval-every 0 \
    --out results/cv-study/curves/refined-continuation-rebuild
  "$BIN/table1" --algos trpo --tasks Hopper-v5 --seeds 0,1,2 --jobs 1 --eval-every 0 \
    --out results/cv-study/curves/trpo-episode-end-build
fi
if [ "$what" = budget ] || [ "$what" = all ]; then
  budget
fi
