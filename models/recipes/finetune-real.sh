#!/usr/bin/env bash
# The second training stage of the shipped `models/lanet-small` (MODEL_CARD.md, "Real roads"):
# fine-tuning the synthetic-only model on real AV2 scenes and the synthetic world seen through the
# faulty tracker, half and half, in five stretches (from the second on with three times the faulty tracks).
#
# Split of the 17 real scenarios with futures (folders, so that nothing else needs to list them):
#   training   tests/data/av2/extra      (12 scenarios; time-shifted windows, every agent a target)
#   validation tests/data/av2/scenarios  (the 5 with futures; the 2 test-split scenes are not scored)
#
# INIT is the synthetic-only model this stage starts from: models/lanet-small as of commit 97a9925
# (its own recipe: README, "Train and evaluate"). The shipped run deviated from stretch 1 below: it
# was started with --steps 1000 and rescheduled to 320 steps at step 100 (MODEL_CARD.md).
#
#   git worktree add /tmp/lanet-synthetic 97a9925
#   INIT=/tmp/lanet-synthetic/models/lanet-small models/recipes/finetune-real.sh   # after cargo build --release
#   ./target/release/lanet train --out "$OUT" --resume "$OUT" --threads 1          # continues a stopped stretch
set -euo pipefail
cd "$(dirname "$0")/../.."

LANET=${LANET:-./target/release/lanet}
OUT=${OUT:-models/runs/finetune-real}
INIT=${INIT:?set INIT to the synthetic-only model folder (see above)}
export RAYON_NUM_THREADS=1

# What every stretch shares (after its synthetic --data: the order of the sources is kept): the real
# training and validation folders, batch, schedule floor, clipping, the synthetic validation set and
# one thread.
common=(--data av2:tests/data/av2/extra@1 --val-av2 tests/data/av2/scenarios
  --batch-size 4 --min-lr 1e-5 --clip 5 --val-synthetic 32 --val-seed 1000000000 --threads 1)
# From stretch 3 on: the shipped configuration (heading repair on) and the mode probabilities trained
# at the last observed step.
repaired=(--model-config models/lanet-small/config.json --fault-scale 3 --cls-at last-observed)

"$LANET" train --out "$OUT" --init "$INIT" --data synthetic:10000000@1 "${common[@]}" \
  --steps 320 --lr 5e-4 --warmup-steps 20 --val-every 100 --checkpoint-every 50

"$LANET" train --out "$OUT-2" --init "$OUT" --data synthetic:20000000@1 "${common[@]}" --fault-scale 3 \
  --steps 300 --lr 3e-4 --warmup-steps 10 --val-every 100 --checkpoint-every 50

# Stretch 3: the heading repair (docs/MODEL.md §1.3) switched on, and the mode probabilities trained at
# each agent's last observed future step. It starts from stretch 2's weights with the repair in the
# configuration (the shipped models/lanet-small/config.json; a fine-tune may change the repair, which
# has no parameters).
"$LANET" train --out "$OUT-3" --init "$OUT-2" --data synthetic:30000000@1 "${common[@]}" "${repaired[@]}" \
  --steps 400 --lr 3e-4 --warmup-steps 10 --val-every 100 --checkpoint-every 50

# Stretches 4 and 5: the same mix, longer (1,500 and 1,000 steps), fresh synthetic seeds each; stretch
# 5's final weights are the shipped models/lanet-small. Stretch 4 started from stretch 3's weights.
"$LANET" train --out "$OUT-4" --init "$OUT-3" --data synthetic:40000000@1 "${common[@]}" "${repaired[@]}" \
  --steps 1500 --lr 3e-4 --warmup-steps 20 --val-every 250 --checkpoint-every 100

"$LANET" train --out "$OUT-5" --init "$OUT-4" --data synthetic:50000000@1 "${common[@]}" "${repaired[@]}" \
  --steps 1000 --lr 2e-4 --warmup-steps 20 --val-every 250 --checkpoint-every 100
