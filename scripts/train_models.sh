#!/usr/bin/env bash
# The training runs behind model_store/: I3 and I4 on each leave-one-out split and on all
# scenes (the production model), one thread each, two at a time on the 2-core machine, then
# the ED ablation and the Social-LSTM peers. Budgets are wall-clock minutes per run (a run
# stops at the first epoch boundary past its budget); every run's logs/history.json in
# model_store/ is the exact record. Usage: scripts/train_models.sh [stage]
#   stage: ssp (I3 + I4, default), ablation (ED + Social-LSTM), all
set -euo pipefail
cd "$(dirname "$0")/.."
STAGE=${1:-ssp}
LOO=${LOO_MINUTES:-11}
ALL=${ALL_MINUTES:-22}
mkdir -p runs
train() {  # variant split minutes [extra args]
  local v=$1 s=$2 m=$3; shift 3
  env PYTHONPATH=. .venv/bin/python -m ssp.cli train --split "$s" --variant "$v" \
    --epochs 100 --epoch-windows 1000 --max-minutes "$m" --lr 5e-4 --lr-step 4 --bf16 \
    --threads 1 --no-progress --out "runs/$v-$s" "$@" > "runs/$v-$s.out" 2>&1
}
if [[ $STAGE == ssp || $STAGE == all ]]; then
  ( for s in all eth hotel univ zara1 zara2; do
      train i3 "$s" "$([[ $s == all ]] && echo "$ALL" || echo "$LOO")"; done ) &
  ( for s in eth hotel univ zara1 zara2 all; do
      train i4 "$s" "$([[ $s == all ]] && echo "$ALL" || echo "$LOO")"; done ) &
  wait
fi
slstm() {  # split minutes (the Social-LSTM peer; slstm-all and slstm-eth: 8 min each)
  env PYTHONPATH=. .venv/bin/python -m ssp.cli train --split "$1" --variant slstm --epochs 40 \
    --max-minutes "$2" --threads 1 --no-progress --out "runs/slstm-$1" > "runs/slstm-$1.out" 2>&1
}
if [[ $STAGE == ablation || $STAGE == all ]]; then
  ( for s in eth hotel univ zara1 zara2; do train ed "$s" "${ED_MINUTES:-6}"; done ) &
  ( for s in hotel univ zara1 zara2; do slstm "$s" "${SLSTM_MINUTES:-6}"; done ) &
  wait
fi
