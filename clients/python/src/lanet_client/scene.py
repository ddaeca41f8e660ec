"""Scenes as numpy arrays: the road users (:class:`Agents`), the vector map (:class:`Map`) and both
together (:class:`Scene`), with their conversions to and from the ``lanet.v1`` messages.

Coordinates are metres in the caller's own right-handed frame (any origin; the server recentres before
its f32 compute), headings radians counter-clockwise from +x, tracks sampled at 10 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence, Union

import numpy as np

from lanet_client import _pb

#: Most history states an agent may have (5 s at 10 Hz); the last one is "now".
HISTORY_STEPS = 50

_S = _pb.scene

AGENT_TYPES: dict[str, int] = {
    "vehicle": _S.AGENT_TYPE_VEHICLE,
    "pedestrian": _S.AGENT_TYPE_PEDESTRIAN,
    "motorcyclist": _S.AGENT_TYPE_MOTORCYCLIST,
    "cyclist": _S.AGENT_TYPE_CYCLIST,
    "bus": _S.AGENT_TYPE_BUS,
    "static": _S.AGENT_TYPE_STATIC,
    "background": _S.AGENT_TYPE_BACKGROUND,
    "construction": _S.AGENT_TYPE_CONSTRUCTION,
    "riderless_bicycle": _S.AGENT_TYPE_RIDERLESS_BICYCLE,
    "unknown": _S.AGENT_TYPE_UNKNOWN,
}
AGENT_CATEGORIES: dict[str, int] = {
    "fragment": _S.AGENT_CATEGORY_FRAGMENT,
    "unscored": _S.AGENT_CATEGORY_UNSCORED,
    "scored": _S.AGENT_CATEGORY_SCORED,
    "focal": _S.AGENT_CATEGORY_FOCAL,
}
LANE_TYPES: dict[str, int] = {
    "vehicle": _S.LANE_TYPE_VEHICLE,
    "bike": _S.LANE_TYPE_BIKE,
    "bus": _S.LANE_TYPE_BUS,
}
#: Lane-boundary marks, by their Argoverse 2 names in lower case (``"dashed_white"``, ``"none"`` …).
MARK_TYPES: dict[str, int] = {
    name[len("MARK_TYPE_") :].lower(): number
    for name, number in _S.MarkType.items()
    if number != _S.MARK_TYPE_UNSPECIFIED
}
RELATION_KINDS: dict[str, int] = {
    "predecessor": _S.RELATION_KIND_PREDECESSOR,
    "successor": _S.RELATION_KIND_SUCCESSOR,
    "left_neighbour": _S.RELATION_KIND_LEFT_NEIGHBOUR,
    "right_neighbour": _S.RELATION_KIND_RIGHT_NEIGHBOUR,
    "left_boundary_of": _S.RELATION_KIND_LEFT_BOUNDARY_OF,
    "right_boundary_of": _S.RELATION_KIND_RIGHT_BOUNDARY_OF,
}

Name = Union[str, int]
Points = Union[np.ndarray, Sequence[Sequence[float]]]


def _number(table: dict[str, int], what: str, value: Name) -> int:
    """A proto enum number from a name of ``table`` (case-insensitive) or the number itself."""
    if isinstance(value, (int, np.integer)):
        if int(value) not in table.values():
            raise ValueError(f"{what}: {value} is not one of {sorted(table.values())}")
        return int(value)
    key = str(value).lower()
    if key not in table:
        raise ValueError(f"{what}: unknown value {value!r} (one of {', '.join(table)})")
    return table[key]


@dataclass
class Agents:
    """The road users of a scene and their recent past, as arrays over agents × time steps.

    ``T`` (at most 50) steps at 10 Hz, oldest first: ``positions[:, -1]`` is *now*, the step the
    forecast starts from. All agents share the time axis; mark the steps at which an agent was not
    seen with ``observed=False`` (an agent not observed now is context only, not forecast).

    Args:
        ids: one unique track id per agent; forecasts come back under these ids.
        positions: ``[N, T, 2]`` x, y in metres.
        headings: ``[N, T]`` radians; default: the direction of the velocity.
        velocities: ``[N, T, 2]`` metres per second; default: finite differences of the positions.
        observed: ``[N, T]`` bool; default: every step observed.
        types: per agent, a name of :data:`AGENT_TYPES` or its proto number; default ``"vehicle"``
            (kept as proto numbers).
        categories: per agent, a name of :data:`AGENT_CATEGORIES` (``"focal"``, ``"scored"`` …);
            default ``"scored"``. Only labels the agent; which agents are forecast is up to the request.
    """

    ids: list[str]
    positions: np.ndarray
    headings: np.ndarray | None = None
    velocities: np.ndarray | None = None
    observed: np.ndarray | None = None
    types: Sequence[Name] | None = None
    categories: Sequence[Name] | None = None

    def __post_init__(self) -> None:
        self.ids = [str(i) for i in self.ids]
        self.positions = np.asarray(self.positions, dtype=np.float64)
        if self.positions.ndim != 3 or self.positions.shape[2] != 2:
            raise ValueError(f"positions: shape {self.positions.shape}, expected [agents, steps, 2]")
        n, t, _ = self.positions.shape
        if n != len(self.ids):
            raise ValueError(f"positions: {n} agents but {len(self.ids)} ids")
        if len(set(self.ids)) != n:
            raise ValueError("ids: not unique")
        if not 1 <= t <= HISTORY_STEPS:
            raise ValueError(f"positions: {t} steps, expected 1 to {HISTORY_STEPS}")
        self.observed = (
            np.ones((n, t), dtype=bool)
            if self.observed is None
            else np.asarray(self.observed, dtype=bool)
        )
        _check_shape("observed", self.observed, (n, t))
        if self.velocities is None:
            self.velocities = _finite_difference(self.positions, self.observed)
        self.velocities = np.asarray(self.velocities, dtype=np.float64)
        _check_shape("velocities", self.velocities, (n, t, 2))
        if self.headings is None:
            self.headings = np.arctan2(self.velocities[..., 1], self.velocities[..., 0])
        self.headings = np.asarray(self.headings, dtype=np.float64)
        _check_shape("headings", self.headings, (n, t))
        # Stored as proto numbers from here on.
        self.types = [
            _number(AGENT_TYPES, f"types[{i}]", v)
            for i, v in enumerate(self.types if self.types is not None else ["vehicle"] * n)
        ]
        self.categories = [
            _number(AGENT_CATEGORIES, f"categories[{i}]", v)
            for i, v in enumerate(
                self.categories if self.categories is not None else ["scored"] * n
            )
        ]
        for what, values in (("types", self.types), ("categories", self.categories)):
            if len(values) != n:
                raise ValueError(f"{what}: {len(values)} values for {n} agents")

    def __len__(self) -> int:
        return len(self.ids)

    def to_proto(self) -> list[_S.Agent]:
        """The agents as ``lanet.v1.Agent`` messages (unobserved states sent as ``missing``)."""
        agents = []
        for i, agent_id in enumerate(self.ids):
            history = []
            for t in range(self.positions.shape[1]):
                if self.observed[i, t]:
                    x, y = self.positions[i, t]
                    vx, vy = self.velocities[i, t]
                    history.append(
                        _S.AgentState(
                            x=float(x),
                            y=float(y),
                            heading=float(self.headings[i, t]),
                            vx=float(vx),
                            vy=float(vy),
                        )
                    )
                else:
                    history.append(_S.AgentState(missing=True))
            agents.append(
                _S.Agent(
                    id=agent_id,
                    type=self.types[i],
                    category=self.categories[i],
                    history=history,
                )
            )
        return agents

    @classmethod
    def from_proto(cls, agents: Iterable[_S.Agent]) -> "Agents":
        """Agents from ``lanet.v1.Agent`` messages; shorter histories are padded at their start."""
        agents = list(agents)
        t = max((len(a.history) for a in agents), default=1) or 1
        n = len(agents)
        positions = np.zeros((n, t, 2))
        velocities = np.zeros((n, t, 2))
        headings = np.zeros((n, t))
        observed = np.zeros((n, t), dtype=bool)
        for i, a in enumerate(agents):
            pad = t - len(a.history)
            for k, s in enumerate(a.history):
                if not s.missing:
                    positions[i, pad + k] = (s.x, s.y)
                    velocities[i, pad + k] = (s.vx, s.vy)
                    headings[i, pad + k] = s.heading
                    observed[i, pad + k] = True
        return cls(
            ids=[a.id for a in agents],
            positions=positions,
            headings=headings,
            velocities=velocities,
            observed=observed,
            types=[a.type for a in agents],
            categories=[a.category or _S.AGENT_CATEGORY_SCORED for a in agents],
        )


def _check_shape(what: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if array.shape != shape:
        raise ValueError(f"{what}: shape {array.shape}, expected {list(shape)}")


def _finite_difference(positions: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """Velocities at 10 Hz: each step's displacement from the previous step (the next step's for the
    first one), where both are observed; zero where no neighbour is observed."""
    velocities = np.zeros_like(positions)
    if positions.shape[1] < 2:
        return velocities
    step = (positions[:, 1:] - positions[:, :-1]) * 10.0
    both = observed[:, 1:] & observed[:, :-1]
    velocities[:, 1:][both] = step[both]
    first = both[:, 0]
    velocities[first, 0] = step[first, 0]
    return velocities


def _points(what: str, points: Points, minimum: int = 2) -> list[_S.Point]:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] not in (2, 3) or array.shape[0] < minimum:
        raise ValueError(f"{what}: shape {array.shape}, expected [≥{minimum}, 2 or 3]")
    z = array[:, 2] if array.shape[1] == 3 else np.zeros(len(array))
    return [_S.Point(x=float(x), y=float(y), z=float(h)) for (x, y), h in zip(array[:, :2], z)]


class Map:
    """A vector map being built (or read): lane centerlines, lane boundaries with their marks, road
    edges and crosswalks, and the typed relations between them. The ``lanet.v1.Map`` is :attr:`proto`.

    Element ids are chosen for you (one above the largest so far) unless given; every ``add_*`` returns
    the element's id, to use in :meth:`relate`::

        m = Map()
        lane = m.add_centerline([[0, 0], [20, 0]])
        left = m.add_boundary([[0, 1.8], [20, 1.8]], mark="dashed_white")
        m.relate(left, lane, "left_boundary_of")
    """

    def __init__(self, proto: _S.Map | None = None) -> None:
        self.proto = _S.Map() if proto is None else proto
        self._next_id = 1 + max((e.id for e in self.proto.elements), default=0)

    def __len__(self) -> int:
        return len(self.proto.elements)

    def _element(self, id: int | None, points: Points, what: str) -> _S.MapElement:
        if id is None:
            id = self._next_id
        self._next_id = max(self._next_id, id + 1)
        return self.proto.elements.add(id=id, points=_points(what, points))

    def add_centerline(
        self,
        points: Points,
        *,
        lane_type: Name = "vehicle",
        is_intersection: bool = False,
        id: int | None = None,
    ) -> int:
        """Adds the centerline of a lane segment (in driving direction) and returns its id."""
        e = self._element(id, points, "centerline points")
        e.lane_centerline.lane_type = _number(LANE_TYPES, "lane_type", lane_type)
        e.lane_centerline.is_intersection = is_intersection
        return e.id

    def add_boundary(self, points: Points, *, mark: Name = "unknown", id: int | None = None) -> int:
        """Adds a lane boundary with its painted mark (a name of :data:`MARK_TYPES`)."""
        e = self._element(id, points, "boundary points")
        e.lane_boundary.mark_type = _number(MARK_TYPES, "mark", mark)
        return e.id

    def add_road_edge(self, points: Points, *, area_id: int = 0, id: int | None = None) -> int:
        """Adds a piece of a drivable area's edge (pieces of one area share ``area_id``)."""
        e = self._element(id, points, "road edge points")
        e.road_edge.area_id = area_id
        return e.id

    def add_crosswalk(self, edge1: Points, edge2: Points, *, id: int | None = None) -> int:
        """Adds a pedestrian crossing given by its two edges."""
        e = self._element(id, edge1, "crosswalk edge1")
        e.crosswalk.edge2.extend(_points("crosswalk edge2", edge2))
        return e.id

    def relate(self, from_id: int, to_id: int, kind: Name) -> None:
        """Adds the relation "``from_id`` is the ``kind`` of ``to_id``" (a name of
        :data:`RELATION_KINDS`, e.g. ``"successor"`` or ``"left_boundary_of"``)."""
        self.proto.relations.add(
            from_id=from_id, to_id=to_id, kind=_number(RELATION_KINDS, "kind", kind)
        )


@dataclass
class Scene:
    """One scene to forecast: the agents and the map (inline, or by the id a ``PutMap`` returned).

    Args:
        agents: the road users.
        map: the map inline; or
        map_id: the id of a map the server holds (exactly one of the two).
        targets: ids of the agents to forecast; default: every agent observed now.
    """

    agents: Agents
    map: Map | None = None
    map_id: str | None = None
    targets: list[str] | None = field(default=None)

    def to_request(
        self,
        request_id: str = "",
        *,
        include_scales: bool = False,
        timeout_ms: int = 0,
    ) -> _pb.predictor.SceneRequest:
        """The scene as a ``lanet.v1.SceneRequest``."""
        if (self.map is None) == (self.map_id is None):
            raise ValueError("a scene needs exactly one of map and map_id")
        request = _pb.predictor.SceneRequest(
            request_id=request_id,
            agents=self.agents.to_proto(),
            target_agent_ids=list(self.targets or []),
            timeout_ms=timeout_ms,
            include_scales=include_scales,
        )
        if self.map is not None:
            request.map.CopyFrom(self.map.proto)
        else:
            request.map_id = self.map_id
        return request

    @classmethod
    def from_request(cls, request: _pb.predictor.SceneRequest) -> "Scene":
        """The scene of a ``lanet.v1.SceneRequest``."""
        inline = request.WhichOneof("map_source") == "map"
        return cls(
            agents=Agents.from_proto(request.agents),
            map=Map(request.map) if inline else None,
            map_id=None if inline else request.map_id,
            targets=list(request.target_agent_ids) or None,
        )

    @classmethod
    def from_file(cls, path: str | Path) -> "Scene":
        """Reads a request file: an encoded ``SceneRequest``, as ``lanet record`` writes them."""
        request = _pb.predictor.SceneRequest.FromString(Path(path).read_bytes())
        return cls.from_request(request)

    @classmethod
    def from_av2(cls, scenario: str | Path, map_json: str | Path | None = None) -> "Scene":
        """Reads an Argoverse 2 scenario: ``scenario_<id>.parquet`` and its
        ``log_map_archive_<id>.json`` (found beside the parquet file when not given). The agents are
        the tracks seen in the first 5 s, the map is converted as ``lanet`` converts it (see
        :mod:`lanet_client.av2`). Needs ``pyarrow`` (``pip install 'lanet-client[av2]'``)."""
        from lanet_client import av2

        return av2.read_scene(Path(scenario), None if map_json is None else Path(map_json))
