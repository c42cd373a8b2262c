#!/usr/bin/env bash
# Reproduce the committed models: the production model (all scenes) on one core and the five
# leave-one-out models one after another on the other core. Logs in runs/<variant>-<split>/.
# Usage: scripts/train_models.sh [variant] [prod_minutes] [loo_minutes]
set -euo pipefail
cd "$(dirname "$0")/.."
V=${1:-i3}; PROD_MIN=${2:-100}; LOO_MIN=${3:-20}
SSP="env PYTHONPATH=. .venv/bin/python -m ssp.cli"
mkdir -p runs
$SSP train --split all --variant "$V" --epochs 60 --epoch-windows 2000 --max-minutes "$PROD_MIN" \
  --lr 5e-4 --lr-step 8 --bf16 --threads 1 --no-progress --out "runs/$V-all" > "runs/$V-all.out" 2>&1 &
for s in eth hotel univ zara1 zara2; do
  $SSP train --split "$s" --variant "$V" --epochs 40 --epoch-windows 2000 --max-minutes "$LOO_MIN" \
    --lr 5e-4 --lr-step 3 --bf16 --threads 1 --no-progress --out "runs/$V-$s" > "runs/$V-$s.out" 2>&1
done
wait
