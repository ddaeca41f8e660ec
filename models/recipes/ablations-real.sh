#!/usr/bin/env bash
# The paper's two claims on real roads (MODEL_CARD.md, "The paper's two claims, on real roads"): the
# shipped configuration (`models/lanet-small/config.json`: LANet map, CAIP, heading repair) against
# the same without CAIP, and without lane boundaries, road edges and pt2pt (centerlines and
# crosswalks only, as centerline-based models), every row trained FROM SCRATCH with the same budget
# on the same data as the shipped fine-tune (the synthetic world through the faulty tracker and the
# 12 real training scenarios, half and half), then evaluated on the real validation split (the 5
# fixtures with futures in tests/data/av2/scenarios) and on EVAL held-out synthetic scenes.
#
#   models/recipes/ablations-real.sh       # from the repository root, after `cargo build --release`
#   STEPS=600 EVAL=200 ROWS="lanet no-caip centerlines" models/recipes/ablations-real.sh
#
# A row whose folder already holds model.safetensors is only evaluated again; a stopped row is
# continued with `lanet train --out DIR --resume DIR --threads 1` and then this script.
set -euo pipefail
cd "$(dirname "$0")/../.."

LANET=${LANET:-./target/release/lanet}
OUT=${OUT:-models/runs/ablations-real}
STEPS=${STEPS:-600}
EVAL=${EVAL:-200}
ROWS=${ROWS:-"lanet no-caip centerlines"}
export RAYON_NUM_THREADS=1

# Each row's configuration is the shipped one changed in one respect (jq writes it next to the run).
config() {
  local shipped=models/lanet-small/config.json
  case "$1" in
    lanet) jq . "$shipped" ;;
    no-caip) jq '.caip = null' "$shipped" ;;
    centerlines) jq '.map_style = "Qcnet" | .pt2pt = null' "$shipped" ;;
    *) echo "ablations-real: unknown row $1" >&2; return 2 ;;
  esac
}

mkdir -p "$OUT"
for row in $ROWS; do
  dir="$OUT/$row"
  cfg="$OUT/$row.config.json"
  config "$row" > "$cfg"
  if [ ! -f "$dir/model.safetensors" ]; then
    rm -rf "$dir"
    "$LANET" train --out "$dir" --model-config "$cfg" \
      --data synthetic:70000000@1 --data av2:tests/data/av2/extra@1 --fault-scale 3 \
      --cls-at last-observed --val-av2 tests/data/av2/scenarios \
      --steps "$STEPS" --batch-size 4 --lr 1.5e-3 --min-lr 1e-5 --warmup-steps 20 --clip 5 --seed 2023 \
      --val-synthetic 16 --val-seed 1000000000 --val-every "$STEPS" --checkpoint-every 100 --threads 1 \
      > "$OUT/$row.train.log" 2>&1
  fi
  "$LANET" eval --model "$dir" --av2 tests/data/av2/scenarios --json-out "$dir/eval-real.json" \
    --threads 1 > "$dir/eval-real.txt"
  "$LANET" eval --model "$dir" --synthetic "$EVAL" --seed 2000000000 --json-out "$dir/eval-synthetic.json" \
    --threads 1 > "$dir/eval-synthetic.txt"
  echo "== $row (real validation split)"
  cat "$dir/eval-real.txt"
  echo "== $row (synthetic, $EVAL scenes)"
  cat "$dir/eval-synthetic.txt"
done
