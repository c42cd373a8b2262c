#!/usr/bin/env bash
# The ablation of issue "predictions worth calling" (docs/accuracy.md): every trunk variant (ED,
# I1, I2, I3, I4) and the agent-only head (no dense features) with the agent read-out, on all
# five leave-one-out splits, at one equal budget per run (MINUTES, default 12), seeds 0 and 1
# for I3 and I4; two chains at a time, one thread each, resumable
# (runs/abl-<variant>-<split>-s<seed>). Not run yet: ~40 runs, about 4 hours on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
MINUTES=${MINUTES:-12}
one() {  # variant seed split [extra flags]
  local v=$1 seed=$2 s=$3; shift 3
  local tag="-s$seed"
  [[ $* == *--no-context* ]] && tag="-agentonly-s$seed"
  MINUTES=$MINUTES VARIANT=$v SEED=$seed TAG="$tag" EXTRA="$*" \
    scripts/train_readout.sh "$s"
}
chain_a() {
  for s in eth hotel univ zara1 zara2; do
    one ed 0 "$s"; one i1 0 "$s"; one i3 0 "$s"; one i3 1 "$s"; one i3 0 "$s" --no-context
  done
}
chain_b() {
  for s in eth hotel univ zara1 zara2; do
    one i2 0 "$s"; one i4 0 "$s" --scale-aug 0; one i4 1 "$s" --scale-aug 0
  done
}
chain_a &
chain_b &
wait
