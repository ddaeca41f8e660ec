"""What the server answers: forecasts as numpy arrays (:class:`Forecast`), per-request
:class:`Timings`, and the served model (:class:`ModelInfo`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lanet_client import _pb


@dataclass(frozen=True)
class Timings:
    """Where the time of one request went, in seconds, as the server measured it."""

    total_seconds: float
    prepare_seconds: float
    queue_seconds: float
    model_seconds: float
    batch_scenes: int
    batch_agents: int
    #: Whether the map encoding came from the server's cache.
    map_cache_hit: bool

    @classmethod
    def from_proto(cls, t: _pb.predictor.Timings) -> "Timings":
        return cls(
            t.total_seconds,
            t.prepare_seconds,
            t.queue_seconds,
            t.model_seconds,
            t.batch_scenes,
            t.batch_agents,
            t.map_cache_hit,
        )


@dataclass(frozen=True)
class Forecast:
    """The forecast of one scene, in the frame the scene was sent in.

    ``A`` forecast agents (in the order of the request's targets, or of its agents by default), ``K``
    modes each (most probable first), ``H`` future steps (60: step ``i`` is ``(i + 1) / 10`` s after now).

    Attributes:
        agent_ids: the ``A`` forecast agents.
        trajectories: ``[A, K, H, 2]`` future x, y in metres.
        headings: ``[A, K, H]`` future headings, radians.
        probabilities: ``[A, K]``; each agent's row sums to 1.
        scales: ``[A, K, H, 2]`` Laplace scales (metres) along the agent's current heading and across
            it, or ``None`` unless requested with ``include_scales`` (and the model has them).
        model_id, map_id, request_id: as the server echoes them; pass ``map_id`` instead of the map
            next time.
        timings: the server's timings of this request.
    """

    agent_ids: list[str]
    trajectories: np.ndarray
    headings: np.ndarray
    probabilities: np.ndarray
    scales: np.ndarray | None
    model_id: str
    map_id: str
    request_id: str
    timings: Timings

    def __len__(self) -> int:
        return len(self.agent_ids)

    def index(self, agent_id: str) -> int:
        """The row of ``agent_id`` in the arrays (``ValueError`` if it was not forecast)."""
        return self.agent_ids.index(agent_id)

    def most_likely(self) -> np.ndarray:
        """``[A, H, 2]``: each agent's most probable trajectory."""
        best = np.argmax(self.probabilities, axis=1)
        return self.trajectories[np.arange(len(self.agent_ids)), best]

    @classmethod
    def from_proto(cls, response: _pb.predictor.SceneResponse) -> "Forecast":
        agents = response.agents
        k = max((len(a.trajectories) for a in agents), default=0)
        h = max((len(t.x) for a in agents for t in a.trajectories), default=0)
        shape = (len(agents), k, h)
        xy = np.zeros(shape + (2,))
        headings = np.zeros(shape)
        probabilities = np.zeros(shape[:2])
        has_scales = any(len(t.scale_forward) for a in agents for t in a.trajectories)
        scales = np.zeros(shape + (2,)) if has_scales else None
        for i, a in enumerate(agents):
            for j, t in enumerate(a.trajectories):
                probabilities[i, j] = t.probability
                xy[i, j, :, 0] = t.x
                xy[i, j, :, 1] = t.y
                headings[i, j] = t.heading
                if scales is not None:
                    scales[i, j, :, 0] = t.scale_forward
                    scales[i, j, :, 1] = t.scale_left
        return cls(
            agent_ids=[a.agent_id for a in agents],
            trajectories=xy,
            headings=headings,
            probabilities=probabilities,
            scales=scales,
            model_id=response.model_id,
            map_id=response.map_id,
            request_id=response.request_id,
            timings=Timings.from_proto(response.timings),
        )


@dataclass(frozen=True)
class ModelInfo:
    """The model a server runs (``GetModelInfo``)."""

    model_id: str
    name: str
    preset: str
    parameter_count: int
    num_modes: int
    horizon_steps: int
    #: CAIP's configured threshold; ``None`` when the model runs without CAIP.
    caip_theta: float | None
    #: CAIP's learned thresholds per pruned edge set (``"pl2a"``, ``"pl2m"``).
    caip_thresholds: dict[str, float]
    has_scales: bool
    max_agents: int
    max_map_elements: int
    max_map_points: int
    #: SHA-256 of the checkpoint the weights were imported from (``lanet import``); ``""`` otherwise.
    source_sha256: str = ""

    @classmethod
    def from_proto(cls, m: _pb.predictor.ModelInfo) -> "ModelInfo":
        return cls(
            model_id=m.model_id,
            name=m.name,
            preset=m.preset,
            parameter_count=m.parameter_count,
            num_modes=m.num_modes,
            horizon_steps=m.horizon_steps,
            caip_theta=m.caip_theta if m.HasField("caip_theta") else None,
            caip_thresholds=dict(m.caip_thresholds),
            has_scales=m.has_scales,
            max_agents=m.max_agents,
            max_map_elements=m.max_map_elements,
            max_map_points=m.max_map_points,
            source_sha256=m.source_sha256,
        )
