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


@dataclass
class PoseResult:
    obj_id: int
    bbox: list[float]
    R: list[float]
    t: list[float]
    score: float
    iterations_run: int
    trace: list[TraceStep] | None = None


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


@dataclass
class EstimateResult:
    poses: list[PoseResult]
    timing: Timing
    model: ModelInfo
    request_id: str = ""
    frame_id: int = 0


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
    compute_s: float  # wall time of the whole batch this crop ran in
    batch_size: int
