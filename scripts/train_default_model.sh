#!/usr/bin/env bash
# Reproduces the shipped default model (pnpgap_infer/assets/default.onnx) on a CPU.
# Data: synthetic orchard/cherry fields (train), another orchard seed (validation);
# held-out test fields use other seeds and another preset (see MODEL_CARD.md).
set -euo pipefail
OUT=${1:-runs/default}
THREADS=${THREADS:-1}
mkdir -p "$OUT/data"
pnpgap synth "$OUT/data" --preset orchard --seed 0 --sequences 4 --no-plot
pnpgap synth "$OUT/data" --preset cherry --seed 0 --no-plot
# Held-out test fields: never seen in training or validation.
pnpgap synth "$OUT/test" --preset orchard --seed 10 --no-plot
pnpgap synth "$OUT/test" --preset strawberry-tunnel --seed 11 --no-plot
TRAIN=(--data "$OUT/data/orchard-s0" --data "$OUT/data/orchard-s1" --data "$OUT/data/orchard-s2"
       --data "$OUT/data/cherry-s0" --val "$OUT/data/orchard-s3")
pnpgap train --preset cpu-small "${TRAIN[@]}" --set train.threads="$THREADS" --out "$OUT/slc"
pnpgap train --preset cpu-small "${TRAIN[@]}" --set train.threads="$THREADS" --no-slc --out "$OUT/noslc"
