"""highway-env driving a real `lanet serve`: a short seeded episode, and the map the adapter builds."""

from __future__ import annotations

from collections import Counter

import gymnasium as gym
import highway_env  # noqa: F401  (registers the environments)
import numpy as np
import pytest

import lanet_client
from lanet_client.adapters import highway_env as adapter

from conftest import Server

S = lanet_client.scene._S


def make_env(**config: object) -> gym.Env:
    return gym.make(
        "highway-v0",
        config=adapter.config(lanes_count=3, vehicles_count=8, duration=1000, **config),
    )


def test_steps_must_be_a_tenth_of_a_second() -> None:
    with pytest.raises(ValueError, match="policy_frequency=10"):
        adapter.HighwayEnvAdapter(gym.make("highway-v0"))  # highway-env's default: 1 s steps


def test_the_road_becomes_lanes_with_typed_boundaries_and_edges() -> None:
    env = make_env()
    env.reset(seed=3)
    road = adapter.road_map(env.unwrapped.road.network, (0, -50, 200, 50))
    kinds = Counter(e.WhichOneof("kind") for e in road.proto.elements)
    # 3 lanes × 10 segments of 20 m; 4 lines each; the two outer lines are road edges too.
    assert kinds == {"lane_centerline": 30, "lane_boundary": 40, "road_edge": 20}
    elements = {e.id: e for e in road.proto.elements}
    relations = Counter(r.kind for r in road.proto.relations)
    assert relations[S.RELATION_KIND_LEFT_BOUNDARY_OF] == 30
    assert relations[S.RELATION_KIND_RIGHT_BOUNDARY_OF] == 30
    assert relations[S.RELATION_KIND_PREDECESSOR] == relations[S.RELATION_KIND_SUCCESSOR] == 27
    assert relations[S.RELATION_KIND_LEFT_NEIGHBOUR] == relations[S.RELATION_KIND_RIGHT_NEIGHBOUR] == 20

    # Mirrored into a right-handed frame: highway-env's lane 0 (y = 0, the leftmost lane) is at
    # y = 0, its neighbours at y = -4 and -8; each lane's left boundary lies on its +y side.
    def y_of(e: object) -> float:
        return float(np.mean([p.y for p in e.points]))  # type: ignore[attr-defined]

    centre_ys = sorted({round(y_of(e)) for e in elements.values() if e.HasField("lane_centerline")})
    assert centre_ys == [-8, -4, 0]
    marks = {}
    for r in road.proto.relations:
        if r.kind in (S.RELATION_KIND_LEFT_BOUNDARY_OF, S.RELATION_KIND_RIGHT_BOUNDARY_OF):
            line, lane = elements[r.from_id], elements[r.to_id]
            left = r.kind == S.RELATION_KIND_LEFT_BOUNDARY_OF
            assert (y_of(line) > y_of(lane)) == left
            marks[round(y_of(line))] = line.lane_boundary.mark_type
    # Solid outer lines, dashed lines between lanes.
    assert marks == {
        2: S.MARK_TYPE_SOLID_WHITE,
        -2: S.MARK_TYPE_DASHED_WHITE,
        -6: S.MARK_TYPE_DASHED_WHITE,
        -10: S.MARK_TYPE_SOLID_WHITE,
    }
    edge_ys = {round(y_of(e)) for e in elements.values() if e.HasField("road_edge")}
    assert edge_ys == {2, -10}


def test_a_seeded_episode_round_trips_and_scores(server: Server) -> None:
    env = make_env()
    with lanet_client.Client(server.addr, timeout=30) as client:
        with client.stream() as session:
            # At urban speeds (10-15 m/s), those of the synthetic world the model was trained on.
            scores, forecasts = adapter.run_episode(
                env,
                session,
                steps=70,
                seed=7,
                warmup=20,
                on_reset=lambda e: adapter.scale_speeds(e, 0.5),
            )
    assert len(forecasts) == 70
    for f in forecasts:
        assert len(f) >= 8, "every vehicle on the road is forecast"
        assert f.trajectories.shape[1:] == (6, 60, 2)
        assert np.isfinite(f.trajectories).all()
        np.testing.assert_allclose(f.probabilities.sum(axis=1), 1.0, atol=1e-5)
        assert (np.diff(f.probabilities, axis=1) <= 1e-12).all()
    # The map changes only when the traffic has moved into the next tile; every other tick reuses
    # the session's map encoding.
    changes = [i for i in range(1, 70) if forecasts[i].map_id != forecasts[i - 1].map_id]
    assert len(changes) <= 3, changes
    for i, f in enumerate(forecasts[1:], start=1):
        assert f.timings.map_cache_hit or i in changes, i
    # The forecasts of the first 10 steps have seen their 6 s.
    assert scores.count >= 10 * 8
    for value in scores.as_dict().values():
        assert np.isfinite(value)
    # The frames agree: everybody drives along +x in its lane, and so do the forecasts (a mirrored
    # or misplaced scene would send them sideways or backwards).
    for f in forecasts[::10]:
        ends = f.most_likely()[:, -1]
        assert (ends[:, 0] > f.trajectories[:, :, 0, 0].mean(axis=1) + 20).all(), ends
        # Sideways: a vehicle's most likely mode may change lanes (one did by two, 8.1 m), but a
        # mirrored or misplaced frame sends the typical vehicle off its lane and some off the road.
        lateral = np.abs(ends[:, 1] - f.trajectories[:, 0, 0, 1])
        assert np.median(lateral) < 4.0 and (lateral < 12).all(), ends
    # Straight lanes at steady speeds: constant velocity is within metres after 6 s, and the model's
    # best of 6 is too (measured: 3.0 m against constant velocity's 0.9 m).
    assert 0 < scores.cv_fde < 3 and 0 < scores.min_fde6 < 10, scores


def test_the_scorer_uses_the_endpoint_best_mode() -> None:
    agents = lanet_client.Agents(
        ids=["a"],
        positions=np.array([[[0.0, 0.0], [1.0, 0.0]]]),
    )  # 10 m/s along x
    t = (np.arange(60) + 1) / 10
    truth = np.stack([1 + 10 * t, np.zeros(60)], -1)
    good = truth + [0.0, 1.0]  # 1 m off everywhere
    bad = truth.copy()
    bad[:55] += [0.0, 0.1]
    bad[55:] += [0.0, 3.0]  # the smaller average error (0.34 m), but 3 m off at the end
    forecast = lanet_client.Forecast(
        agent_ids=["a"],
        trajectories=np.stack([bad, good] + [good + 50] * 4)[None],
        headings=np.zeros((1, 6, 60)),
        probabilities=np.array([[0.5, 0.3, 0.05, 0.05, 0.05, 0.05]]),
        scales=None,
        model_id="m",
        map_id="",
        request_id="0",
        timings=None,  # type: ignore[arg-type]
    )
    scorer = adapter.Scorer()
    scorer.add(0, forecast, agents)
    for step in range(1, 61):
        scorer.observe(step, {"a": truth[step - 1]})
    s = scorer.scores()
    assert s.count == 1
    assert s.min_fde6 == pytest.approx(1.0) and s.min_ade6 == pytest.approx(1.0)
    assert s.min_fde1 == pytest.approx(3.0)  # the most probable mode
    assert s.miss_rate6 == 0.0
    assert s.cv_fde == pytest.approx(0.0, abs=1e-9) and s.cv_miss_rate == 0.0
