"""Internal request / response types of the pose service: ONE request type shared by both transports.

Transports (``rest.py``, ``grpc_server.py``) only copy wire values into :class:`EstimateRequest` - numbers
are left as given (lists of floats, possibly NaN) - and :mod:`crt6d.service.core` validates them, so both
transports report the same errors with the same field names. Field paths in errors use the REST names
(``camera.K``, ``detections[2].initial_pose.R``, ``options.iterations``).

Units: mm and px; R is 9 numbers row-major (model -> camera), t is mm; bbox [x, y, w, h] px;
durations in responses are milliseconds.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field

import numpy as np


# ----------------------------------------------------------------------------------------------- request
@dataclass
class ImageInput:
    """Encoded file bytes (PNG/JPEG/...), the same base64-encoded (decoded in the decode pool, after
    admission), or raw RGB8 pixels with their size."""

    encoded: bytes | None = None
    base64: str | bytes | None = None
    raw_rgb: bytes | None = None
    raw_width: int = 0
    raw_height: int = 0


@dataclass
class CameraInput:
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    K: list[float] | None = None  # 9 row-major; wins over fx..cy when given


@dataclass
class PoseInput:
    R: list[float] | None = None  # 9 row-major
    t: list[float] | None = None  # 3, mm


@dataclass
class DetectionInput:
    obj_id: int
    bbox: list[float]
    score: float | None = None
    initial_pose: PoseInput | None = None


@dataclass
class EstimateOptions:
    iterations: int | None = None
    trace: bool = False
    trace_keypoints: bool = False
    deadline_ms: float | None = None
    until: str | None = None  # when a crop stops refining: all (default) | converged | deadline
    min_update_deg: float | None = None  # with until=converged (default: the core's)
    min_update_mm: float | None = None
    min_confidence: float | None = None  # poses below it are listed as rejected instead
    track: bool = False  # gRPC streams: the frame takes part in its stream's tracking (service/tracking.py)
    track_min_confidence: float | None = None  # tracking: a track whose confidence falls below it ends


@dataclass
class EstimateRequest:
    image: ImageInput
    camera: CameraInput
    detections: list[DetectionInput]
    options: EstimateOptions = field(default_factory=EstimateOptions)
    request_id: str = ""
    frame_id: int = 0
    transport_deadline_s: float | None = None  # seconds left by the transport (gRPC deadline); None = none
    call_id: str = ""  # the transport's id of this call (error bodies, logs); not the client's request_id


# ---------------------------------------------------------------------------------------------- response
@dataclass
class TraceStep:
    iteration: int
    R: list[float]
    t: list[float]
    keypoints: list[list[float]] | None = None  # K x 2, full-image px
    confidence: float | None = None  # this pose's confidence; None when the model has no verification head


@dataclass
class PoseResult:
    obj_id: int
    bbox: list[float]
    R: list[float]
    t: list[float]
    score: float
    iterations_run: int
    trace: list[TraceStep] | None = None
    warnings: list[str] | None = None  # e.g. the initial R was projected onto a rotation; None = none
    #: estimated probability that the pose is within 0.1 d ADD(-S) of the truth; None without a head
    confidence: float | None = None
    stop_reason: str = "max_iterations"  # max_iterations | converged | deadline
    detection: int = 0  # index of the detection in the request
    track_id: int | None = None  # tracking frames: the pose's track (> 0); None = not tracked


@dataclass
class RejectedPose:
    """A pose left out of ``poses`` (``options.min_confidence``), with why."""

    detection: int
    obj_id: int
    bbox: list[float]
    confidence: float
    reason: str


@dataclass
class LostTrack:
    """A track that ended with this frame (tracking, ``service/tracking.py``), with why."""

    track_id: int
    obj_id: int
    reason: str  # low_confidence | left_image | implausible | superseded | duplicate | evicted


@dataclass
class Timing:
    decode_ms: float
    queue_ms: float
    compute_ms: float
    total_ms: float


@dataclass(frozen=True)
class ModelInfo:
    name: str
    preset: str
    input_size: int
    n_refiners: int
    checkpoint: str
    checkpoint_sha256: str
    device: str
    precision: str
    random_weights: bool
    confidence: bool = False  # poses carry a confidence (the checkpoint has a verification head)


@dataclass
class EstimateResult:
    poses: list[PoseResult]
    timing: Timing
    model: ModelInfo
    request_id: str = ""
    frame_id: int = 0
    rejected: list[RejectedPose] = field(default_factory=list)  # below options.min_confidence
    lost_tracks: list[LostTrack] | None = None  # tracking frames: the tracks that ended with this frame


@dataclass(frozen=True)
class ObjectInfo:
    obj_id: int
    name: str
    diameter: float
    bbox_min: list[float]
    bbox_size: list[float]
    n_keypoints: int
    n_symmetries: int


# ------------------------------------------------------------------------------------- batcher work items
@dataclass
class CropJob:
    """One crop waiting for the model. Built by the core, run by the engine in the batcher's thread."""

    crop: np.ndarray  # [s,s,3] uint8 RGB
    obj_idx: int  # index into the model's ObjectSet (not obj_id)
    box: np.ndarray  # [3] (cx, cy, side) full-image px
    K: np.ndarray  # [3,3] full-image intrinsics
    n_iter: int  # refinement iterations wanted
    init_R: np.ndarray | None = None  # [3,3] refine-only start pose
    init_t: np.ndarray | None = None  # [3] mm
    keypoints: bool = False  # return projected keypoints
    deadline: float | None = None  # time.monotonic() after which the crop is dropped
    bbox: np.ndarray | None = None  # [4] the detection box (x, y, w, h), for the confidence
    until: str = "all"  # anytime refinement (crt6d.model.inference): all | converged | deadline
    min_update_deg: float = 0.0
    min_update_mm: float = 0.0
    refine_deadline: float | None = None  # time.monotonic() by which a ``deadline`` crop's refinement ends
    enqueued_at: float = 0.0
    future: asyncio.Future | None = None
    loop: asyncio.AbstractEventLoop | None = None
    cancelled: bool = False  # set on the loop when the future is done (the request gave up, or it finished)
    held: bool = False  # holds a queue slot (not yet taken by the model, nobody gave up on it)
    in_queue: bool = False  # in the batcher's deque (not yet assembled into a batch)


@dataclass
class CropResult:
    R: np.ndarray  # [T,3,3] float64, T = n_iter + 1 (index 0 = coarse or given pose)
    t: np.ndarray  # [T,3] mm
    kp2d: np.ndarray | None  # [T,K,2] full-image px, only when asked
    queue_s: float
    compute_s: float  # wall time of the batch this crop ran in (until it left it)
    batch_size: int
    confidence: np.ndarray | None = None  # [T], with a verification head
    iterations_run: int | None = None  # None: T - 1
    stop_reason: str = "max_iterations"
