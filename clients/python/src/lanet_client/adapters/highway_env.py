"""highway-env as a lanet client: its road network as a lanet :class:`~lanet_client.Map`, its
vehicles' last 5 s as :class:`~lanet_client.Agents`, and the scoring of forecasts against what the
simulator then did.

Frames: highway-env draws on a screen, with y pointing *down*, so its (x, y, heading) form a
left-handed frame. lanet expects a right-handed one (headings counter-clockwise, "left" on the +y side
of a car driving along +x), so everything is mirrored through the x axis on the way in
(``y → −y``, ``heading → −heading``) and forecasts are compared in that mirrored frame. Distances are
unchanged.

Map: every lane is cut into segments of about 20 m (the lane-segment length of Argoverse 2 and of
the synthetic world the shipped model was trained on), each with

- its centerline (``lane.position(s, 0)``),
- its two side lines as lane boundaries, shared with the neighbouring lane where two lanes meet;
  highway-env's line types become marks (``STRIPED`` → dashed white, ``CONTINUOUS`` /
  ``CONTINUOUS_LINE`` → solid white, ``NONE`` → none; a line drawn from one side only takes the
  painted type),
- a side line that no other lane shares also as a road edge (the end of the drivable area),

related as Argoverse 2 relates lanes: predecessor / successor along a lane and across the network's
nodes (where one lane ends on another's start), left / right neighbour between lanes of one road,
left / right boundary. The map covers a tile around the vehicles (see :meth:`HighwayEnvAdapter.map`),
so a long road becomes a new map only every few hundred metres.

Needs ``highway-env`` (``pip install 'lanet-client[highway]'``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from lanet_client.forecast import Forecast
from lanet_client.scene import HISTORY_STEPS, Agents, Map

#: Simulator steps per second the adapter expects (lanet's tracks are 10 Hz).
STEP_HZ = 10
#: Future steps of a forecast (6 s).
HORIZON = 60
#: AV2's miss threshold on the endpoint, metres.
MISS_M = 2.0

# highway_env.road.lane.LineType values (NONE, STRIPED, CONTINUOUS, CONTINUOUS_LINE), as marks.
_MARKS = {0: "none", 1: "dashed_white", 2: "solid_white", 3: "solid_white"}
# Which type a line drawn by two lanes gets: a painted one wins over none, solid over dashed.
_PAINT_RANK = {0: 0, 1: 1, 2: 2, 3: 3}


def config(**overrides: Any) -> dict[str, Any]:
    """A highway-env configuration whose steps are 0.1 s: ``policy_frequency`` 10 Hz (default 1 Hz,
    one step per second) over a ``simulation_frequency`` of 20 Hz (two integration steps per step;
    the default 15 Hz is not a multiple of 10). No rendering is configured."""
    base: dict[str, Any] = {
        "simulation_frequency": 2 * STEP_HZ,
        "policy_frequency": STEP_HZ,
        "offscreen_rendering": True,
    }
    base.update(overrides)
    return base


def check_step(env: Any) -> None:
    """Raises ``ValueError`` unless one ``env.step`` advances the simulation by exactly 0.1 s."""
    c = env.unwrapped.config
    sim, policy = c["simulation_frequency"], c["policy_frequency"]
    if policy != STEP_HZ or sim % policy:
        raise ValueError(
            f"highway-env steps are 1/{policy} s over a {sim} Hz simulation: lanet needs 0.1 s "
            f"steps (policy_frequency=10 and a simulation_frequency that is a multiple of it); "
            f"use lanet_client.adapters.highway_env.config()"
        )


def _to_lanet(points: np.ndarray) -> np.ndarray:
    """highway-env (y down) → lanet (right-handed): mirror through the x axis."""
    out = np.array(points, dtype=np.float64)
    out[..., 1] *= -1.0
    return out


@dataclass
class _Segment:
    lane: tuple[str, str, int]
    k: int
    id: int
    centre: np.ndarray
    left: np.ndarray
    right: np.ndarray


@dataclass
class _Line:
    id: int
    points: np.ndarray
    kind: int
    lanes: int = 1


def _key(points: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    """The identity of a line: its two ends to 5 cm, in either direction."""
    a = tuple(np.round(points[0] / 0.05).astype(int).tolist())
    b = tuple(np.round(points[-1] / 0.05).astype(int).tolist())
    return (a, b) if a <= b else (b, a)  # type: ignore[return-value]


def road_map(
    network: Any,
    box: tuple[float, float, float, float] | None = None,
    *,
    segment_length: float = 20.0,
    point_spacing: float = 2.0,
) -> Map:
    """The lanet map of a highway-env ``RoadNetwork`` (see the module docs), in lanet's frame.

    Args:
        network: ``env.unwrapped.road.network``.
        box: ``(x_min, y_min, x_max, y_max)`` in highway-env's frame: only segments whose middle lies
            inside are kept (default: the whole network).
        segment_length: target length of a lane segment, metres.
        point_spacing: largest distance between two points of a polyline, metres.
    """
    segments: list[_Segment] = []
    by_lane: dict[tuple[str, str, int], dict[int, _Segment]] = {}
    m = Map()
    lanes = [
        ((a, b, i), lane)
        for a, tos in network.graph.items()
        for b, lane_list in tos.items()
        for i, lane in enumerate(lane_list)
    ]
    next_id = 1
    for index, lane in lanes:
        n = max(1, round(lane.length / segment_length))
        stations = np.linspace(0.0, lane.length, n + 1)
        for k in range(n):
            s0, s1 = stations[k], stations[k + 1]
            middle = lane.position((s0 + s1) / 2, 0)
            if box is not None and not (
                box[0] <= middle[0] <= box[2] and box[1] <= middle[1] <= box[3]
            ):
                continue
            count = max(2, math.ceil((s1 - s0) / point_spacing) + 1)
            s = np.linspace(s0, s1, count)
            half = np.array([lane.width_at(x) / 2 for x in s])
            centre = np.array([lane.position(x, 0) for x in s])
            left = np.array([lane.position(x, -h) for x, h in zip(s, half)])
            right = np.array([lane.position(x, h) for x, h in zip(s, half)])
            seg = _Segment(index, k, next_id, _to_lanet(centre), _to_lanet(left), _to_lanet(right))
            next_id += 1
            segments.append(seg)
            by_lane.setdefault(index, {})[k] = seg
            m.add_centerline(seg.centre, id=seg.id)

    # Side lines, shared where two lanes meet.
    lines: dict[Any, _Line] = {}
    sides: list[tuple[int, int, str]] = []
    lane_of = dict(lanes)
    for seg in segments:
        types = lane_of[seg.lane].line_types
        for points, kind, side in (
            (seg.left, int(types[0]), "left_boundary_of"),
            (seg.right, int(types[1]), "right_boundary_of"),
        ):
            key = _key(points)
            line = lines.get(key)
            if line is None:
                line = lines[key] = _Line(next_id, points, kind)
                next_id += 1
            else:
                line.lanes += 1
                if _PAINT_RANK[kind] > _PAINT_RANK[line.kind]:
                    line.kind = kind
            sides.append((line.id, seg.id, side))
    for line in lines.values():
        m.add_boundary(line.points, mark=_MARKS[line.kind], id=line.id)
    for line in lines.values():
        if line.lanes == 1:
            m.add_road_edge(line.points, area_id=1, id=next_id)
            next_id += 1

    # Lane graph: along each lane, across nodes, and between the lanes of one road.
    def follows(first: _Segment, then: _Segment) -> None:
        m.relate(first.id, then.id, "predecessor")
        m.relate(then.id, first.id, "successor")

    for index, by_k in by_lane.items():
        for k, seg in by_k.items():
            if k + 1 in by_k:
                follows(seg, by_k[k + 1])
        a, b, _ = index
        lane = lane_of[index]
        last = by_k.get(max(1, round(lane.length / segment_length)) - 1)
        if last is None:
            continue
        for c, lane_list in network.graph.get(b, {}).items():
            for j, nxt in enumerate(lane_list):
                start = by_lane.get((b, c, j), {}).get(0)
                if start is not None and np.hypot(*(last.centre[-1] - start.centre[0])) < 1.0:
                    follows(last, start)
    for index, by_k in by_lane.items():
        a, b, i = index
        lane = lane_of[index]
        for j in range(len(network.graph[a][b])):
            if j == i or (a, b, j) not in by_lane:
                continue
            other = lane_of[(a, b, j)]
            for k, seg in by_k.items():
                twin = by_lane[(a, b, j)].get(k)
                if twin is None:
                    continue
                s_mid = lane.length * (k + 0.5) / max(1, round(lane.length / segment_length))
                _, lateral = lane.local_coordinates(other.position(s_mid * other.length / lane.length, 0))
                width = lane.width_at(s_mid)
                if abs(abs(lateral) - width) < 0.25 * width:
                    # Negative lateral is the driver's left in highway-env.
                    m.relate(twin.id, seg.id, "left_neighbour" if lateral < 0 else "right_neighbour")
    for line_id, lane_id, side in sides:
        m.relate(line_id, lane_id, side)
    return m


@dataclass
class _Track:
    states: deque = field(default_factory=lambda: deque(maxlen=HISTORY_STEPS))


class HighwayEnvAdapter:
    """Records a highway-env simulation step by step and turns it into lanet scenes.

    Call :meth:`record` once after ``env.reset`` and after every ``env.step``; then :meth:`agents`
    gives every vehicle on the road with its last (up to) 5 s, and :meth:`map` the map tile around
    them. Vehicle ids are ``"ego"`` for the controlled vehicle and ``"v1"``, ``"v2"`` … for the others.

    Args:
        env: a highway-env environment whose steps are 0.1 s (see :func:`config`).
        tile, behind, ahead: the map covers the vehicles plus ``behind`` metres (and sideways) and
            ``ahead`` metres along x (6 s at 30 m/s is 180 m), rounded out to multiples of ``tile``
            metres, so that it changes only every few hundred metres.
    """

    def __init__(
        self, env: Any, *, tile: float = 200.0, behind: float = 50.0, ahead: float = 200.0
    ) -> None:
        check_step(env)
        self.env = env
        self.tile, self.behind, self.ahead = tile, behind, ahead
        self.step = -1
        self._tracks: dict[str, deque] = {}
        self._names: dict[int, str] = {}
        self._now: list[str] = []
        self._maps: dict[tuple[float, ...], Map] = {}

    def _name(self, vehicle: Any) -> str:
        key = id(vehicle)
        if key not in self._names:
            controlled = getattr(self.env.unwrapped, "controlled_vehicles", [])
            ego = any(vehicle is v for v in controlled)
            self._names[key] = "ego" if ego and "ego" not in self._names.values() else f"v{len(self._names)}"
        return self._names[key]

    def reset(self) -> None:
        """Forgets every track (call after ``env.reset``, before :meth:`record`)."""
        self.step = -1
        self._tracks.clear()
        self._names.clear()
        self._now = []

    def record(self) -> dict[str, np.ndarray]:
        """Records the state of every vehicle now; returns their positions (lanet frame) by id."""
        self.step += 1
        now = {}
        self._now = []
        for vehicle in self.env.unwrapped.road.vehicles:
            name = self._name(vehicle)
            x, y = vehicle.position
            vx, vy = vehicle.velocity
            state = (self.step, x, -y, -vehicle.heading, vx, -vy)
            self._tracks.setdefault(name, deque(maxlen=HISTORY_STEPS)).append(state)
            self._now.append(name)
            now[name] = np.array([x, -y])
        return now

    def agents(self) -> Agents:
        """The vehicles on the road now, with their last (up to) 50 states (lanet frame)."""
        n, t = len(self._now), HISTORY_STEPS
        positions = np.zeros((n, t, 2))
        headings = np.zeros((n, t))
        velocities = np.zeros((n, t, 2))
        observed = np.zeros((n, t), dtype=bool)
        for i, name in enumerate(self._now):
            for step, x, y, h, vx, vy in self._tracks[name]:
                k = t - 1 - (self.step - step)
                if k >= 0:
                    positions[i, k] = (x, y)
                    headings[i, k] = h
                    velocities[i, k] = (vx, vy)
                    observed[i, k] = True
        return Agents(
            ids=list(self._now),
            positions=positions,
            headings=headings,
            velocities=velocities,
            observed=observed,
            types=["vehicle"] * n,
        )

    def map(self) -> Map:
        """The map tile around the vehicles now (the same object while the tile does not change)."""
        xy = np.array([v.position for v in self.env.unwrapped.road.vehicles])
        t = self.tile
        box = (
            math.floor((xy[:, 0].min() - self.behind) / t) * t,
            math.floor((xy[:, 1].min() - self.behind) / t) * t,
            math.ceil((xy[:, 0].max() + self.ahead) / t) * t,
            math.ceil((xy[:, 1].max() + self.behind) / t) * t,
        )
        if box not in self._maps:
            self._maps = {box: road_map(self.env.unwrapped.road.network, box)}
        return self._maps[box]


@dataclass
class Scores:
    """minADE6 / minFDE6 / miss rate of the forecasts, beside constant velocity, over the forecast
    vehicles that then drove 6 s on (AV2's definitions: the best mode is the one whose endpoint is
    closest; minADE is that mode's average error; a miss is an endpoint more than 2 m off)."""

    count: int = 0
    min_ade6: float = 0.0
    min_fde6: float = 0.0
    miss_rate6: float = 0.0
    min_fde1: float = 0.0
    cv_ade: float = 0.0
    cv_fde: float = 0.0
    cv_miss_rate: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


class Scorer:
    """Scores forecasts once the simulator has driven their 6 s: :meth:`add` each forecast with the
    step it was made at, :meth:`observe` the positions after every step, :meth:`scores` at the end."""

    def __init__(self) -> None:
        self._pending: deque[tuple[int, str, np.ndarray, np.ndarray, np.ndarray]] = deque()
        self._seen: dict[str, dict[int, np.ndarray]] = {}
        self._sums = np.zeros(7)
        self._count = 0

    def add(self, step: int, forecast: Forecast, agents: Agents) -> None:
        """Keeps ``forecast`` (made at ``step`` from ``agents``) until its future has happened."""
        dt = (np.arange(HORIZON) + 1) / STEP_HZ
        for i, name in enumerate(forecast.agent_ids):
            a = agents.ids.index(name)
            cv = agents.positions[a, -1] + agents.velocities[a, -1] * dt[:, None]
            self._pending.append(
                (step, name, forecast.trajectories[i], forecast.probabilities[i], cv)
            )

    def observe(self, step: int, positions: dict[str, np.ndarray]) -> None:
        """Records where every vehicle is at ``step``; scores the forecasts whose 6 s are over."""
        for name, xy in positions.items():
            self._seen.setdefault(name, {})[step] = xy
        while self._pending and self._pending[0][0] + HORIZON <= step:
            made, name, trajectories, probabilities, cv = self._pending.popleft()
            track = self._seen.get(name, {})
            steps = range(made + 1, made + HORIZON + 1)
            if not all(s in track for s in steps):
                continue
            truth = np.stack([track[s] for s in steps])
            errors = np.linalg.norm(trajectories - truth[None], axis=-1)  # [K, 60]
            best = int(np.argmin(errors[:, -1]))
            cv_errors = np.linalg.norm(cv - truth, axis=-1)
            self._sums += [
                errors[best].mean(),
                errors[best, -1],
                errors[best, -1] > MISS_M,
                errors[int(np.argmax(probabilities)), -1],
                cv_errors.mean(),
                cv_errors[-1],
                cv_errors[-1] > MISS_M,
            ]
            self._count += 1
        # Positions older than any pending forecast are no longer needed.
        oldest = self._pending[0][0] if self._pending else step
        for track in self._seen.values():
            for s in [s for s in track if s <= oldest]:
                del track[s]

    def new_episode(self) -> None:
        """Drops the forecasts still waiting for their future and the tracks (the totals go on)."""
        self._pending.clear()
        self._seen.clear()

    def scores(self) -> Scores:
        if self._count == 0:
            return Scores()
        mean = self._sums / self._count
        return Scores(self._count, *mean.tolist())


def run_episode(
    env: Any,
    session: Any,
    *,
    steps: int,
    seed: int,
    warmup: int = HISTORY_STEPS,
    policy: Callable[[Any], Any] | None = None,
    on_reset: Callable[[Any], None] | None = None,
    on_step: Callable[[int, Forecast], None] | None = None,
) -> tuple[Scores, list[Forecast]]:
    """Drives ``env`` through ``steps`` forecasts: after ``warmup`` steps of history, every 0.1 s
    step becomes one ``session.tick`` (``session``: an open :meth:`lanet_client.Client.stream`;
    its map is set from :meth:`HighwayEnvAdapter.map` whenever the tile changes), and every forecast
    is scored once its 6 s have been simulated. When an episode ends early (the ego crashed) the
    environment is reset with the next seed and the run goes on (the forecasts still waiting for
    their future are dropped). ``policy(env)`` picks the ego's action (default: keep lane and speed);
    ``on_reset(env)`` is called after every ``env.reset`` (e.g. to change the vehicles' speeds),
    ``on_step(i, forecast)`` after every tick. Returns the scores and the forecasts."""
    adapter = HighwayEnvAdapter(env)
    scorer = Scorer()
    forecasts: list[Forecast] = []
    act = policy or _idle
    episode_seed = seed
    env.reset(seed=episode_seed)
    if on_reset is not None:
        on_reset(env)
    adapter.record()
    history = 0
    road: Map | None = None
    while len(forecasts) < steps:
        if history >= warmup:
            tile = adapter.map()
            if tile is not road:
                session.set_map(tile)
                road = tile
            agents = adapter.agents()
            forecast = session.tick(agents)
            scorer.add(adapter.step, forecast, agents)
            forecasts.append(forecast)
            if on_step is not None:
                on_step(len(forecasts), forecast)
        _, _, terminated, truncated, _ = env.step(act(env))
        if terminated or truncated:
            episode_seed += 1
            env.reset(seed=episode_seed)
            if on_reset is not None:
                on_reset(env)
            adapter.reset()
            scorer.new_episode()
            adapter.record()
            history = 0
            continue
        positions = adapter.record()
        scorer.observe(adapter.step, positions)
        history += 1
    return scorer.scores(), forecasts


def scale_speeds(env: Any, factor: float) -> None:
    """Multiplies every vehicle's speed and target speed by ``factor`` (call after ``env.reset``).
    highway-env's traffic drives at 20–30 m/s; ``factor=0.5`` brings it to the 10–15 m/s of urban
    roads."""
    for v in env.unwrapped.road.vehicles:
        v.speed *= factor
        if hasattr(v, "target_speeds"):  # the controlled vehicle picks among fixed target speeds
            v.target_speeds = np.asarray(v.target_speeds) * factor
            v.speed_index = v.speed_to_index(v.speed)
            v.target_speed = v.index_to_speed(v.speed_index)
        elif hasattr(v, "target_speed"):
            v.target_speed *= factor


def _idle(env: Any) -> Any:
    """highway-env's IDLE meta-action (keep lane and speed) where the action space has one."""
    actions = getattr(env.unwrapped.action_type, "actions_indexes", None)
    return actions.get("IDLE", 1) if actions else env.action_space.sample()
