#!/usr/bin/env bash
# The ablation of issue "predictions worth calling" (docs/accuracy.md, "Ablation"): every trunk
# variant (ED, I1, I2, I3, I4) and the agent-only head (no dense features, so no neighbours and
# no scene) with the agent read-out, on all five leave-one-out splits, seeds 0 and 1 for I3 and
# I4. One equal budget per run, counted in optimiser steps so that a busy machine changes the
# time a run takes and not its result: EPOCHS (default 4) x 100 steps of 16 windows, the rest of
# the recipe as scripts/train_readout.sh (I4 without scale augmentation: its semantic maps are not
# rescaled). Each run is exported with its test metrics (whole set, interaction subset,
# calibration) to runs/abl-<variant>-<split>[-agentonly]-s<seed>/export; two runs at a time, one
# thread each, in an order that completes whole rows first; every run resumable and skipped once
# exported. `python scripts/ablation_table.py` prints the table.
# Usage: scripts/ablation_readout.sh [JOBS...]   (a job is "variant seed split [flags]")
#   PARALLEL (2) runs at a time; BF16= (set and empty) trains in fp32 instead of bf16 autocast, for
#   CPUs without bf16 matrix units (bf16 autocast is ~5x slower than fp32 on an AMD EPYC without them: README "Training")
set -euo pipefail
cd "$(dirname "$0")/.."
EPOCHS=${EPOCHS:-4}
SSP="env PYTHONPATH=. .venv/bin/python -m ssp.cli"
SPLITS=(eth hotel univ zara1 zara2)
one() {  # variant seed split [extra flags]
  local v=$1 seed=$2 s=$3; shift 3
  local tag="-s$seed"
  [[ $* == *--no-context* ]] && tag="-agentonly-s$seed"
  local run="runs/abl-$v-$s$tag"
  [[ -f $run/export/manifest.json ]] && return 0
  mkdir -p "$run"
  local aug=0.15
  [[ $v == i4 ]] && aug=0
  $SSP train --readout agent --split "$s" --variant "$v" --seed "$seed" --epochs "$EPOCHS" \
    --epoch-windows 1600 --val-windows 300 --batch-size 16 --lr 1e-3 --lr-step 8 \
    --lr-gamma 0.5 --nll-weight 0.2 --scale-aug "$aug" ${BF16---bf16} --threads 1 --no-progress \
    --resume --out "$run" "$@" > "$run.out" 2>&1
  $SSP export --force --threads 1 "$run/best.pt" "$run/export" --name "abl-$v-$s$tag" \
    >> "$run.out" 2>&1
}
export -f one
export EPOCHS SSP
jobs=()
if [[ $# -gt 0 ]]; then
  jobs=("$@")
else
  for row in "i3 0" "ed 0" "i4 0" "i3 0 --no-context" "i1 0" "i2 0" "i3 1" "i4 1"; do
    for s in "${SPLITS[@]}"; do
      read -r v seed flags <<< "$row"
      jobs+=("$v $seed $s ${flags:-}")
    done
  done
fi
printf '%s\n' "${jobs[@]}" | xargs -P "${PARALLEL:-2}" -I{} bash -c 'one {}'
