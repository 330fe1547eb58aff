#!/usr/bin/env bash
# Reproduces the shipped default model (pnpgap_infer/assets/default.onnx) on a CPU, and the
# figures of its model card (pnpgap_infer/assets/MODEL_CARD.md).
# Data: synthetic orchard/cherry fields (train), another orchard seed (validation); the
# held-out test fields use other seeds and, for one, another preset (strawberry tunnel).
# Usage: scripts/train_default_model.sh [OUT_DIR]   (THREADS=2 to use two cores per run)
set -euo pipefail
OUT=${1:-runs/default}
THREADS=${THREADS:-1}
mkdir -p "$OUT"
pnpgap synth "$OUT/data" --preset orchard --seed 0 --sequences 4 --no-plot
pnpgap synth "$OUT/data" --preset cherry --seed 0 --no-plot
pnpgap synth "$OUT/test" --preset orchard --seed 10 --no-plot
pnpgap synth "$OUT/test" --preset strawberry-tunnel --seed 11 --no-plot

TRAIN=(--data "$OUT/data/orchard-s0" --data "$OUT/data/orchard-s1" --data "$OUT/data/orchard-s2"
       --data "$OUT/data/cherry-s0" --val "$OUT/data/orchard-s3")
# The shipped model was trained with cpu-small as it was then (per-tuple negatives, float32
# cache, shuffled points, torch's default AdamW kernel); these pin those values, the same ones
# `pnpgap bench train` times as "before" (training/config.py CPU_SMALL_BEFORE).
BEFORE=(--set data.cache_dtype=float32 --set data.shuffle_points=true --set loss.pool_negatives=3
        --set train.batch_tuples=8 --set train.max_steps_per_epoch=40
        --set train.optimizer_impl=default)
COMMON=(--preset cpu-small "${BEFORE[@]}" --set train.threads="$THREADS" --set train.epochs=60
        --set train.patience=15)
# Each run writes last.pt every epoch; rerunning this script resumes an interrupted run exactly.
resume_flag() { if [[ -f "$1/last.pt" ]]; then echo --resume; fi; }
# With SLC (the shipped model); segment labels shared across fields: "row k" is one class.
pnpgap train "${COMMON[@]}" "${TRAIN[@]}" --set data.segment_labels=shared --out "$OUT/slc" \
    $(resume_flag "$OUT/slc")
# The same without SLC, and an untrained network, for the model card's comparison.
pnpgap train "${COMMON[@]}" "${TRAIN[@]}" --no-slc --out "$OUT/noslc" $(resume_flag "$OUT/noslc")
python scripts/untrained_checkpoint.py "$OUT/untrained/best.pt" --num-points 2048

for run in slc noslc untrained; do
  pnpgap export "$OUT/$run/best.pt" -o "$OUT/$run/$run.onnx"
done
# int8 variant: kept only if its Recall@1 on the validation field is within 1 point of fp32.
pnpgap export "$OUT/slc/best.pt" -o "$OUT/slc/slc.int8.onnx" --precision int8 \
    --held-out "$OUT/data/orchard-s3" || echo "int8 refused (recall dropped by more than 1 point)"

pnpgap eval "$OUT/test" --model "$OUT/slc/slc.onnx" --model "$OUT/noslc/noslc.onnx" \
    --model "$OUT/untrained/untrained.onnx" --json "$OUT/test_results.json" --plots "$OUT/plots"
