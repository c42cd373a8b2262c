#!/usr/bin/env bash
# The training runs behind model_store/: I3 and I4 on each leave-one-out split and on all
# scenes (the production candidates), one thread each, two chains at a time on the 2-core
# machine (the exports follow: scripts/export_models.sh loo, all, slstm, table). Budgets are wall-clock minutes per run (a run stops at the first epoch
# boundary past its budget); every model's logs/history.json in model_store/ is the exact record.
# Usage: scripts/train_models.sh [stage]   stage: ssp (default: I3, I4, Social-LSTM) | ablation (ED)
#   | conf0 (I3 with the confidences held at the prior: --conf-weight 0, lr step 15 epochs;
#   runs/c0-i3-<split>, LOO_MINUTES (15) each, then all for ALL_MINUTES (45) in total)
set -euo pipefail
cd "$(dirname "$0")/.."
STAGE=${1:-ssp}
LOO=${LOO_MINUTES:-5}
ALL=${ALL_MINUTES:-12}
mkdir -p runs
train() {  # variant split minutes
  env PYTHONPATH=. .venv/bin/python -m ssp.cli train --split "$2" --variant "$1" \
    --epochs 100 --epoch-windows 1000 --max-minutes "$3" --lr 1e-4 --lr-step 4 \
    --vector-weight 0 --traj-weight 2 --bf16 --threads 1 --no-progress --resume --out "runs/$1-$2" \
    > "runs/$1-$2.out" 2>&1
}
ship() {  # variant split: export a leave-one-out run into model_store/ssp-<variant>-<split>
  OMP_NUM_THREADS=1 scripts/export_models.sh one "$1" "$2" > "runs/export-$1-$2.out" 2>&1
}
chain() {  # variant split...
  local v=$1; shift
  for s in "$@"; do
    if [[ $s == all ]]; then train "$v" all "$ALL"; else train "$v" "$s" "$LOO"; fi
  done
}
slstm() {  # split minutes (the Social-LSTM peer; slstm-all and slstm-eth: 8 min each)
  env PYTHONPATH=. .venv/bin/python -m ssp.cli train --split "$1" --variant slstm --epochs 40 \
    --max-minutes "$2" --threads 1 --no-progress --resume --out "runs/slstm-$1" \
    > "runs/slstm-$1.out" 2>&1
}
if [[ $STAGE == ssp ]]; then  # the Social-LSTM peers ran beside the two SSP chains
  chain i3 all eth hotel univ zara1 zara2 &
  chain i4 eth hotel univ zara1 zara2 all &
  ( for s in hotel univ zara1 zara2; do slstm "$s" "${SLSTM_MINUTES:-6}"; done ) &
  wait
fi
if [[ $STAGE == ablation ]]; then
  ( for s in eth hotel univ; do train ed "$s" "${ED_MINUTES:-4}"; done
    for s in eth hotel univ; do ship ed "$s"; done ) &
  ( for s in zara1 zara2; do train ed "$s" "${ED_MINUTES:-4}"; done
    for s in zara1 zara2; do ship ed "$s"; done ) &
  wait
fi
if [[ $STAGE == conf0 ]]; then
  c0() {  # split minutes
    env PYTHONPATH=. .venv/bin/python -m ssp.cli train --split "$1" --variant i3 \
      --epochs 100 --epoch-windows 1000 --max-minutes "$2" --lr 1e-4 --lr-step 15 \
      --conf-weight 0 --vector-weight 0 --traj-weight 2 --bf16 --threads 1 --no-progress \
      --resume --out "runs/c0-i3-$1" >> "runs/c0-i3-$1.out" 2>&1
  }
  ( for s in eth hotel univ; do c0 "$s" "${LOO_MINUTES:-15}"; done ) &
  ( for s in zara1 zara2; do c0 "$s" "${LOO_MINUTES:-15}"; done; c0 all "${ALL_MINUTES:-45}" ) &
  wait
fi
