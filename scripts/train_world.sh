#!/usr/bin/env bash
# The read-out on ETH/UCY plus the converted OpenTraj datasets (split `world`, the candidate for
# model_store/ssp-all) and its leave-one-dataset-out runs (splits `lodo-<dataset>`, scored by
# scripts/lodo_table.py), all fine-tuned the same way from the ETH/UCY-only ssp-all (--init): the
# agent head only (--freeze-trunk), two chains at a time on the 2-core machine, one thread each,
# every run resumable (--resume continues runs/<split>/last.pt; raise MINUTES to train on).
# Budgets are wall-clock minutes per run, checked every step.
# Usage: scripts/train_world.sh [split ...]   (default: world and the five lodo-* as two chains)
#   MINUTES (20) per run, INIT (model_store/ssp-all), SEED (0), LR (3e-4), TAG (run suffix),
#   EXTRA (more `ssp train` flags)
set -euo pipefail
cd "$(dirname "$0")/.."
MINUTES=${MINUTES:-20}
INIT=${INIT:-model_store/ssp-all}
SEED=${SEED:-0}
LR=${LR:-3e-4}
TAG=${TAG:-}
mkdir -p runs
train() {  # split
  local out="runs/$1${TAG}"
  env PYTHONPATH=. .venv/bin/python -m ssp.cli train --readout agent --split "$1" \
    --variant i3 --init "$INIT" --freeze-trunk --seed "$SEED" --epochs 40 \
    --epoch-windows 1600 --val-windows 300 --batch-size 16 --lr "$LR" --lr-step 8 \
    --lr-gamma 0.5 --nll-weight 0.2 --scale-aug 0.15 --threads 1 --max-minutes "$MINUTES" \
    --no-progress --resume --out "$out" ${EXTRA:-} > "$out.out" 2>&1
}
chain() { for s in "$@"; do train "$s"; done; }
if [[ $# -gt 0 ]]; then
  chain "$@"
else
  chain world lodo-gc lodo-hermes &
  chain lodo-edinburgh lodo-wildtrack lodo-citr &
  wait
fi
