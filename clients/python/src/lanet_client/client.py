"""The connection to a ``lanet serve``: one-shot forecasts (:meth:`Client.predict`) and the streaming
session of a simulator or planner (:meth:`Client.stream`)."""

from __future__ import annotations

import itertools
import queue
import threading
from types import TracebackType
from typing import Iterator

import grpc

from lanet_client import _pb, errors
from lanet_client.forecast import Forecast, ModelInfo
from lanet_client.scene import Agents, Map, Scene

_DEFAULT = object()
_CLOSE = object()


def _target(addr: str) -> str:
    """A gRPC target from ``host:port`` or ``http://host:port`` (as the ``lanet`` CLI takes it)."""
    for scheme in ("http://", "grpc://"):
        if addr.startswith(scheme):
            return addr[len(scheme) :]
    return addr


class Client:
    """A connection to a lanet prediction server.

    Args:
        addr: ``host:port`` (``http://host:port`` also works).
        timeout: deadline of each unary call in seconds (``None``: none). A scene whose forecast has
            not started by then is dropped by the server and raises :class:`~lanet_client.DeadlineExceeded`.
        max_message_mib: largest message sent or received (the server's default limit is 64 MiB).
        options: further gRPC channel options, e.g. ``[("grpc.lb_policy_name", "round_robin")]``.

    Use it as a context manager, or call :meth:`close`::

        with Client("127.0.0.1:50051", timeout=5) as client:
            forecast = client.predict(scene)
    """

    def __init__(
        self,
        addr: str = "127.0.0.1:50051",
        *,
        timeout: float | None = 30.0,
        max_message_mib: int = 64,
        options: list[tuple[str, object]] | None = None,
    ) -> None:
        limit = max_message_mib * (1 << 20)
        channel_options = [
            ("grpc.max_send_message_length", limit),
            ("grpc.max_receive_message_length", limit),
            *(options or []),
        ]
        self.addr = addr
        self.timeout = timeout
        self._channel = grpc.insecure_channel(_target(addr), options=channel_options)
        self._stub = _pb.predictor_grpc.PredictorStub(self._channel)
        self._ids = itertools.count()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Closes the connection (open streams end with it)."""
        self._channel.close()

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Waits until the connection is up; :class:`~lanet_client.Unavailable` after ``timeout`` s."""
        try:
            grpc.channel_ready_future(self._channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            raise errors.Unavailable(f"{self.addr}: no connection within {timeout} s") from None

    def _deadline(self, timeout: object) -> float | None:
        return self.timeout if timeout is _DEFAULT else timeout  # type: ignore[return-value]

    def model_info(self, *, timeout: float | None = _DEFAULT) -> ModelInfo:  # type: ignore[assignment]
        """The model this server runs (``GetModelInfo``)."""
        try:
            info = self._stub.GetModelInfo(
                _pb.predictor.GetModelInfoRequest(), timeout=self._deadline(timeout)
            )
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e) from None
        return ModelInfo.from_proto(info)

    def put_map(self, map: Map, *, timeout: float | None = _DEFAULT) -> str:  # type: ignore[assignment]
        """Stores ``map`` on the server and returns its id (its content hash: the same map always
        gets the same id). Raises :class:`~lanet_client.InvalidArgument` naming the bad element."""
        try:
            response = self._stub.PutMap(
                _pb.predictor.PutMapRequest(map=map.proto), timeout=self._deadline(timeout)
            )
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e) from None
        return response.map_id

    def predict(
        self,
        scene: Scene,
        *,
        include_scales: bool = False,
        timeout: float | None = _DEFAULT,  # type: ignore[assignment]
        request_id: str | None = None,
    ) -> Forecast:
        """Forecasts one scene (``PredictOne``).

        Raises:
            InvalidArgument: the scene is malformed (``.field`` names the field).
            NotFound: the scene's ``map_id`` is not held by the server.
            DeadlineExceeded: the deadline passed before the forecast was computed.
            ResourceExhausted, Unavailable: the server is overloaded or draining.
        """
        request_id = str(next(self._ids)) if request_id is None else request_id
        request = scene.to_request(request_id, include_scales=include_scales)
        try:
            response = self._stub.PredictOne(request, timeout=self._deadline(timeout))
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e, request_id) from None
        return Forecast.from_proto(response)

    def stream(
        self,
        map: Map | None = None,
        *,
        map_id: str | None = None,
        include_scales: bool = False,
        timeout: float | None = None,
    ) -> "StreamSession":
        """Opens a ``Predict`` stream for a simulator or planner loop: the map is sent once
        (``PutMap``) and every tick refers to it by id, so the server reuses its cached encoding.

        Args:
            map: the map of the session (or give ``map_id`` of a map the server holds).
            include_scales: ask for Laplace scales on every tick.
            timeout: deadline of the whole stream in seconds (``None``: none; per tick, use
                ``tick(..., timeout_ms=…)``).

        ::

            with client.stream(map=road) as session:
                for step in range(steps):
                    forecast = session.tick(agents_now())
        """
        return StreamSession(self, map, map_id, include_scales, timeout)


class StreamSession:
    """One ``Predict`` stream: one scene per :meth:`tick`, answered in order. A failed tick raises
    its error and the stream goes on. Made by :meth:`Client.stream`; use it as a context manager."""

    def __init__(
        self,
        client: Client,
        map: Map | None,
        map_id: str | None,
        include_scales: bool,
        timeout: float | None,
    ) -> None:
        if map is not None and map_id is not None:
            raise ValueError("give map or map_id, not both")
        self._client = client
        self._map = map
        #: The id of the session's map; ticks refer to the map by it.
        self.map_id = map_id
        self._include_scales = include_scales
        self._timeout = timeout
        self._requests: queue.Queue[object] = queue.Queue()
        self._responses: Iterator[_pb.predictor.SceneResponse] | None = None
        self._lock = threading.Lock()
        self._ticks = itertools.count()
        #: How many ticks were sent.
        self.ticks = 0

    def __enter__(self) -> "StreamSession":
        self.open()
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    def open(self) -> None:
        """Sends the map (``PutMap``) and opens the stream; done by ``with``."""
        if self._responses is not None:
            return
        if self._map is not None and self.map_id is None:
            self.map_id = self._client.put_map(self._map)
        requests = iter(self._requests.get, _CLOSE)
        self._responses = self._client._stub.Predict(requests, timeout=self._timeout)

    def close(self) -> None:
        """Ends the stream after the answers already asked for."""
        if self._responses is None:
            return
        self._requests.put(_CLOSE)
        try:
            for _ in self._responses:
                pass
        except grpc.RpcError:
            pass
        self._responses = None

    def set_map(self, map: Map) -> str:
        """Switches the session to another map (sent once with ``PutMap``); returns its id."""
        self._map = map
        self.map_id = self._client.put_map(map)
        return self.map_id

    def tick(
        self,
        agents: Agents,
        *,
        targets: list[str] | None = None,
        timeout_ms: int = 0,
    ) -> Forecast:
        """Forecasts the agents of this tick on the session's map.

        Args:
            agents: the road users with their history up to now.
            targets: ids of the agents to forecast; default: every agent observed now.
            timeout_ms: drop this tick (:class:`~lanet_client.DeadlineExceeded`) if its forecast has
                not started within this many milliseconds of its arrival (0: no limit).

        A map the server has forgotten (NOT_FOUND on ``map_id``) is sent again and the tick retried
        once.
        """
        if self.map_id is None:
            raise ValueError("the session has no map: give map= or map_id=, or call set_map()")
        scene = Scene(agents=agents, map_id=self.map_id, targets=targets)
        response = self._exchange(scene, timeout_ms)
        error = response.error if response.HasField("error") else None
        if (
            error is not None
            and error.code == _pb.predictor.STATUS_CODE_NOT_FOUND
            and error.field == "map_id"
            and self._map is not None
        ):
            self.map_id = self._client.put_map(self._map)
            scene.map_id = self.map_id
            response = self._exchange(scene, timeout_ms)
            error = response.error if response.HasField("error") else None
        if error is not None:
            raise errors.from_proto(error, response.request_id)
        return Forecast.from_proto(response)

    def _exchange(self, scene: Scene, timeout_ms: int) -> _pb.predictor.SceneResponse:
        if self._responses is None:
            raise RuntimeError("the session is not open: use `with client.stream(...) as s`")
        request_id = str(next(self._ticks))
        request = scene.to_request(
            request_id, include_scales=self._include_scales, timeout_ms=timeout_ms
        )
        with self._lock:
            self._requests.put(request)
            self.ticks += 1
            try:
                response = next(self._responses)
            except StopIteration:
                raise errors.Unavailable("the server ended the stream") from None
            except grpc.RpcError as e:
                self._responses = None
                raise errors.from_rpc_error(e, request_id) from None
        if response.request_id != request_id:
            raise errors.Internal(
                f"answer to {response.request_id!r} where {request_id!r} was expected"
            )
        return response
