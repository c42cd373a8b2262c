#!/usr/bin/env bash
# Export the trained checkpoints of scripts/train_models.sh into model_store/ (decoder thresholds
# tuned on each split's val files, test metrics in each manifest), then write the accuracy table.
set -euo pipefail
cd "$(dirname "$0")/.."
V=${1:-i3}
SSP="env PYTHONPATH=. .venv/bin/python -m ssp.cli"
$SSP export "runs/$V-all/best.pt" model_store/ssp-all --tune-decoder
for s in eth hotel univ zara1 zara2; do
  $SSP export "runs/$V-$s/best.pt" "model_store/ssp-$V-$s" --tune-decoder
done
for s in eth hotel univ zara1 zara2; do mkdir -p "model_store/ssp-$V-$s/logs"; done
mkdir -p model_store/ssp-all/logs
cp "runs/$V-all/train.log" "runs/$V-all/history.json" model_store/ssp-all/logs/
for s in eth hotel univ zara1 zara2; do
  cp "runs/$V-$s/train.log" "runs/$V-$s/history.json" "model_store/ssp-$V-$s/logs/"
done
env PYTHONPATH=. .venv/bin/python scripts/accuracy_table.py --variant "$V" > docs/accuracy.md
