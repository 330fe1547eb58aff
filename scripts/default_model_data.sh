#!/usr/bin/env bash
# The synthetic fields of the shipped default model: training, validation and held-out test.
#
# 36 training fields (9 presets, 3 to 5 each). Kept out of training entirely: the citrus-hedgerow
# preset and the os0-128 sensor (both appear only in the test fields). Every field is drawn
# with --randomize (field geometry, sensor mount, noise, route) from its own seed; no seed is
# shared between the three splits.
# Training fields use 0.5 scans per metre (half the scans, same places), and the 64/128-beam
# units run in their real lower-column modes (HDL-64E 1024, OS1-128 512 columns), which keeps a
# field to about one CPU minute. Test fields are full density, full columns.
#
# Usage: scripts/default_model_data.sh OUT_DIR [train|test|all]   (JOBS=2 fields in parallel)
set -euo pipefail
OUT=${1:?usage: default_model_data.sh OUT_DIR [train|test|all]}
WHAT=${2:-all}
JOBS=${JOBS:-2}

TRAIN_PRESETS=(orchard cherry strawberry-tunnel apple-young apple-leafoff vineyard
               olive-hedgerow strawberry-tabletop strawberry-beds)
ALL_PRESETS=("${TRAIN_PRESETS[@]}" citrus-hedgerow)
# Three fields per training preset; the sensors rotate so each preset sees several units.
TRAIN_SENSORS=(vlp-32c vlp-16 hdl-64e os1-128 vlp-32c livox-mid70 hdl-64e vlp-16 os1-128)

columns() {
  case "$1" in
    hdl-64e) echo "--azimuth-steps 1024" ;;
    os1-128) echo "--azimuth-steps 512" ;;
    *) echo "" ;;
  esac
}

jobs_file=$(mktemp)
trap 'rm -f "$jobs_file"' EXIT
if [[ $WHAT == train || $WHAT == all ]]; then
  # Two rounds over the presets, the sensors rotating on across both: three fields each from
  # seed 100, then a second round cut at nine fields (seeds 200-208: two each of orchard,
  # cherry, strawberry-tunnel and apple-young, one apple-leafoff).
  k=0
  training_round() {  # first seed, fields per preset, last seed
    local seed=$1 preset n
    for preset in "${TRAIN_PRESETS[@]}"; do
      for ((n = 0; n < $2; n++)); do
        ((seed <= $3)) || return 0
        sensor=${TRAIN_SENSORS[$((k % ${#TRAIN_SENSORS[@]}))]}
        echo "$OUT/train --preset $preset --sensor $sensor $(columns "$sensor") --seed $seed" \
          "--scans-per-meter 0.5" >>"$jobs_file"
        seed=$((seed + 1))
        k=$((k + 1))
      done
    done
  }
  training_round 100 3 126
  training_round 200 2 208
  # Validation (model selection only): three presets, unseen seeds, the most common sensor.
  echo "$OUT/val --preset orchard --sensor vlp-32c --seed 500 --scans-per-meter 0.5" >>"$jobs_file"
  echo "$OUT/val --preset vineyard --sensor vlp-32c --seed 501 --scans-per-meter 0.5" >>"$jobs_file"
  echo "$OUT/val --preset strawberry-tunnel --sensor vlp-32c --seed 502 --scans-per-meter 0.5" \
    >>"$jobs_file"
fi
if [[ $WHAT == test || $WHAT == all ]]; then
  # One held-out field per preset (seed 7001, VLP-32C), and the left-out sensor on three presets.
  for preset in "${ALL_PRESETS[@]}"; do
    echo "$OUT/test --preset $preset --sensor vlp-32c --seed 7001" >>"$jobs_file"
  done
  for preset in orchard vineyard strawberry-tunnel; do
    echo "$OUT/test-os0 --preset $preset --sensor os0-128 --seed 7101" >>"$jobs_file"
  done
  # The forward-looking solid-state unit (a training sensor) on unseen seeds: a partial view.
  for preset in orchard apple-young strawberry-tunnel; do
    echo "$OUT/test-livox --preset $preset --sensor livox-mid70 --seed 7201" >>"$jobs_file"
  done
fi
# shellcheck disable=SC2086
xargs -P "$JOBS" -L 1 sh -c 'OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 pnpgap synth "$@" \
  --randomize --no-plot >/dev/null && echo "done: $*"' sh <"$jobs_file"
