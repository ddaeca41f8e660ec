#!/usr/bin/env bash
# How much a model reads the map (MODEL_CARD.md, "How much the model reads the map"): the same scenes
# scored twice, as recorded and with their map taken away. A scene must keep a map to be valid, so the
# map archive keeps one lane segment, moved 5 km away and cut from its neighbours (no agent reaches it
# within any radius); crosswalks and drivable areas are dropped. Positions, tracks and the scoring are
# untouched, so the difference between the two evaluations is what the map is worth to the model.
#
#   models/recipes/map-ablation.sh [MODEL]       # after cargo build --release; MODEL: models/lanet-small
set -euo pipefail
cd "$(dirname "$0")/../.."

LANET=${LANET:-./target/release/lanet}
MODEL=${1:-models/lanet-small}
WORK=${WORK:-$(mktemp -d)}

# The real validation split (tests/data/av2/scenarios: the 5 scenarios with futures are scored, the 2
# of the test split only forecast) and 200 synthetic scenes of the default evaluation seeds
# (`lanet eval --synthetic`'s range), each as recorded and without its map.
mkdir -p "$WORK"
rm -rf "$WORK/real"
cp -r tests/data/av2/scenarios "$WORK/real"
"$LANET" synth --out "$WORK/synthetic" --synthetic 200 --seed 2000000000 >/dev/null
for set in real synthetic; do
  rm -rf "$WORK/$set-no-map"
  cp -r "$WORK/$set" "$WORK/$set-no-map"
done

python3 - "$WORK/real-no-map" "$WORK/synthetic-no-map" <<'EOF'
import glob, json, sys

for root in sys.argv[1:]:
    for path in glob.glob(f"{root}/*/log_map_archive_*.json"):
        with open(path) as f:
            archive = json.load(f)
        lanes = archive["lane_segments"]
        key = next(iter(lanes))
        lane = lanes[key]
        for side in ("left_lane_boundary", "right_lane_boundary", "centerline"):
            for point in lane.get(side, []):
                point["x"] += 5000.0
                point["y"] += 5000.0
        lane.update(successors=[], predecessors=[], left_neighbor_id=None, right_neighbor_id=None)
        archive["lane_segments"] = {key: lane}
        archive["pedestrian_crossings"] = {}
        archive["drivable_areas"] = {}
        with open(path, "w") as f:
            json.dump(archive, f)
EOF

for set in real real-no-map synthetic synthetic-no-map; do
  echo "== $set"
  RAYON_NUM_THREADS=1 "$LANET" eval --model "$MODEL" --av2 "$WORK/$set" --threads 1
done
