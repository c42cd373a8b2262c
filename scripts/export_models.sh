#!/usr/bin/env bash
# Export the checkpoints of scripts/train_models.sh into model_store/ (decoder thresholds tuned
# on each split's val files, test metrics in each manifest, training logs beside the model),
# choose the production model ssp-all between I3 and I4 on the val files, then write the
# accuracy table. Usage: scripts/export_models.sh [what]
#   what: loo (every runs/<v>-<split>; I3 from runs/c0-i3-<split> where present) |
#   one VARIANT SPLIT | all | slstm | table |
#   readout [SPLIT...] (the agent read-out runs of scripts/train_readout.sh: runs/agent-i3-<split> ->
#   model_store/ssp-<split>, runs/agent-i3-all -> model_store/ssp-all; covariances calibrated on
#   each split's val files)
set -euo pipefail
cd "$(dirname "$0")/.."
WHAT=${1:-loo}
SSP="env PYTHONPATH=. .venv/bin/python -m ssp.cli"
ship() {  # run-dir model-dir [export args]
  local run=$1 dst=$2; shift 2
  $SSP export --force "$run/best.pt" "$dst" "$@"  # re-exports replace the model
  mkdir -p "$dst/logs"
  cp "$run/train.log" "$run/history.json" "$dst/logs/"
}
if [[ $WHAT == loo ]]; then
  for v in ed i3 i4; do
    for s in eth hotel univ zara1 zara2; do
      run=runs/$v-$s
      # the shipped I3 models are the conf0 runs (scripts/train_models.sh conf0) where present
      [[ $v == i3 && -f runs/c0-i3-$s/best.pt ]] && run=runs/c0-i3-$s
      [[ -f $run/best.pt ]] && ship "$run" "model_store/ssp-$v-$s" --tune-decoder
    done
  done
fi
if [[ $WHAT == one ]]; then
  ship "runs/$2-$3" "model_store/ssp-$2-$3" --tune-decoder
fi
if [[ $WHAT == all ]]; then
  # every candidate run on all scenes (runs/<v>-all: i3, i4, c0-i3) is exported to a scratch
  # directory; the lowest val ADE becomes ssp-all (REUSE_EXPORTS=1 keeps existing exports)
  cands=()
  for v in i3 i4 c0-i3; do
    [[ -f runs/$v-all/best.pt ]] || continue
    cands+=("$v")
    if [[ ${REUSE_EXPORTS:-0} != 1 || ! -f runs/export-$v-all/manifest.json ]]; then
      ship "runs/$v-all" "runs/export-$v-all" --name ssp-all --tune-decoder
    fi
  done
  # one pass over the candidates' manifests: the choice, recorded with the numbers behind it
  best=$(CANDS="${cands[*]}" env PYTHONPATH=. .venv/bin/python - <<'PY'
import json, os
sel = {v: json.load(open(f"runs/export-{v}-all/manifest.json"))["metrics"]["val_files"]
       for v in os.environ["CANDS"].split()}
best = min(sel, key=lambda v: sel[v]["ade"])
with open("runs/export-selection.json", "w") as f:
    json.dump({"rule": "lowest ADE on the val files of all scenes (scripts/export_models.sh all)",
               "candidates": {v: {k: m[k] for k in ("ade", "fde", "fallback", "windows")}
                              for v, m in sel.items()}, "chosen": best}, f, indent=1)
    f.write("\n")
print(best)
PY
)
  rm -rf model_store/ssp-all && cp -r "runs/export-$best-all" model_store/ssp-all
  cp runs/export-selection.json model_store/ssp-all/logs/selection.json
  echo "ssp-all <- $best"
fi
if [[ $WHAT == readout ]]; then
  splits=("${@:2}")
  [[ ${#splits[@]} -gt 0 ]] || splits=(eth hotel univ zara1 zara2 all)
  for s in "${splits[@]}"; do
    [[ -f runs/agent-i3-$s/best.pt ]] || continue
    rm -rf "model_store/ssp-$s"
    ship "runs/agent-i3-$s" "model_store/ssp-$s" --name "ssp-$s"
  done
fi
if [[ $WHAT == slstm ]]; then
  for s in hotel univ zara1 zara2; do
    [[ -f runs/slstm-$s/best.pt ]] && ship "runs/slstm-$s" "model_store/slstm-$s"
  done
fi
if [[ $WHAT == table ]]; then
  env PYTHONPATH=. .venv/bin/python scripts/accuracy_table.py > docs/accuracy.md
fi
