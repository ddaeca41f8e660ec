"""Argoverse 2 scenarios as :class:`~lanet_client.Scene` objects, converted exactly as ``lanet``
converts them (so a scene read here and one ``lanet record`` wrote from the same files are the same
request):

- **agents**: every track with a row in the first 5 s (timesteps 0–49), in order of its first such
  row, with those 50 states (steps without a row are unobserved); the future is not sent.
- **map**, element by element: one lane centerline per lane segment (by id; derived from the two
  boundaries when the archive has none, as av2's map API does), one lane boundary per distinct
  (mark, polyline) walking the lanes by id (left before right), each drivable area's ring cut into
  road-edge pieces of at most 20 m, one crosswalk per pedestrian crossing. Boundaries and road
  edges get ids from the smallest power of ten above every id the archive names.
- **relations**, lane by lane: predecessors, successors, left and right neighbour, left and right
  boundary; those naming an element outside the map are dropped.

Reading the parquet file needs ``pyarrow`` (``pip install 'lanet-client[av2]'``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from lanet_client import _pb
from lanet_client.scene import AGENT_TYPES, HISTORY_STEPS, MARK_TYPES, Agents, Map, Scene

_S = _pb.scene

#: Points of a centerline derived from the boundaries (av2's ``NUM_CENTERLINE_INTERP_PTS``).
DERIVED_CENTERLINE_POINTS = 10
#: Longest road-edge piece, metres.
ROAD_EDGE_MAX_LENGTH = 20.0
# A subdivided segment's parts are `length / k <= max` exactly but may round a few ulps longer.
_LENGTH_SLACK = 1e-9

_COLUMNS = [
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
]
_LANE_TYPES = {"VEHICLE": _S.LANE_TYPE_VEHICLE, "BIKE": _S.LANE_TYPE_BIKE, "BUS": _S.LANE_TYPE_BUS}

Point = tuple[float, float, float]


def read_scene(scenario: Path, map_json: Path | None = None) -> Scene:
    """The scene of ``scenario_<id>.parquet`` and its map archive (default: the one beside it)."""
    if map_json is None:
        scenario_id = scenario.stem.removeprefix("scenario_")
        map_json = scenario.parent / f"log_map_archive_{scenario_id}.json"
    return Scene(agents=read_agents(scenario), map=read_map(map_json))


def read_agents(parquet: Path) -> Agents:
    """The agents of a scenario parquet file (see the module docs)."""
    try:
        import pyarrow.parquet as pq
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "reading AV2 scenarios needs pyarrow: pip install 'lanet-client[av2]'"
        ) from e
    table = pq.read_table(parquet, columns=_COLUMNS).to_pydict()
    tracks: dict[str, int] = {}
    first_rows: list[int | None] = []
    kinds: list[str] = []
    categories: list[int] = []
    states: list[np.ndarray] = []
    observed: list[np.ndarray] = []
    for row in range(len(table["track_id"])):
        track_id = table["track_id"][row]
        t = int(table["timestep"][row])
        if track_id not in tracks:
            tracks[track_id] = len(tracks)
            first_rows.append(None)
            kinds.append(table["object_type"][row])
            categories.append(int(table["object_category"][row]))
            states.append(np.zeros((HISTORY_STEPS, 5)))
            observed.append(np.zeros(HISTORY_STEPS, dtype=bool))
        k = tracks[track_id]
        if t >= HISTORY_STEPS:
            continue
        if first_rows[k] is None:
            first_rows[k] = row
        states[k][t] = [table[c][row] for c in _COLUMNS[4:]]
        observed[k][t] = True
    order = sorted(
        (first, k) for k, first in enumerate(first_rows) if first is not None
    )
    ids = list(tracks)
    index = [k for _, k in order]
    for k in index:
        if kinds[k] not in AGENT_TYPES:
            raise ValueError(f"{parquet}: track {ids[k]!r} has unknown object_type {kinds[k]!r}")
        if not 0 <= categories[k] <= 3:
            raise ValueError(f"{parquet}: track {ids[k]!r} has object_category {categories[k]}")
    s = np.stack([states[k] for k in index]) if index else np.zeros((0, HISTORY_STEPS, 5))
    return Agents(
        ids=[ids[k] for k in index],
        positions=s[..., 0:2],
        headings=s[..., 2],
        velocities=s[..., 3:5],
        observed=np.stack([observed[k] for k in index]) if index else None,
        types=[kinds[k] for k in index],
        # AV2 codes 0-3 (fragment, unscored, scored, focal) are the proto numbers less one.
        categories=[categories[k] + 1 for k in index],
    )


def _point(p: dict[str, Any]) -> Point:
    return (float(p["x"]), float(p["y"]), float(p.get("z", 0.0)))


def _dist3(a: Point, b: Point) -> float:
    dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    return math.sqrt(dx * dx + dy * dy + dz * dz)


def _dist2(a: Point, b: Point) -> float:
    return math.hypot(b[0] - a[0], b[1] - a[1])


def _lerp(a: Point, b: Point, t: float) -> Point:
    return (a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t)


def _midpoint(a: Point, b: Point) -> Point:
    return ((a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0, (a[2] + b[2]) / 2.0)


def resample(points: list[Point], n: int) -> list[Point]:
    """``n`` points equally spaced by 3-D arc length, ends included (av2's ``interp_arc``)."""
    if not points:
        return []
    chords = [_dist3(a, b) for a, b in zip(points, points[1:])]
    total = sum(chords)
    if len(points) == 1 or total <= 0.0 or not math.isfinite(total):
        return [points[0]] * n
    chords = [c / total for c in chords]
    cumulative = [0.0]
    for c in chords:
        cumulative.append(cumulative[-1] + c)
    last = len(points) - 1
    step = 1.0 / (n - 1) if n > 1 else 0.0
    out = []
    for k in range(n):
        s = 1.0 if n > 1 and k == n - 1 else k * step
        if s <= 0.0:
            b = 1
        elif s >= 1.0:
            b = last
        else:
            b = min(max(sum(1 for c in cumulative if c <= s), 1), last)
        chord = chords[b - 1]
        t = (s - cumulative[b - 1]) / chord if chord > 0.0 else 0.0
        out.append(_lerp(points[b - 1], points[b], t))
    return out


def derive_centerline(left: list[Point], right: list[Point]) -> list[Point]:
    """A lane's centerline from its boundaries (av2's ``compute_midpoint_line``)."""
    if not left or not right:
        return list(left or right)
    if len(left) == 1 or len(right) == 1:
        pivot, arc = (left[0], right) if len(left) == 1 else (right[0], left)
        return [_midpoint(pivot, p) for p in arc]
    left = resample(left, DERIVED_CENTERLINE_POINTS)
    right = resample(right, DERIVED_CENTERLINE_POINTS)
    return [_midpoint(a, b) for a, b in zip(left, right)]


def cut_ring(ring: list[Point]) -> list[list[Point]]:
    """A drivable area's ring (open) as road-edge pieces of at most 20 m, in ring order."""
    if not ring:
        return []
    limit = ROAD_EDGE_MAX_LENGTH * (1.0 + _LENGTH_SLACK)
    closed = ring + [ring[0]]
    dense = [ring[0]]
    for a, b in zip(closed, closed[1:]):
        length = _dist2(a, b)
        k = math.ceil(length / ROAD_EDGE_MAX_LENGTH) if length > limit else 1
        dense.extend(_lerp(a, b, m / k) for m in range(1, k))
        dense.append(b)
    pieces: list[list[Point]] = []
    piece = [dense[0]]
    length = 0.0
    for a, b in zip(dense, dense[1:]):
        segment = _dist2(a, b)
        if len(piece) > 1 and length + segment > limit:
            pieces.append(piece)
            piece = [a]
            length = 0.0
        piece.append(b)
        length += segment
    pieces.append(piece)
    return pieces


def _id_base(archive: dict[str, Any]) -> int:
    ids = [0]
    for lane in archive.get("lane_segments", {}).values():
        ids.append(lane["id"])
        ids.extend(lane.get("predecessors") or [])
        ids.extend(lane.get("successors") or [])
        ids.extend(
            n for n in (lane.get("left_neighbor_id"), lane.get("right_neighbor_id")) if n is not None
        )
    ids.extend(c["id"] for c in archive.get("pedestrian_crossings", {}).values())
    ids.extend(a["id"] for a in archive.get("drivable_areas", {}).values())
    largest = max(ids)
    base = 1
    while base <= largest:
        base *= 10
    return base


def read_map(path: Path) -> Map:
    """The map of a ``log_map_archive_*.json`` (see the module docs)."""
    archive = json.loads(Path(path).read_text())
    return map_from_archive(archive)


def map_from_archive(archive: dict[str, Any]) -> Map:
    """The map of a decoded AV2 map archive (see the module docs)."""
    base = _id_base(archive)
    lanes = sorted(archive.get("lane_segments", {}).values(), key=lambda lane: lane["id"])
    areas = sorted(archive.get("drivable_areas", {}).values(), key=lambda a: a["id"])
    crossings = sorted(archive.get("pedestrian_crossings", {}).values(), key=lambda c: c["id"])

    m = Map()
    for lane in lanes:
        left = [_point(p) for p in lane["left_lane_boundary"]]
        right = [_point(p) for p in lane["right_lane_boundary"]]
        if lane.get("centerline"):
            centerline = [_point(p) for p in lane["centerline"]]
        else:
            centerline = derive_centerline(left, right)
        m.add_centerline(
            centerline,
            lane_type=_LANE_TYPES[lane["lane_type"]],
            is_intersection=bool(lane["is_intersection"]),
            id=lane["id"],
        )

    boundaries: list[tuple[int, str, list[Point]]] = []
    boundary_ids: dict[tuple[str, tuple[Point, ...]], int] = {}

    def boundary_of(mark: str, points: list[Point]) -> int:
        key = (mark, min(tuple(points), tuple(reversed(points))))
        if key not in boundary_ids:
            boundary_ids[key] = base + len(boundaries)
            boundaries.append((boundary_ids[key], mark, points))
        return boundary_ids[key]

    relations: list[tuple[int, int, str]] = []
    for lane in lanes:
        left = boundary_of(lane["left_lane_mark_type"], [_point(p) for p in lane["left_lane_boundary"]])
        right = boundary_of(
            lane["right_lane_mark_type"], [_point(p) for p in lane["right_lane_boundary"]]
        )
        to = lane["id"]
        relations.extend((p, to, "predecessor") for p in lane.get("predecessors") or [])
        relations.extend((s, to, "successor") for s in lane.get("successors") or [])
        if lane.get("left_neighbor_id") is not None:
            relations.append((lane["left_neighbor_id"], to, "left_neighbour"))
        if lane.get("right_neighbor_id") is not None:
            relations.append((lane["right_neighbor_id"], to, "right_neighbour"))
        relations.append((left, to, "left_boundary_of"))
        relations.append((right, to, "right_boundary_of"))

    for id, mark, points in boundaries:
        m.add_boundary(points, mark=MARK_TYPES[mark.lower()], id=id)
    next_id = base + len(boundaries)
    for area in areas:
        for piece in cut_ring([_point(p) for p in area["area_boundary"]]):
            m.add_road_edge(piece, area_id=area["id"], id=next_id)
            next_id += 1
    for c in crossings:
        m.add_crosswalk(
            [_point(p) for p in c["edge1"]], [_point(p) for p in c["edge2"]], id=c["id"]
        )
    present = {e.id for e in m.proto.elements}
    for a, b, kind in relations:
        if a in present and b in present:
            m.relate(a, b, kind)
    return m
