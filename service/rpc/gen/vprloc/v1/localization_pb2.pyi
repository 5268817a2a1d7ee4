from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SessionOptions(_message.Message):
    __slots__ = ("techniques", "latency_budget_ms", "method")
    TECHNIQUES_FIELD_NUMBER: _ClassVar[int]
    LATENCY_BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    techniques: _containers.RepeatedScalarFieldContainer[str]
    latency_budget_ms: float
    method: str
    def __init__(self, techniques: _Optional[_Iterable[str]] = ..., latency_budget_ms: _Optional[float] = ..., method: _Optional[str] = ...) -> None: ...

class OpenSession(_message.Message):
    __slots__ = ("robot_id", "map_id", "map_version", "options", "reset")
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    RESET_FIELD_NUMBER: _ClassVar[int]
    robot_id: str
    map_id: str
    map_version: int
    options: SessionOptions
    reset: bool
    def __init__(self, robot_id: _Optional[str] = ..., map_id: _Optional[str] = ..., map_version: _Optional[int] = ..., options: _Optional[_Union[SessionOptions, _Mapping]] = ..., reset: _Optional[bool] = ...) -> None: ...

class RawImage(_message.Message):
    __slots__ = ("width", "height", "data")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    data: bytes
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., data: _Optional[bytes] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("seq", "timestamp", "encoded", "raw")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    seq: int
    timestamp: float
    encoded: bytes
    raw: RawImage
    def __init__(self, seq: _Optional[int] = ..., timestamp: _Optional[float] = ..., encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ...) -> None: ...

class LocalizeRequest(_message.Message):
    __slots__ = ("open", "frame")
    OPEN_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    open: OpenSession
    frame: Frame
    def __init__(self, open: _Optional[_Union[OpenSession, _Mapping]] = ..., frame: _Optional[_Union[Frame, _Mapping]] = ...) -> None: ...

class SessionInfo(_message.Message):
    __slots__ = ("session_id", "robot_id", "map_id", "map_version", "n_places", "techniques", "active", "resumed", "frames", "dropped_frames", "method", "latency_budget_ms", "last_seen")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    N_PLACES_FIELD_NUMBER: _ClassVar[int]
    TECHNIQUES_FIELD_NUMBER: _ClassVar[int]
    ACTIVE_FIELD_NUMBER: _ClassVar[int]
    RESUMED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FRAMES_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    LATENCY_BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    LAST_SEEN_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    robot_id: str
    map_id: str
    map_version: int
    n_places: int
    techniques: _containers.RepeatedScalarFieldContainer[str]
    active: _containers.RepeatedScalarFieldContainer[str]
    resumed: bool
    frames: int
    dropped_frames: int
    method: str
    latency_budget_ms: float
    last_seen: float
    def __init__(self, session_id: _Optional[str] = ..., robot_id: _Optional[str] = ..., map_id: _Optional[str] = ..., map_version: _Optional[int] = ..., n_places: _Optional[int] = ..., techniques: _Optional[_Iterable[str]] = ..., active: _Optional[_Iterable[str]] = ..., resumed: _Optional[bool] = ..., frames: _Optional[int] = ..., dropped_frames: _Optional[int] = ..., method: _Optional[str] = ..., latency_budget_ms: _Optional[float] = ..., last_seen: _Optional[float] = ...) -> None: ...

class Point(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Quaternion(_message.Message):
    __slots__ = ("x", "y", "z", "w")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    w: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ..., w: _Optional[float] = ...) -> None: ...

class GeoPoint(_message.Message):
    __slots__ = ("latitude", "longitude", "altitude")
    LATITUDE_FIELD_NUMBER: _ClassVar[int]
    LONGITUDE_FIELD_NUMBER: _ClassVar[int]
    ALTITUDE_FIELD_NUMBER: _ClassVar[int]
    latitude: float
    longitude: float
    altitude: float
    def __init__(self, latitude: _Optional[float] = ..., longitude: _Optional[float] = ..., altitude: _Optional[float] = ...) -> None: ...

class PlacePose(_message.Message):
    __slots__ = ("frame_id", "point", "geo", "orientation")
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    POINT_FIELD_NUMBER: _ClassVar[int]
    GEO_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_FIELD_NUMBER: _ClassVar[int]
    frame_id: str
    point: Point
    geo: GeoPoint
    orientation: Quaternion
    def __init__(self, frame_id: _Optional[str] = ..., point: _Optional[_Union[Point, _Mapping]] = ..., geo: _Optional[_Union[GeoPoint, _Mapping]] = ..., orientation: _Optional[_Union[Quaternion, _Mapping]] = ...) -> None: ...

class Match(_message.Message):
    __slots__ = ("seq", "place_index", "place_name", "confidence", "technique", "active", "reselected", "reliable", "latency_ms", "failed", "dropped_before", "pose")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    PLACE_INDEX_FIELD_NUMBER: _ClassVar[int]
    PLACE_NAME_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    TECHNIQUE_FIELD_NUMBER: _ClassVar[int]
    ACTIVE_FIELD_NUMBER: _ClassVar[int]
    RESELECTED_FIELD_NUMBER: _ClassVar[int]
    RELIABLE_FIELD_NUMBER: _ClassVar[int]
    LATENCY_MS_FIELD_NUMBER: _ClassVar[int]
    FAILED_FIELD_NUMBER: _ClassVar[int]
    DROPPED_BEFORE_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    seq: int
    place_index: int
    place_name: str
    confidence: float
    technique: str
    active: _containers.RepeatedScalarFieldContainer[str]
    reselected: bool
    reliable: bool
    latency_ms: float
    failed: _containers.RepeatedScalarFieldContainer[str]
    dropped_before: int
    pose: PlacePose
    def __init__(self, seq: _Optional[int] = ..., place_index: _Optional[int] = ..., place_name: _Optional[str] = ..., confidence: _Optional[float] = ..., technique: _Optional[str] = ..., active: _Optional[_Iterable[str]] = ..., reselected: _Optional[bool] = ..., reliable: _Optional[bool] = ..., latency_ms: _Optional[float] = ..., failed: _Optional[_Iterable[str]] = ..., dropped_before: _Optional[int] = ..., pose: _Optional[_Union[PlacePose, _Mapping]] = ...) -> None: ...

class FrameError(_message.Message):
    __slots__ = ("seq", "code", "message", "dropped_before")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    DROPPED_BEFORE_FIELD_NUMBER: _ClassVar[int]
    seq: int
    code: str
    message: str
    dropped_before: int
    def __init__(self, seq: _Optional[int] = ..., code: _Optional[str] = ..., message: _Optional[str] = ..., dropped_before: _Optional[int] = ...) -> None: ...

class LocalizeResponse(_message.Message):
    __slots__ = ("session", "match", "error")
    SESSION_FIELD_NUMBER: _ClassVar[int]
    MATCH_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    session: SessionInfo
    match: Match
    error: FrameError
    def __init__(self, session: _Optional[_Union[SessionInfo, _Mapping]] = ..., match: _Optional[_Union[Match, _Mapping]] = ..., error: _Optional[_Union[FrameError, _Mapping]] = ...) -> None: ...

class LocalizeOnceRequest(_message.Message):
    __slots__ = ("open", "frame")
    OPEN_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    open: OpenSession
    frame: Frame
    def __init__(self, open: _Optional[_Union[OpenSession, _Mapping]] = ..., frame: _Optional[_Union[Frame, _Mapping]] = ...) -> None: ...

class SessionRef(_message.Message):
    __slots__ = ("robot_id", "map_id")
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    robot_id: str
    map_id: str
    def __init__(self, robot_id: _Optional[str] = ..., map_id: _Optional[str] = ...) -> None: ...
