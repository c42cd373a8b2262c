#!/usr/bin/env bash
# The agent read-out runs behind model_store/ssp-<split> and ssp-all (ssp.models.ssp.readout, issue
# "predictions worth calling"): I3 trunk + agent head, two chains at a time on the 2-core
# machine, one thread each, every run resumable (--resume continues runs/agent-i3-<split>/last.pt;
# raise MINUTES to train on). Budgets are wall-clock minutes per run, checked every step.
# Usage: scripts/train_readout.sh [split ...]   (default: all six, as two chains)
#   MINUTES (42) per run, VARIANT (i3), SEED (0), EXTRA (more `ssp train` flags), TAG (run suffix),
#   BF16= (set and empty) for fp32 on CPUs without bf16 matrix units (README, "Training")
set -euo pipefail
cd "$(dirname "$0")/.."
MINUTES=${MINUTES:-42}
VARIANT=${VARIANT:-i3}
SEED=${SEED:-0}
TAG=${TAG:-}
mkdir -p runs
train() {  # split
  local out="runs/agent-${VARIANT}-$1${TAG}"
  env PYTHONPATH=. .venv/bin/python -m ssp.cli train --readout agent --split "$1" \
    --variant "$VARIANT" --seed "$SEED" --epochs 200 --epoch-windows 1600 --val-windows 300 \
    --batch-size 16 --lr 1e-3 --lr-step 8 --lr-gamma 0.5 --nll-weight 0.2 --scale-aug 0.15 \
    ${BF16---bf16} --threads 1 --max-minutes "$MINUTES" --no-progress --resume --out "$out" \
    ${EXTRA:-} > "$out.out" 2>&1
}
chain() { for s in "$@"; do train "$s"; done; }
if [[ $# -gt 0 ]]; then
  chain "$@"
else
  chain eth zara1 zara2 &
  chain univ hotel all &
  wait
fi
