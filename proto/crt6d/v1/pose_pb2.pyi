from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Camera(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy", "k")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    k: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., k: _Optional[_Iterable[float]] = ...) -> None: ...

class RawImage(_message.Message):
    __slots__ = ("width", "height", "rgb")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    RGB_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    rgb: bytes
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., rgb: _Optional[bytes] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("r", "t")
    R_FIELD_NUMBER: _ClassVar[int]
    T_FIELD_NUMBER: _ClassVar[int]
    r: _containers.RepeatedScalarFieldContainer[float]
    t: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, r: _Optional[_Iterable[float]] = ..., t: _Optional[_Iterable[float]] = ...) -> None: ...

class Detection(_message.Message):
    __slots__ = ("obj_id", "bbox", "score", "initial_pose")
    OBJ_ID_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    INITIAL_POSE_FIELD_NUMBER: _ClassVar[int]
    obj_id: int
    bbox: _containers.RepeatedScalarFieldContainer[float]
    score: float
    initial_pose: Pose
    def __init__(self, obj_id: _Optional[int] = ..., bbox: _Optional[_Iterable[float]] = ..., score: _Optional[float] = ..., initial_pose: _Optional[_Union[Pose, _Mapping]] = ...) -> None: ...

class Options(_message.Message):
    __slots__ = ("iterations", "trace", "trace_keypoints", "deadline_ms", "until", "min_update_deg", "min_update_mm", "min_confidence", "track", "track_min_confidence")
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    TRACE_FIELD_NUMBER: _ClassVar[int]
    TRACE_KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_MS_FIELD_NUMBER: _ClassVar[int]
    UNTIL_FIELD_NUMBER: _ClassVar[int]
    MIN_UPDATE_DEG_FIELD_NUMBER: _ClassVar[int]
    MIN_UPDATE_MM_FIELD_NUMBER: _ClassVar[int]
    MIN_CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    TRACK_FIELD_NUMBER: _ClassVar[int]
    TRACK_MIN_CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    iterations: int
    trace: bool
    trace_keypoints: bool
    deadline_ms: int
    until: str
    min_update_deg: float
    min_update_mm: float
    min_confidence: float
    track: bool
    track_min_confidence: float
    def __init__(self, iterations: _Optional[int] = ..., trace: _Optional[bool] = ..., trace_keypoints: _Optional[bool] = ..., deadline_ms: _Optional[int] = ..., until: _Optional[str] = ..., min_update_deg: _Optional[float] = ..., min_update_mm: _Optional[float] = ..., min_confidence: _Optional[float] = ..., track: _Optional[bool] = ..., track_min_confidence: _Optional[float] = ...) -> None: ...

class EstimateRequest(_message.Message):
    __slots__ = ("encoded", "raw", "camera", "detections", "options", "request_id", "frame_id")
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    encoded: bytes
    raw: RawImage
    camera: Camera
    detections: _containers.RepeatedCompositeFieldContainer[Detection]
    options: Options
    request_id: str
    frame_id: int
    def __init__(self, encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ..., camera: _Optional[_Union[Camera, _Mapping]] = ..., detections: _Optional[_Iterable[_Union[Detection, _Mapping]]] = ..., options: _Optional[_Union[Options, _Mapping]] = ..., request_id: _Optional[str] = ..., frame_id: _Optional[int] = ...) -> None: ...

class TraceStep(_message.Message):
    __slots__ = ("iteration", "r", "t", "keypoints", "confidence")
    ITERATION_FIELD_NUMBER: _ClassVar[int]
    R_FIELD_NUMBER: _ClassVar[int]
    T_FIELD_NUMBER: _ClassVar[int]
    KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    iteration: int
    r: _containers.RepeatedScalarFieldContainer[float]
    t: _containers.RepeatedScalarFieldContainer[float]
    keypoints: _containers.RepeatedScalarFieldContainer[float]
    confidence: float
    def __init__(self, iteration: _Optional[int] = ..., r: _Optional[_Iterable[float]] = ..., t: _Optional[_Iterable[float]] = ..., keypoints: _Optional[_Iterable[float]] = ..., confidence: _Optional[float] = ...) -> None: ...

class PoseResult(_message.Message):
    __slots__ = ("obj_id", "bbox", "r", "t", "score", "iterations_run", "trace", "warnings", "confidence", "stop_reason", "detection", "track_id")
    OBJ_ID_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    R_FIELD_NUMBER: _ClassVar[int]
    T_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_RUN_FIELD_NUMBER: _ClassVar[int]
    TRACE_FIELD_NUMBER: _ClassVar[int]
    WARNINGS_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    STOP_REASON_FIELD_NUMBER: _ClassVar[int]
    DETECTION_FIELD_NUMBER: _ClassVar[int]
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    obj_id: int
    bbox: _containers.RepeatedScalarFieldContainer[float]
    r: _containers.RepeatedScalarFieldContainer[float]
    t: _containers.RepeatedScalarFieldContainer[float]
    score: float
    iterations_run: int
    trace: _containers.RepeatedCompositeFieldContainer[TraceStep]
    warnings: _containers.RepeatedScalarFieldContainer[str]
    confidence: float
    stop_reason: str
    detection: int
    track_id: int
    def __init__(self, obj_id: _Optional[int] = ..., bbox: _Optional[_Iterable[float]] = ..., r: _Optional[_Iterable[float]] = ..., t: _Optional[_Iterable[float]] = ..., score: _Optional[float] = ..., iterations_run: _Optional[int] = ..., trace: _Optional[_Iterable[_Union[TraceStep, _Mapping]]] = ..., warnings: _Optional[_Iterable[str]] = ..., confidence: _Optional[float] = ..., stop_reason: _Optional[str] = ..., detection: _Optional[int] = ..., track_id: _Optional[int] = ...) -> None: ...

class LostTrack(_message.Message):
    __slots__ = ("track_id", "obj_id", "reason")
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    OBJ_ID_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    track_id: int
    obj_id: int
    reason: str
    def __init__(self, track_id: _Optional[int] = ..., obj_id: _Optional[int] = ..., reason: _Optional[str] = ...) -> None: ...

class RejectedPose(_message.Message):
    __slots__ = ("detection", "obj_id", "bbox", "confidence", "reason")
    DETECTION_FIELD_NUMBER: _ClassVar[int]
    OBJ_ID_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    detection: int
    obj_id: int
    bbox: _containers.RepeatedScalarFieldContainer[float]
    confidence: float
    reason: str
    def __init__(self, detection: _Optional[int] = ..., obj_id: _Optional[int] = ..., bbox: _Optional[_Iterable[float]] = ..., confidence: _Optional[float] = ..., reason: _Optional[str] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("decode_ms", "queue_ms", "compute_ms", "total_ms")
    DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    decode_ms: float
    queue_ms: float
    compute_ms: float
    total_ms: float
    def __init__(self, decode_ms: _Optional[float] = ..., queue_ms: _Optional[float] = ..., compute_ms: _Optional[float] = ..., total_ms: _Optional[float] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "preset", "input_size", "n_refiners", "checkpoint", "checkpoint_sha256", "device", "precision", "random_weights", "confidence")
    NAME_FIELD_NUMBER: _ClassVar[int]
    PRESET_FIELD_NUMBER: _ClassVar[int]
    INPUT_SIZE_FIELD_NUMBER: _ClassVar[int]
    N_REFINERS_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_SHA256_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    RANDOM_WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    name: str
    preset: str
    input_size: int
    n_refiners: int
    checkpoint: str
    checkpoint_sha256: str
    device: str
    precision: str
    random_weights: bool
    confidence: bool
    def __init__(self, name: _Optional[str] = ..., preset: _Optional[str] = ..., input_size: _Optional[int] = ..., n_refiners: _Optional[int] = ..., checkpoint: _Optional[str] = ..., checkpoint_sha256: _Optional[str] = ..., device: _Optional[str] = ..., precision: _Optional[str] = ..., random_weights: _Optional[bool] = ..., confidence: _Optional[bool] = ...) -> None: ...

class EstimateResponse(_message.Message):
    __slots__ = ("poses", "timing", "model", "request_id", "frame_id", "rejected", "lost_tracks")
    POSES_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    LOST_TRACKS_FIELD_NUMBER: _ClassVar[int]
    poses: _containers.RepeatedCompositeFieldContainer[PoseResult]
    timing: Timing
    model: ModelInfo
    request_id: str
    frame_id: int
    rejected: _containers.RepeatedCompositeFieldContainer[RejectedPose]
    lost_tracks: _containers.RepeatedCompositeFieldContainer[LostTrack]
    def __init__(self, poses: _Optional[_Iterable[_Union[PoseResult, _Mapping]]] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., model: _Optional[_Union[ModelInfo, _Mapping]] = ..., request_id: _Optional[str] = ..., frame_id: _Optional[int] = ..., rejected: _Optional[_Iterable[_Union[RejectedPose, _Mapping]]] = ..., lost_tracks: _Optional[_Iterable[_Union[LostTrack, _Mapping]]] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "http_status", "message", "field", "reason", "retry_after_s")
    CODE_FIELD_NUMBER: _ClassVar[int]
    HTTP_STATUS_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    FIELD_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    RETRY_AFTER_S_FIELD_NUMBER: _ClassVar[int]
    code: str
    http_status: int
    message: str
    field: str
    reason: str
    retry_after_s: float
    def __init__(self, code: _Optional[str] = ..., http_status: _Optional[int] = ..., message: _Optional[str] = ..., field: _Optional[str] = ..., reason: _Optional[str] = ..., retry_after_s: _Optional[float] = ...) -> None: ...

class StreamEstimateResponse(_message.Message):
    __slots__ = ("frame_id", "request_id", "response", "error", "dropped_frame_ids")
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    RESPONSE_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FRAME_IDS_FIELD_NUMBER: _ClassVar[int]
    frame_id: int
    request_id: str
    response: EstimateResponse
    error: Error
    dropped_frame_ids: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, frame_id: _Optional[int] = ..., request_id: _Optional[str] = ..., response: _Optional[_Union[EstimateResponse, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ..., dropped_frame_ids: _Optional[_Iterable[int]] = ...) -> None: ...

class ListObjectsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ObjectInfo(_message.Message):
    __slots__ = ("obj_id", "name", "diameter", "bbox_min", "bbox_size", "n_keypoints", "n_symmetries")
    OBJ_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    DIAMETER_FIELD_NUMBER: _ClassVar[int]
    BBOX_MIN_FIELD_NUMBER: _ClassVar[int]
    BBOX_SIZE_FIELD_NUMBER: _ClassVar[int]
    N_KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    N_SYMMETRIES_FIELD_NUMBER: _ClassVar[int]
    obj_id: int
    name: str
    diameter: float
    bbox_min: _containers.RepeatedScalarFieldContainer[float]
    bbox_size: _containers.RepeatedScalarFieldContainer[float]
    n_keypoints: int
    n_symmetries: int
    def __init__(self, obj_id: _Optional[int] = ..., name: _Optional[str] = ..., diameter: _Optional[float] = ..., bbox_min: _Optional[_Iterable[float]] = ..., bbox_size: _Optional[_Iterable[float]] = ..., n_keypoints: _Optional[int] = ..., n_symmetries: _Optional[int] = ...) -> None: ...

class ListObjectsResponse(_message.Message):
    __slots__ = ("objects", "model")
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    objects: _containers.RepeatedCompositeFieldContainer[ObjectInfo]
    model: ModelInfo
    def __init__(self, objects: _Optional[_Iterable[_Union[ObjectInfo, _Mapping]]] = ..., model: _Optional[_Union[ModelInfo, _Mapping]] = ...) -> None: ...
