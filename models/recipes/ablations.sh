#!/usr/bin/env bash
# The ablation rows of MODEL_CARD.md ("The paper's two claims, on our world"): the shipped recipe
# (`small.json`) with CAIP's initial θ swept over 0.5 … 0.8, without CAIP, and without lane
# boundaries, road edges and pt2pt (centerlines and crosswalks only, as centerline-based models).
# Every row gets the same budget: STEPS optimisation steps of 4 synthetic scenes, same seeds, same
# schedule. Each row is then evaluated on EVAL held-out synthetic scenes (seeds 2,000,000,000 …).
#
#   models/recipes/ablations.sh            # from the repository root, after `cargo build --release`
#   STEPS=100 EVAL=200 ROWS="no-caip centerlines" models/recipes/ablations.sh
set -euo pipefail
cd "$(dirname "$0")/../.."

LANET=${LANET:-./target/release/lanet}
OUT=${OUT:-models/runs/ablations}
STEPS=${STEPS:-100}
EVAL=${EVAL:-200}
ROWS=${ROWS:-"theta-0.5 theta-0.6 theta-0.7 theta-0.8 no-caip centerlines"}
export RAYON_NUM_THREADS=1

recipe() {
  case "$1" in
    theta-0.7) echo models/recipes/small.json ;;
    *) echo "models/recipes/ablation-$1.json" ;;
  esac
}

for row in $ROWS; do
  dir="$OUT/$row"
  cfg=$(recipe "$row")
  [ -f "$cfg" ] || { echo "ablations: no recipe $cfg for row $row" >&2; exit 2; }
  if [ ! -f "$dir/model.safetensors" ]; then
    rm -rf "$dir"
    "$LANET" train --out "$dir" --model-config "$cfg" --data synthetic:0 --plain-data \
      --steps "$STEPS" --batch-size 4 --lr 1.5e-3 --min-lr 1e-5 --warmup-steps 20 --clip 5 --seed 2023 \
      --val-synthetic 16 --val-every "$STEPS" --checkpoint-every "$STEPS" --threads 1 \
      > "$dir.train.log" 2>&1
    rm -rf "$dir/checkpoints"
    mv "$dir.train.log" "$dir/train.log"
  fi
  "$LANET" eval --model "$dir" --synthetic "$EVAL" --seed 2000000000 --json-out "$dir/eval.json" \
    --threads 1 > "$dir/eval.txt"
  echo "== $row"
  cat "$dir/eval.txt"
done
