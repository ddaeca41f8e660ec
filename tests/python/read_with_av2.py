#!/usr/bin/env python3
"""Checks that the official Argoverse 2 package (`pip install av2`) reads the AV2 files lanet writes.

Usage:
    python3 tests/python/read_with_av2.py SCENARIOS_DIR [--maps MAPS_DIR]

SCENARIOS_DIR holds scenario folders `<id>/scenario_<id>.parquet` + `<id>/log_map_archive_<id>.json`
(what `lanet::scene::av2::write_scenario` writes). Each folder is loaded with
`load_argoverse_scenario_parquet` and `ArgoverseStaticMap.from_json`, then checked:
  * always: against the raw files read without av2 (pyarrow / json): scenario id, city, focal id,
    track ids, types, categories, per-track state counts and last states, timestamps (110 steps at
    10 Hz from start_timestamp), lane / crosswalk / drivable-area counts and every lane's boundaries,
    marks and topology; the focal track has category FOCAL; the 16 README columns in order;
  * when the folder has an `expected.json` (written by the Rust test `export_for_the_python_check`):
    against what the Rust side meant to write.
With --maps, every `log_map_archive_*.json` in MAPS_DIR whose lanes carry a `centerline` derived by
lanet from the boundaries is compared with av2's own `get_lane_segment_centerline`.

Prints one line per scenario / map, and exits 1 if anything does not match.
"""

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from av2.datasets.motion_forecasting.data_schema import TrackCategory
from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
from av2.map.map_api import ArgoverseStaticMap

COLUMNS = [
    ("observed", "bool"),
    ("track_id", "string"),
    ("object_type", "string"),
    ("object_category", "int64"),
    ("timestep", "int64"),
    ("position_x", "double"),
    ("position_y", "double"),
    ("heading", "double"),
    ("velocity_x", "double"),
    ("velocity_y", "double"),
    ("scenario_id", "string"),
    ("start_timestamp", "double"),
    ("end_timestamp", "double"),
    ("num_timestamps", "int64"),
    ("focal_track_id", "string"),
    ("city", "string"),
]
TOL = 1e-9


class Mismatch(Exception):
    pass


def expect(cond, what):
    if not cond:
        raise Mismatch(what)


def close(a, b):
    return all(math.isclose(x, y, rel_tol=0, abs_tol=TOL) for x, y in zip(a, b, strict=True))


def check_scenario(folder: Path) -> str:
    sid = folder.name
    parquet = folder / f"scenario_{sid}.parquet"
    map_json = folder / f"log_map_archive_{sid}.json"
    expect(parquet.exists() and map_json.exists(), f"missing {parquet.name} or {map_json.name}")

    # The raw files, read without av2.
    table = pq.read_table(parquet)
    schema = [(f.name, str(f.type)) for f in table.schema]
    expect(schema[:16] == COLUMNS, f"columns {schema} != README's 16")
    raw = table.to_pydict()
    raw_map = json.loads(map_json.read_text())

    scenario = load_argoverse_scenario_parquet(parquet)
    static_map = ArgoverseStaticMap.from_json(map_json)

    expect(scenario.scenario_id == sid == raw["scenario_id"][0], f"scenario_id {scenario.scenario_id}")
    expect(scenario.city_name == raw["city"][0], f"city {scenario.city_name}")
    expect(scenario.focal_track_id == raw["focal_track_id"][0], "focal_track_id")
    ts = np.asarray(scenario.timestamps_ns)
    expect(len(ts) == 110, f"{len(ts)} timestamps")
    expect(ts[0] == raw["start_timestamp"][0], "start timestamp")
    expect(np.allclose(np.diff(ts), 1e8, rtol=0, atol=1e3), "timestamps not at 10 Hz")

    # Tracks: av2's objects against the raw rows.
    rows = {}
    for i, tid in enumerate(raw["track_id"]):
        rows.setdefault(tid, []).append(i)
    tracks = {t.track_id: t for t in scenario.tracks}
    expect(sorted(tracks) == sorted(rows), "track ids differ between av2 and the raw rows")
    focal = tracks.get(scenario.focal_track_id)
    expect(focal is not None, f"focal track {scenario.focal_track_id} not among the tracks")
    expect(focal.category == TrackCategory.FOCAL_TRACK, f"focal track has category {focal.category}")
    expect(sum(t.category == TrackCategory.FOCAL_TRACK for t in tracks.values()) == 1, "focal tracks != 1")
    for tid, track in tracks.items():
        idx = rows[tid]
        expect(len(track.object_states) == len(idx), f"track {tid}: {len(track.object_states)} states")
        expect(track.object_type.value == raw["object_type"][idx[0]], f"track {tid}: type")
        expect(track.category.value == raw["object_category"][idx[0]], f"track {tid}: category")
        steps = [s.timestep for s in track.object_states]
        expect(steps == sorted(set(steps)) and 0 <= steps[0] and steps[-1] < 110, f"track {tid}: timesteps")
        for s, i in zip(track.object_states, idx):
            expect(s.observed == (s.timestep < 50), f"track {tid} t={s.timestep}: observed flag")
            expect(
                close(
                    (*s.position, s.heading, *s.velocity),
                    (raw["position_x"][i], raw["position_y"][i], raw["heading"][i],
                     raw["velocity_x"][i], raw["velocity_y"][i]),
                ),
                f"track {tid} t={s.timestep}: state",
            )

    # Map: av2's objects against the raw JSON.
    lanes = static_map.vector_lane_segments
    expect(len(lanes) == len(raw_map["lane_segments"]), "lane count")
    expect(len(static_map.vector_pedestrian_crossings) == len(raw_map["pedestrian_crossings"]), "crosswalks")
    expect(len(static_map.vector_drivable_areas) == len(raw_map["drivable_areas"]), "drivable areas")
    for key, ls in raw_map["lane_segments"].items():
        lane = lanes[int(key)]
        for side in ("left", "right"):
            pts = np.array([[p["x"], p["y"], p["z"]] for p in ls[f"{side}_lane_boundary"]])
            got = getattr(lane, f"{side}_lane_boundary").xyz
            expect(got.shape == pts.shape and np.allclose(got, pts, rtol=0, atol=TOL), f"lane {key}: {side} boundary")
            expect(getattr(lane, f"{side}_mark_type").value == ls[f"{side}_lane_mark_type"], f"lane {key}: {side} mark")
        expect(lane.predecessors == ls["predecessors"] and lane.successors == ls["successors"], f"lane {key}: topology")
    for key, da in raw_map["drivable_areas"].items():
        area = static_map.vector_drivable_areas[int(key)]
        # av2 closes the ring by repeating the first vertex.
        expect(len(area.xyz) == len(da["area_boundary"]) + 1, f"drivable area {key}: vertex count")

    detail = f"{len(tracks)} tracks, focal {scenario.focal_track_id}, {len(lanes)} lanes, " \
             f"{len(static_map.vector_pedestrian_crossings)} crosswalks"

    expected_path = folder / "expected.json"
    if expected_path.exists():
        e = json.loads(expected_path.read_text())
        expect(e["scenario_id"] == sid and e["city"] == scenario.city_name, "expected: id / city")
        expect(e["focal_track_id"] == scenario.focal_track_id, "expected: focal id")
        expect(ts[0] == e["start_timestamp_ns"], "expected: start timestamp")
        expect(sorted(e["tracks"]) == sorted(tracks), "expected: track ids")
        for tid, et in e["tracks"].items():
            track = tracks[tid]
            expect(track.object_type.value == et["object_type"], f"expected: track {tid} type")
            expect(track.category.value == et["category"], f"expected: track {tid} category")
            expect(len(track.object_states) == et["num_states"], f"expected: track {tid} states")
            last, el = track.object_states[-1], et["last"]
            expect(last.timestep == el["timestep"], f"expected: track {tid} last timestep")
            expect(close((*last.position, last.heading, *last.velocity),
                         (el["x"], el["y"], el["heading"], el["vx"], el["vy"])), f"expected: track {tid} last state")
        expect(sorted(map(int, e["lanes"])) == sorted(lanes), "expected: lane ids")
        for key, el in e["lanes"].items():
            lane = lanes[int(key)]
            expect(close(lane.left_lane_boundary.xyz[0], el["left_first"]), f"expected: lane {key} left start")
            expect(close(lane.right_lane_boundary.xyz[-1], el["right_last"]), f"expected: lane {key} right end")
            expect(lane.left_mark_type.value == el["left_mark"] and lane.right_mark_type.value == el["right_mark"],
                   f"expected: lane {key} marks")
            expect(lane.lane_type.value == el["lane_type"] and lane.is_intersection == el["is_intersection"],
                   f"expected: lane {key} type")
            expect(lane.predecessors == el["predecessors"] and lane.successors == el["successors"],
                   f"expected: lane {key} predecessors/successors")
            expect(lane.left_neighbor_id == el["left_neighbor_id"] and lane.right_neighbor_id == el["right_neighbor_id"],
                   f"expected: lane {key} neighbours")
        expect(len(static_map.vector_pedestrian_crossings) == e["num_crosswalks"], "expected: crosswalks")
        expect(len(static_map.vector_drivable_areas) == e["num_drivable_areas"], "expected: drivable areas")
        vertices = sum(len(a.xyz) - 1 for a in static_map.vector_drivable_areas.values())
        expect(vertices == e["drivable_area_vertices"], "expected: drivable-area vertices")
        detail += ", matches expected.json"
    return detail


def check_derived_map(path: Path) -> str:
    raw = json.loads(path.read_text())
    static_map = ArgoverseStaticMap.from_json(path)
    worst = 0.0
    for key, ls in raw["lane_segments"].items():
        expect("centerline" in ls, f"lane {key} has no centerline")
        ours = np.array([[p["x"], p["y"], p["z"]] for p in ls["centerline"]])
        theirs = static_map.get_lane_segment_centerline(int(key))
        expect(ours.shape[0] == theirs.shape[0], f"lane {key}: {ours.shape[0]} vs {theirs.shape[0]} points")
        dims = theirs.shape[1]
        worst = max(worst, float(np.abs(ours[:, :dims] - theirs).max()))
    expect(worst < 1e-9, f"derived centerlines differ from av2's by up to {worst:.3g} m")
    return f"{len(raw['lane_segments'])} derived centerlines equal av2's (max diff {worst:.2g} m)"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenarios", type=Path, help="folder of scenario folders")
    parser.add_argument("--maps", type=Path, help="folder of map archives with lanet-derived centerlines")
    args = parser.parse_args()

    checks = [(d, check_scenario) for d in sorted(args.scenarios.iterdir()) if d.is_dir()]
    if args.maps:
        checks += [(p, check_derived_map) for p in sorted(args.maps.glob("log_map_archive_*.json"))]
    if not checks:
        print(f"FAIL nothing to check in {args.scenarios}")
        return 1
    failures = 0
    for path, check in checks:
        try:
            print(f"ok   {path.name}: {check(path)}")
        except Mismatch as e:
            failures += 1
            print(f"FAIL {path.name}: {e}")
        except Exception as e:  # av2 could not load the files at all
            failures += 1
            print(f"FAIL {path.name}: av2 could not read it: {type(e).__name__}: {e}")
    print(f"{len(checks) - failures}/{len(checks)} passed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
