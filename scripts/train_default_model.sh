#!/usr/bin/env bash
# Reproduces the shipped default model (pnpgap_infer/assets/default.onnx) on a CPU, and the
# figures of its model card (pnpgap_infer/assets/MODEL_CARD.md).
#
# Data: scripts/default_model_data.sh (36 randomised training fields of 9 presets and 5
# sensors, 3 validation fields, held-out test fields of all 10 presets; the citrus-hedgerow
# preset and the os0-128 sensor appear only in the test fields).
# Recipe: --preset cpu-small + scripts/default_model.yaml.
# Each run writes last.pt every epoch; rerunning this script resumes an interrupted run exactly.
#
# Usage: scripts/train_default_model.sh [OUT_DIR]   (THREADS=2: two cores per training run)
set -euo pipefail
OUT=${1:-runs/default}
THREADS=${THREADS:-1}
HERE=$(cd "$(dirname "$0")" && pwd)

[[ -d "$OUT/train" && -d "$OUT/val" ]] || "$HERE/default_model_data.sh" "$OUT" train
[[ -d "$OUT/test" ]] || "$HERE/default_model_data.sh" "$OUT" test

TRAIN=()
for folder in "$OUT"/train/*/; do TRAIN+=(--data "${folder%/}"); done
for folder in "$OUT"/val/*/; do TRAIN+=(--val "${folder%/}"); done
COMMON=(--preset cpu-small --config "$HERE/default_model.yaml" --set train.threads="$THREADS")
resume_flag() { if [[ -f "$1/last.pt" ]]; then echo --resume; fi; }

# With SLC (the paper's PointNetPGAP-SLC) and without it, same data, seed and budget.
pnpgap train "${COMMON[@]}" "${TRAIN[@]}" --out "$OUT/slc" $(resume_flag "$OUT/slc")
pnpgap train "${COMMON[@]}" "${TRAIN[@]}" --no-slc --out "$OUT/noslc" $(resume_flag "$OUT/noslc")
python "$HERE/untrained_checkpoint.py" "$OUT/untrained/best.pt" --num-points 2048

for run in slc noslc untrained; do
  pnpgap export "$OUT/$run/best.pt" -o "$OUT/$run/$run.onnx"
done
# int8 variant: kept only if its Recall@1 on a validation field is within 1 point of fp32.
pnpgap export "$OUT/slc/best.pt" -o "$OUT/slc/slc.int8.onnx" --precision int8 \
    --held-out "$OUT/val/orchard-s500-r" || echo "int8 refused (recall dropped by more than 1 point)"

# Every method on the held-out fields, side by side (the model card's table).
for split in test test-os0; do
  pnpgap bench retrieval --data "$OUT/$split" --no-train --onnx-model "$OUT/slc/slc.onnx" \
      --baselines untrained,scancontext,scancontext-exhaustive,rerank,pipeline \
      --out "$OUT/bench-$split"
done
