from lanet_client._proto.lanet.v1 import scene_pb2 as _scene_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class StatusCode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    STATUS_CODE_OK: _ClassVar[StatusCode]
    STATUS_CODE_CANCELLED: _ClassVar[StatusCode]
    STATUS_CODE_INVALID_ARGUMENT: _ClassVar[StatusCode]
    STATUS_CODE_DEADLINE_EXCEEDED: _ClassVar[StatusCode]
    STATUS_CODE_NOT_FOUND: _ClassVar[StatusCode]
    STATUS_CODE_RESOURCE_EXHAUSTED: _ClassVar[StatusCode]
    STATUS_CODE_INTERNAL: _ClassVar[StatusCode]
    STATUS_CODE_UNAVAILABLE: _ClassVar[StatusCode]
STATUS_CODE_OK: StatusCode
STATUS_CODE_CANCELLED: StatusCode
STATUS_CODE_INVALID_ARGUMENT: StatusCode
STATUS_CODE_DEADLINE_EXCEEDED: StatusCode
STATUS_CODE_NOT_FOUND: StatusCode
STATUS_CODE_RESOURCE_EXHAUSTED: StatusCode
STATUS_CODE_INTERNAL: StatusCode
STATUS_CODE_UNAVAILABLE: StatusCode

class SceneRequest(_message.Message):
    __slots__ = ("request_id", "agents", "map", "map_id", "target_agent_ids", "timeout_ms", "include_scales")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    AGENTS_FIELD_NUMBER: _ClassVar[int]
    MAP_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    TARGET_AGENT_IDS_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    INCLUDE_SCALES_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    agents: _containers.RepeatedCompositeFieldContainer[_scene_pb2.Agent]
    map: _scene_pb2.Map
    map_id: str
    target_agent_ids: _containers.RepeatedScalarFieldContainer[str]
    timeout_ms: int
    include_scales: bool
    def __init__(self, request_id: _Optional[str] = ..., agents: _Optional[_Iterable[_Union[_scene_pb2.Agent, _Mapping]]] = ..., map: _Optional[_Union[_scene_pb2.Map, _Mapping]] = ..., map_id: _Optional[str] = ..., target_agent_ids: _Optional[_Iterable[str]] = ..., timeout_ms: _Optional[int] = ..., include_scales: _Optional[bool] = ...) -> None: ...

class Trajectory(_message.Message):
    __slots__ = ("probability", "x", "y", "heading", "scale_forward", "scale_left")
    PROBABILITY_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    HEADING_FIELD_NUMBER: _ClassVar[int]
    SCALE_FORWARD_FIELD_NUMBER: _ClassVar[int]
    SCALE_LEFT_FIELD_NUMBER: _ClassVar[int]
    probability: float
    x: _containers.RepeatedScalarFieldContainer[float]
    y: _containers.RepeatedScalarFieldContainer[float]
    heading: _containers.RepeatedScalarFieldContainer[float]
    scale_forward: _containers.RepeatedScalarFieldContainer[float]
    scale_left: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, probability: _Optional[float] = ..., x: _Optional[_Iterable[float]] = ..., y: _Optional[_Iterable[float]] = ..., heading: _Optional[_Iterable[float]] = ..., scale_forward: _Optional[_Iterable[float]] = ..., scale_left: _Optional[_Iterable[float]] = ...) -> None: ...

class AgentForecast(_message.Message):
    __slots__ = ("agent_id", "trajectories")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    trajectories: _containers.RepeatedCompositeFieldContainer[Trajectory]
    def __init__(self, agent_id: _Optional[str] = ..., trajectories: _Optional[_Iterable[_Union[Trajectory, _Mapping]]] = ...) -> None: ...

class Timings(_message.Message):
    __slots__ = ("total_seconds", "prepare_seconds", "queue_seconds", "model_seconds", "batch_scenes", "batch_agents", "map_cache_hit")
    TOTAL_SECONDS_FIELD_NUMBER: _ClassVar[int]
    PREPARE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    MODEL_SECONDS_FIELD_NUMBER: _ClassVar[int]
    BATCH_SCENES_FIELD_NUMBER: _ClassVar[int]
    BATCH_AGENTS_FIELD_NUMBER: _ClassVar[int]
    MAP_CACHE_HIT_FIELD_NUMBER: _ClassVar[int]
    total_seconds: float
    prepare_seconds: float
    queue_seconds: float
    model_seconds: float
    batch_scenes: int
    batch_agents: int
    map_cache_hit: bool
    def __init__(self, total_seconds: _Optional[float] = ..., prepare_seconds: _Optional[float] = ..., queue_seconds: _Optional[float] = ..., model_seconds: _Optional[float] = ..., batch_scenes: _Optional[int] = ..., batch_agents: _Optional[int] = ..., map_cache_hit: _Optional[bool] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message", "field")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    FIELD_FIELD_NUMBER: _ClassVar[int]
    code: StatusCode
    message: str
    field: str
    def __init__(self, code: _Optional[_Union[StatusCode, str]] = ..., message: _Optional[str] = ..., field: _Optional[str] = ...) -> None: ...

class SceneResponse(_message.Message):
    __slots__ = ("request_id", "model_id", "map_id", "agents", "timings", "error")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    AGENTS_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    model_id: str
    map_id: str
    agents: _containers.RepeatedCompositeFieldContainer[AgentForecast]
    timings: Timings
    error: Error
    def __init__(self, request_id: _Optional[str] = ..., model_id: _Optional[str] = ..., map_id: _Optional[str] = ..., agents: _Optional[_Iterable[_Union[AgentForecast, _Mapping]]] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class PutMapRequest(_message.Message):
    __slots__ = ("map",)
    MAP_FIELD_NUMBER: _ClassVar[int]
    map: _scene_pb2.Map
    def __init__(self, map: _Optional[_Union[_scene_pb2.Map, _Mapping]] = ...) -> None: ...

class PutMapResponse(_message.Message):
    __slots__ = ("map_id",)
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    def __init__(self, map_id: _Optional[str] = ...) -> None: ...

class GetModelInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("model_id", "name", "preset", "parameter_count", "num_modes", "horizon_steps", "caip_theta", "has_scales", "max_agents", "max_map_elements", "max_map_points", "caip_thresholds", "source_sha256")
    class CaipThresholdsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    PRESET_FIELD_NUMBER: _ClassVar[int]
    PARAMETER_COUNT_FIELD_NUMBER: _ClassVar[int]
    NUM_MODES_FIELD_NUMBER: _ClassVar[int]
    HORIZON_STEPS_FIELD_NUMBER: _ClassVar[int]
    CAIP_THETA_FIELD_NUMBER: _ClassVar[int]
    HAS_SCALES_FIELD_NUMBER: _ClassVar[int]
    MAX_AGENTS_FIELD_NUMBER: _ClassVar[int]
    MAX_MAP_ELEMENTS_FIELD_NUMBER: _ClassVar[int]
    MAX_MAP_POINTS_FIELD_NUMBER: _ClassVar[int]
    CAIP_THRESHOLDS_FIELD_NUMBER: _ClassVar[int]
    SOURCE_SHA256_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    name: str
    preset: str
    parameter_count: int
    num_modes: int
    horizon_steps: int
    caip_theta: float
    has_scales: bool
    max_agents: int
    max_map_elements: int
    max_map_points: int
    caip_thresholds: _containers.ScalarMap[str, float]
    source_sha256: str
    def __init__(self, model_id: _Optional[str] = ..., name: _Optional[str] = ..., preset: _Optional[str] = ..., parameter_count: _Optional[int] = ..., num_modes: _Optional[int] = ..., horizon_steps: _Optional[int] = ..., caip_theta: _Optional[float] = ..., has_scales: _Optional[bool] = ..., max_agents: _Optional[int] = ..., max_map_elements: _Optional[int] = ..., max_map_points: _Optional[int] = ..., caip_thresholds: _Optional[_Mapping[str, float]] = ..., source_sha256: _Optional[str] = ...) -> None: ...
