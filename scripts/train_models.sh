#!/usr/bin/env bash
# The training runs behind model_store/ (one thread each, two at a time on the 2-core machine):
# the production model on all scenes, then the five leave-one-out models. The budgets are what
# these models got in the session that trained them; runs were stopped by hand to free the CPU
# for exports, so each model's logs/history.json is the exact record (epochs of 2000 windows:
# all 4, eth 3, hotel 3, univ 3, zara1 3, zara2 1; model selection on val kept the best epoch).
# Usage: scripts/train_models.sh [variant]
set -euo pipefail
cd "$(dirname "$0")/.."
V=${1:-i3}
mkdir -p runs
train() {  # split minutes
  env PYTHONPATH=. .venv/bin/python -m ssp.cli train --split "$1" --variant "$V" --epochs 40 \
    --epoch-windows 2000 --max-minutes "$2" --lr 5e-4 --lr-step 3 --bf16 --threads 1 \
    --no-progress --out "runs/$V-$1" > "runs/$V-$1.out" 2>&1
}
( train all 23; train hotel 11; train zara1 9 ) &
( train eth 11; train univ 9; train zara2 4 ) &
wait
