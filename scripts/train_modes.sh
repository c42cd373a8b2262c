#!/usr/bin/env bash
# The mode heads behind model_store/ssp-<split> and ssp-all (ssp.models.ssp.modes, issue 30):
# each split's exported agent read-out is the frozen base (--base model_store/ssp-<split>), its
# features are computed once (runs/modes-<split>/features.pt), the head trains for MINUTES, and
# the best val epoch is exported over the base (calibrated on val, scored on test) with its
# training log copied to model_store/ssp-<split>/logs/modes/. Two chains at a time on the 2-core
# machine, one thread each; every run is resumable (--resume continues runs/modes-<split>/last.pt).
# Usage: scripts/train_modes.sh [split ...]   (default: all six, as two chains)
#   MINUTES (5, or the number in runs/modes.minutes when that file exists) per run,
#   PYTHON (.venv/bin/python), SEED (0), EXTRA (more `ssp train` flags)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
SEED=${SEED:-0}
mkdir -p runs
train() {  # split
  local out="runs/modes-$1" base="model_store/ssp-$1" minutes
  minutes=$(cat runs/modes.minutes 2>/dev/null || echo "${MINUTES:-8}")
  env PYTHONPATH=. "$PYTHON" -m ssp.cli train --readout modes --split "$1" --base "$base" \
    --seed "$SEED" --components 20 --rank 8 --aug-passes 1 --scale-aug 0.15 --epochs 60 \
    --batch-size 512 --lr 1e-3 --lr-step 15 --lr-gamma 0.5 --nll-weight 0.1 --ce-weight 1.0 \
    --threads 1 --max-minutes "$minutes" --no-progress --resume --out "$out" ${EXTRA:-} \
    > "$out.out" 2>&1
  env PYTHONPATH=. "$PYTHON" -m ssp.cli export "$out/best.pt" "$base" --force --threads 1 \
    > "$out.export.out" 2>&1
  mkdir -p "$base/logs/modes"
  cp "$out/history.json" "$out/train.log" "$base/logs/modes/"
}
chain() { for s in "$@"; do train "$s"; done; }
if [[ $# -gt 0 ]]; then
  chain "$@"
else
  chain eth univ zara2 &
  chain hotel zara1 all &
  wait
fi
