from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class AgentType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    AGENT_TYPE_UNSPECIFIED: _ClassVar[AgentType]
    AGENT_TYPE_VEHICLE: _ClassVar[AgentType]
    AGENT_TYPE_PEDESTRIAN: _ClassVar[AgentType]
    AGENT_TYPE_MOTORCYCLIST: _ClassVar[AgentType]
    AGENT_TYPE_CYCLIST: _ClassVar[AgentType]
    AGENT_TYPE_BUS: _ClassVar[AgentType]
    AGENT_TYPE_STATIC: _ClassVar[AgentType]
    AGENT_TYPE_BACKGROUND: _ClassVar[AgentType]
    AGENT_TYPE_CONSTRUCTION: _ClassVar[AgentType]
    AGENT_TYPE_RIDERLESS_BICYCLE: _ClassVar[AgentType]
    AGENT_TYPE_UNKNOWN: _ClassVar[AgentType]

class AgentCategory(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    AGENT_CATEGORY_UNSPECIFIED: _ClassVar[AgentCategory]
    AGENT_CATEGORY_FRAGMENT: _ClassVar[AgentCategory]
    AGENT_CATEGORY_UNSCORED: _ClassVar[AgentCategory]
    AGENT_CATEGORY_SCORED: _ClassVar[AgentCategory]
    AGENT_CATEGORY_FOCAL: _ClassVar[AgentCategory]

class LaneType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    LANE_TYPE_UNSPECIFIED: _ClassVar[LaneType]
    LANE_TYPE_VEHICLE: _ClassVar[LaneType]
    LANE_TYPE_BIKE: _ClassVar[LaneType]
    LANE_TYPE_BUS: _ClassVar[LaneType]

class MarkType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MARK_TYPE_UNSPECIFIED: _ClassVar[MarkType]
    MARK_TYPE_DASH_SOLID_YELLOW: _ClassVar[MarkType]
    MARK_TYPE_DASH_SOLID_WHITE: _ClassVar[MarkType]
    MARK_TYPE_DASHED_WHITE: _ClassVar[MarkType]
    MARK_TYPE_DASHED_YELLOW: _ClassVar[MarkType]
    MARK_TYPE_DOUBLE_SOLID_YELLOW: _ClassVar[MarkType]
    MARK_TYPE_DOUBLE_SOLID_WHITE: _ClassVar[MarkType]
    MARK_TYPE_DOUBLE_DASH_YELLOW: _ClassVar[MarkType]
    MARK_TYPE_DOUBLE_DASH_WHITE: _ClassVar[MarkType]
    MARK_TYPE_SOLID_YELLOW: _ClassVar[MarkType]
    MARK_TYPE_SOLID_WHITE: _ClassVar[MarkType]
    MARK_TYPE_SOLID_DASH_WHITE: _ClassVar[MarkType]
    MARK_TYPE_SOLID_DASH_YELLOW: _ClassVar[MarkType]
    MARK_TYPE_SOLID_BLUE: _ClassVar[MarkType]
    MARK_TYPE_NONE: _ClassVar[MarkType]
    MARK_TYPE_UNKNOWN: _ClassVar[MarkType]

class RelationKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    RELATION_KIND_UNSPECIFIED: _ClassVar[RelationKind]
    RELATION_KIND_PREDECESSOR: _ClassVar[RelationKind]
    RELATION_KIND_SUCCESSOR: _ClassVar[RelationKind]
    RELATION_KIND_LEFT_NEIGHBOUR: _ClassVar[RelationKind]
    RELATION_KIND_RIGHT_NEIGHBOUR: _ClassVar[RelationKind]
    RELATION_KIND_LEFT_BOUNDARY_OF: _ClassVar[RelationKind]
    RELATION_KIND_RIGHT_BOUNDARY_OF: _ClassVar[RelationKind]
AGENT_TYPE_UNSPECIFIED: AgentType
AGENT_TYPE_VEHICLE: AgentType
AGENT_TYPE_PEDESTRIAN: AgentType
AGENT_TYPE_MOTORCYCLIST: AgentType
AGENT_TYPE_CYCLIST: AgentType
AGENT_TYPE_BUS: AgentType
AGENT_TYPE_STATIC: AgentType
AGENT_TYPE_BACKGROUND: AgentType
AGENT_TYPE_CONSTRUCTION: AgentType
AGENT_TYPE_RIDERLESS_BICYCLE: AgentType
AGENT_TYPE_UNKNOWN: AgentType
AGENT_CATEGORY_UNSPECIFIED: AgentCategory
AGENT_CATEGORY_FRAGMENT: AgentCategory
AGENT_CATEGORY_UNSCORED: AgentCategory
AGENT_CATEGORY_SCORED: AgentCategory
AGENT_CATEGORY_FOCAL: AgentCategory
LANE_TYPE_UNSPECIFIED: LaneType
LANE_TYPE_VEHICLE: LaneType
LANE_TYPE_BIKE: LaneType
LANE_TYPE_BUS: LaneType
MARK_TYPE_UNSPECIFIED: MarkType
MARK_TYPE_DASH_SOLID_YELLOW: MarkType
MARK_TYPE_DASH_SOLID_WHITE: MarkType
MARK_TYPE_DASHED_WHITE: MarkType
MARK_TYPE_DASHED_YELLOW: MarkType
MARK_TYPE_DOUBLE_SOLID_YELLOW: MarkType
MARK_TYPE_DOUBLE_SOLID_WHITE: MarkType
MARK_TYPE_DOUBLE_DASH_YELLOW: MarkType
MARK_TYPE_DOUBLE_DASH_WHITE: MarkType
MARK_TYPE_SOLID_YELLOW: MarkType
MARK_TYPE_SOLID_WHITE: MarkType
MARK_TYPE_SOLID_DASH_WHITE: MarkType
MARK_TYPE_SOLID_DASH_YELLOW: MarkType
MARK_TYPE_SOLID_BLUE: MarkType
MARK_TYPE_NONE: MarkType
MARK_TYPE_UNKNOWN: MarkType
RELATION_KIND_UNSPECIFIED: RelationKind
RELATION_KIND_PREDECESSOR: RelationKind
RELATION_KIND_SUCCESSOR: RelationKind
RELATION_KIND_LEFT_NEIGHBOUR: RelationKind
RELATION_KIND_RIGHT_NEIGHBOUR: RelationKind
RELATION_KIND_LEFT_BOUNDARY_OF: RelationKind
RELATION_KIND_RIGHT_BOUNDARY_OF: RelationKind

class AgentState(_message.Message):
    __slots__ = ("x", "y", "heading", "vx", "vy", "missing")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    HEADING_FIELD_NUMBER: _ClassVar[int]
    VX_FIELD_NUMBER: _ClassVar[int]
    VY_FIELD_NUMBER: _ClassVar[int]
    MISSING_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    heading: float
    vx: float
    vy: float
    missing: bool
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., heading: _Optional[float] = ..., vx: _Optional[float] = ..., vy: _Optional[float] = ..., missing: _Optional[bool] = ...) -> None: ...

class Agent(_message.Message):
    __slots__ = ("id", "type", "category", "history")
    ID_FIELD_NUMBER: _ClassVar[int]
    TYPE_FIELD_NUMBER: _ClassVar[int]
    CATEGORY_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    id: str
    type: AgentType
    category: AgentCategory
    history: _containers.RepeatedCompositeFieldContainer[AgentState]
    def __init__(self, id: _Optional[str] = ..., type: _Optional[_Union[AgentType, str]] = ..., category: _Optional[_Union[AgentCategory, str]] = ..., history: _Optional[_Iterable[_Union[AgentState, _Mapping]]] = ...) -> None: ...

class Point(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class LaneCenterline(_message.Message):
    __slots__ = ("lane_type", "is_intersection")
    LANE_TYPE_FIELD_NUMBER: _ClassVar[int]
    IS_INTERSECTION_FIELD_NUMBER: _ClassVar[int]
    lane_type: LaneType
    is_intersection: bool
    def __init__(self, lane_type: _Optional[_Union[LaneType, str]] = ..., is_intersection: _Optional[bool] = ...) -> None: ...

class LaneBoundary(_message.Message):
    __slots__ = ("mark_type",)
    MARK_TYPE_FIELD_NUMBER: _ClassVar[int]
    mark_type: MarkType
    def __init__(self, mark_type: _Optional[_Union[MarkType, str]] = ...) -> None: ...

class RoadEdge(_message.Message):
    __slots__ = ("area_id",)
    AREA_ID_FIELD_NUMBER: _ClassVar[int]
    area_id: int
    def __init__(self, area_id: _Optional[int] = ...) -> None: ...

class Crosswalk(_message.Message):
    __slots__ = ("edge2",)
    EDGE2_FIELD_NUMBER: _ClassVar[int]
    edge2: _containers.RepeatedCompositeFieldContainer[Point]
    def __init__(self, edge2: _Optional[_Iterable[_Union[Point, _Mapping]]] = ...) -> None: ...

class MapElement(_message.Message):
    __slots__ = ("id", "points", "lane_centerline", "lane_boundary", "road_edge", "crosswalk")
    ID_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    LANE_CENTERLINE_FIELD_NUMBER: _ClassVar[int]
    LANE_BOUNDARY_FIELD_NUMBER: _ClassVar[int]
    ROAD_EDGE_FIELD_NUMBER: _ClassVar[int]
    CROSSWALK_FIELD_NUMBER: _ClassVar[int]
    id: int
    points: _containers.RepeatedCompositeFieldContainer[Point]
    lane_centerline: LaneCenterline
    lane_boundary: LaneBoundary
    road_edge: RoadEdge
    crosswalk: Crosswalk
    def __init__(self, id: _Optional[int] = ..., points: _Optional[_Iterable[_Union[Point, _Mapping]]] = ..., lane_centerline: _Optional[_Union[LaneCenterline, _Mapping]] = ..., lane_boundary: _Optional[_Union[LaneBoundary, _Mapping]] = ..., road_edge: _Optional[_Union[RoadEdge, _Mapping]] = ..., crosswalk: _Optional[_Union[Crosswalk, _Mapping]] = ...) -> None: ...

class Relation(_message.Message):
    __slots__ = ("from_id", "to_id", "kind")
    FROM_ID_FIELD_NUMBER: _ClassVar[int]
    TO_ID_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    from_id: int
    to_id: int
    kind: RelationKind
    def __init__(self, from_id: _Optional[int] = ..., to_id: _Optional[int] = ..., kind: _Optional[_Union[RelationKind, str]] = ...) -> None: ...

class Map(_message.Message):
    __slots__ = ("elements", "relations")
    ELEMENTS_FIELD_NUMBER: _ClassVar[int]
    RELATIONS_FIELD_NUMBER: _ClassVar[int]
    elements: _containers.RepeatedCompositeFieldContainer[MapElement]
    relations: _containers.RepeatedCompositeFieldContainer[Relation]
    def __init__(self, elements: _Optional[_Iterable[_Union[MapElement, _Mapping]]] = ..., relations: _Optional[_Iterable[_Union[Relation, _Mapping]]] = ...) -> None: ...
