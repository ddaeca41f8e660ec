"""Why a scene got no forecast, as exceptions that carry the gRPC code and the offending field.

The server reports a failed scene in one of two ways: as the status of a unary call (``PredictOne``,
``PutMap``) or in-band in a ``Predict`` stream (``SceneResponse.error``, after which the stream goes
on). Both become the same exception here, so callers handle errors the same way whichever RPC they use::

    try:
        forecast = client.predict(scene)
    except lanet_client.InvalidArgument as e:
        print(e.field, e.message)   # "agents[3].history[12].x", "agents[3].history[12].x: is not finite"
"""

from __future__ import annotations

import re

import grpc

from lanet_client import _pb

# `agents[3].history[12].x: …` — the server starts a message with the field path when a field is at
# fault; unary statuses carry only the message, so the field is read back from it.
_FIELD_PREFIX = re.compile(r"^([A-Za-z_]\w*(?:\[\d+\])?(?:\.[A-Za-z_]\w*(?:\[\d+\])?)*): ")


class LanetError(Exception):
    """A scene or call the server refused or could not answer.

    Attributes:
        code: the gRPC status code.
        message: the server's reason (starting with the field path when a field is at fault).
        field: the offending request field, e.g. ``agents[3].history[12].x``; ``""`` when none is.
        request_id: the ``request_id`` of the failed scene, when known.
    """

    code: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(
        self,
        message: str,
        *,
        code: grpc.StatusCode | None = None,
        field: str = "",
        request_id: str = "",
    ) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code
        self.message = message
        self.field = field
        self.request_id = request_id

    def __str__(self) -> str:
        return f"{self.code.name}: {self.message}"


class Cancelled(LanetError):
    """The call was cancelled, or its deadline passed while the scene waited (CANCELLED)."""

    code = grpc.StatusCode.CANCELLED


class InvalidArgument(LanetError):
    """The scene is malformed; :attr:`field` names the offending field (INVALID_ARGUMENT)."""

    code = grpc.StatusCode.INVALID_ARGUMENT


class DeadlineExceeded(LanetError):
    """The deadline passed before the forecast was computed (DEADLINE_EXCEEDED)."""

    code = grpc.StatusCode.DEADLINE_EXCEEDED


class NotFound(LanetError):
    """The server does not hold the ``map_id`` (it forgets least recently used maps) (NOT_FOUND)."""

    code = grpc.StatusCode.NOT_FOUND


class ResourceExhausted(LanetError):
    """The server is overloaded: queue full or too many concurrent calls (RESOURCE_EXHAUSTED)."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class Internal(LanetError):
    """The server failed to compute the forecast (INTERNAL)."""

    code = grpc.StatusCode.INTERNAL


class Unavailable(LanetError):
    """The server cannot be reached, or is draining for shutdown (UNAVAILABLE)."""

    code = grpc.StatusCode.UNAVAILABLE


_BY_CODE: dict[grpc.StatusCode, type[LanetError]] = {
    cls.code: cls
    for cls in (
        Cancelled,
        InvalidArgument,
        DeadlineExceeded,
        NotFound,
        ResourceExhausted,
        Internal,
        Unavailable,
    )
}
_BY_NUMBER: dict[int, grpc.StatusCode] = {c.value[0]: c for c in grpc.StatusCode}


def _make(code: grpc.StatusCode, message: str, field: str, request_id: str) -> LanetError:
    cls = _BY_CODE.get(code, LanetError)
    return cls(message, code=code, field=field, request_id=request_id)


def from_rpc_error(error: grpc.RpcError, request_id: str = "") -> LanetError:
    """The exception for a failed call (a unary status, or a stream that ended with an error)."""
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    message = (error.details() if hasattr(error, "details") else None) or str(error)
    match = _FIELD_PREFIX.match(message)
    return _make(code, message, match.group(1) if match else "", request_id)


def from_proto(error: _pb.predictor.Error, request_id: str = "") -> LanetError:
    """The exception for an in-band error of a ``Predict`` stream."""
    code = _BY_NUMBER.get(error.code, grpc.StatusCode.UNKNOWN)
    return _make(code, error.message, error.field, request_id)
