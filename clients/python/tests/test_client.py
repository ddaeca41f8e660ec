"""The client against a real `lanet serve` with the shipped model."""

from __future__ import annotations

import math
from pathlib import Path

import grpc
import numpy as np
import pytest

import lanet_client
from lanet_client import Agents, Client, Forecast, Map, Scene, _pb

from conftest import DATA, Server, recorded_scenes


def assert_sane(forecast: Forecast, scene: Scene, k: int = 6, horizon: int = 60) -> None:
    """A forecast of every agent observed now, in order, K modes each, finite, ordered."""
    observed_now = [i for i, ok in zip(scene.agents.ids, scene.agents.observed[:, -1]) if ok]
    assert forecast.agent_ids == (scene.targets or observed_now)
    a = len(forecast.agent_ids)
    assert forecast.trajectories.shape == (a, k, horizon, 2)
    assert forecast.headings.shape == (a, k, horizon)
    assert forecast.probabilities.shape == (a, k)
    assert np.isfinite(forecast.trajectories).all() and np.isfinite(forecast.headings).all()
    np.testing.assert_allclose(forecast.probabilities.sum(axis=1), 1.0, atol=1e-5)
    assert (np.diff(forecast.probabilities, axis=1) <= 1e-12).all(), "modes not most probable first"


def test_model_info_names_the_shipped_model(client: Client) -> None:
    info = client.model_info()
    assert info.name == "lanet-small" and info.preset == "small"
    assert (info.num_modes, info.horizon_steps) == (6, 60)
    assert info.model_id.startswith("lanet-small@")
    assert info.parameter_count > 100_000
    assert set(info.caip_thresholds) == {"pl2a", "pl2m"} and info.caip_theta is not None
    assert info.max_agents > 0 and info.max_map_elements > 0


@pytest.mark.parametrize("path", recorded_scenes(), ids=lambda p: p.stem)
def test_every_recorded_scene_round_trips(client: Client, path: Path) -> None:
    scene = Scene.from_file(path)
    request = _pb.predictor.SceneRequest.FromString(path.read_bytes())
    # The scene rebuilt from arrays is the recorded request, field for field.
    assert scene.to_request(request.request_id) == request

    forecast = client.predict(scene, include_scales=True)
    assert_sane(forecast, scene)
    assert forecast.model_id.startswith("lanet-small@")
    assert forecast.scales is not None and (forecast.scales > 0).all()


def test_the_arrays_hold_exactly_what_the_server_sent(client: Client, server: Server) -> None:
    path = DATA / "recorded" / "synth-2.pb"
    request = _pb.predictor.SceneRequest.FromString(path.read_bytes())
    with grpc.insecure_channel(server.addr) as channel:
        raw = _pb.predictor_grpc.PredictorStub(channel).PredictOne(request, timeout=30)
    forecast = Forecast.from_proto(raw)
    assert forecast.agent_ids == [a.agent_id for a in raw.agents]
    assert (forecast.map_id, forecast.model_id) == (raw.map_id, raw.model_id)
    for i, agent in enumerate(raw.agents):
        for j, t in enumerate(agent.trajectories):
            assert forecast.probabilities[i, j] == t.probability
            assert forecast.trajectories[i, j, :, 0].tolist() == list(t.x)
            assert forecast.trajectories[i, j, :, 1].tolist() == list(t.y)
            assert forecast.headings[i, j].tolist() == list(t.heading)
    # The client's own call gives the same forecast (up to the last bits of a batched forward).
    again = client.predict(Scene.from_request(request))
    np.testing.assert_allclose(again.trajectories, forecast.trajectories, atol=1e-3)


def test_from_av2_reads_what_lanet_record_wrote() -> None:
    recorded = sorted((DATA / "recorded").glob("av2-*.pb"))
    assert len(recorded) == 7
    for path in recorded:
        scenario = path.stem.removeprefix("av2-")
        folder = DATA / "av2" / "scenarios" / scenario
        scene = Scene.from_av2(folder / f"scenario_{scenario}.parquet")
        want = _pb.predictor.SceneRequest.FromString(path.read_bytes())
        assert scene.to_request(want.request_id) == want, scenario


def test_a_stream_session_sends_its_map_once_and_hits_the_cache(client: Client) -> None:
    scene = Scene.from_file(DATA / "recorded" / "synth-1.pb")
    alone = client.predict(scene)
    with client.stream(map=scene.map) as session:
        assert session.map_id == alone.map_id, "PutMap's id is the map's content hash"
        forecasts = [session.tick(scene.agents) for _ in range(3)]
    assert session.ticks == 3
    for f in forecasts:
        assert_sane(f, scene)
        assert f.map_id == alone.map_id
        assert f.timings.map_cache_hit, "every tick reuses the cached map encoding"
        np.testing.assert_allclose(f.trajectories, alone.trajectories, atol=1e-3)


def test_a_forgotten_map_is_sent_again(server: Server, client: Client) -> None:
    scenes = [Scene.from_file(DATA / "recorded" / f"synth-{i}.pb") for i in range(3)]
    with client.stream(map=scenes[0].map) as session:
        first = session.tick(scenes[0].agents)
        # The test server holds 2 maps: two others make it forget this session's.
        for other in scenes[1:]:
            client.put_map(other.map)
        with pytest.raises(lanet_client.NotFound) as e:
            client.predict(Scene(scenes[0].agents, map_id=session.map_id))
        assert e.value.field == "map_id"
        again = session.tick(scenes[0].agents)
    assert again.agent_ids == first.agent_ids and again.map_id == first.map_id


def test_an_invalid_scene_raises_naming_the_field(client: Client) -> None:
    scene = Scene.from_file(DATA / "recorded" / "synth-0.pb")
    a = scene.agents
    assert a.observed[6, 12], "the test breaks an observed state"
    positions = a.positions.copy()
    positions[6, 12, 0] = math.nan
    bad = Agents(a.ids, positions, a.headings, a.velocities, a.observed, a.types, a.categories)
    with pytest.raises(lanet_client.InvalidArgument) as e:
        client.predict(Scene(bad, map=scene.map))
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.field == "agents[6].history[12].x", e.value.message
    assert "agents[6].history[12].x" in str(e.value)

    # In a stream the same error comes in-band, and the stream goes on.
    with client.stream(map=scene.map) as session:
        with pytest.raises(lanet_client.InvalidArgument) as e:
            session.tick(bad)
        assert e.value.field == "agents[6].history[12].x"
        assert_sane(session.tick(scene.agents), scene)

    with pytest.raises(lanet_client.InvalidArgument) as e:
        empty = Map()
        empty.add_centerline([[0, 0], [math.inf, 0]])
        client.put_map(empty)
    assert e.value.field.startswith("map.elements[0].points[1]"), e.value.message


def test_a_deadline_shorter_than_a_forward_raises_deadline_exceeded(server: Server) -> None:
    scene = Scene.from_file(DATA / "recorded" / "av2-0a1e6f0a-1817-4a98-b02e-db8c9327d151.pb")
    with Client(server.addr, timeout=30) as client:
        took = client.predict(scene).timings.model_seconds
        assert took > 0.01, f"the forward took {took} s: too fast to test a shorter deadline"
        with pytest.raises(lanet_client.DeadlineExceeded) as e:
            client.predict(scene, timeout=0.005)
        assert e.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        # The server goes on serving.
        assert_sane(client.predict(scene), scene)


def test_numpy_agents_on_a_hand_built_map(client: Client) -> None:
    """The README's example: two cars on a straight two-lane road, built from arrays."""
    road = Map()
    lanes = [road.add_centerline([[x, y] for x in range(0, 201, 10)]) for y in (0.0, 3.5)]
    marks = {-1.75: "solid_white", 1.75: "dashed_white", 5.25: "solid_white"}
    lines = {y: road.add_boundary([[0, y], [200, y]], mark=m) for y, m in marks.items()}
    road.relate(lines[-1.75], lanes[0], "right_boundary_of")
    road.relate(lines[1.75], lanes[0], "left_boundary_of")
    road.relate(lines[1.75], lanes[1], "right_boundary_of")
    road.relate(lines[5.25], lanes[1], "left_boundary_of")
    road.relate(lanes[1], lanes[0], "left_neighbour")
    road.relate(lanes[0], lanes[1], "right_neighbour")
    t = np.arange(50) / 10.0
    positions = np.stack(
        [np.stack([10 + 15 * t, np.zeros(50)], -1), np.stack([5 + 20 * t, np.full(50, 3.5)], -1)]
    )
    agents = Agents(ids=["a", "b"], positions=positions)
    np.testing.assert_allclose(agents.velocities[0, 1:], [[15, 0]] * 49)
    forecast = client.predict(Scene(agents, map=road))
    assert_sane(forecast, Scene(agents, map=road))
    # Both keep going forward, in the global frame.
    assert (forecast.most_likely()[:, -1, 0] > positions[:, -1, 0] + 30).all()


def test_reflection_v1alpha_lists_the_services(server: Server) -> None:
    """Python's grpcio-reflection speaks v1alpha only."""
    from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
        ProtoReflectionDescriptorDatabase,
    )

    with grpc.insecure_channel(server.addr) as channel:
        services = ProtoReflectionDescriptorDatabase(channel).get_services()
    assert "lanet.v1.Predictor" in services and "grpc.health.v1.Health" in services, services


def test_an_address_nobody_answers_on_is_unavailable() -> None:
    from conftest import free_port

    with Client(f"127.0.0.1:{free_port()}", timeout=2) as client:
        with pytest.raises(lanet_client.Unavailable):
            client.model_info()
