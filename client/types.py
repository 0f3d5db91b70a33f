"""Typed request and response objects shared by the REST and gRPC clients.

Frozen dataclasses; numpy arrays inside them are copied and made read-only. Conventions (docs/architecture.md#conventions,
proto/crt6d/v1/pose.proto): millimetres and pixels; OpenCV camera (x right, y down, z forward), pixel
centres at integer coordinates; ``R`` is the (3, 3) model-to-camera rotation, ``t`` the (3,) translation
in mm; ``bbox`` is ``(x, y, w, h)`` in full-image pixels; durations are milliseconds.

Images: ``EstimateRequest.image`` is either encoded file bytes (PNG/JPEG, sent as is) or an
``H x W x 3`` uint8 **RGB** array (gRPC sends it raw, REST encodes it as PNG). Use
:func:`image_from_bgr` for arrays read with OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from crt6d.model.draw import box_corners  # noqa: F401  (the project's one corner order)

STREAM_MODES = ("in_order", "latest")  # StreamEstimate modes (the server's --stream-mode, per-call metadata)

__all__ = [
    "Camera",
    "RigidPose",
    "Detection",
    "Options",
    "EstimateRequest",
    "TraceStep",
    "PoseResult",
    "Timing",
    "ModelInfo",
    "EstimateResponse",
    "LostTrack",
    "ObjectInfo",
    "ObjectList",
    "image_from_bgr",
    "load_image",
]


def _frozen_array(value: Any, shape: tuple[int, ...], name: str, dtype=np.float64) -> np.ndarray:
    arr = np.array(value, dtype=dtype)
    if arr.size == int(np.prod(shape)) and arr.shape != shape:
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)

@dataclass(frozen=True, eq=False)
class Camera:
    """Pinhole intrinsics as a (3, 3) matrix ``K`` (skew allowed, last row 0 0 1)."""

    K: np.ndarray

    def __post_init__(self) -> None:
        K = _frozen_array(self.K, (3, 3), "Camera.K")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError("Camera: fx and fy must be > 0")
        _set(self, "K", K)

    @classmethod
    def from_intrinsics(cls, fx: float, fy: float, cx: float, cy: float) -> "Camera":
        return cls(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Camera":
        """From ``{"fx","fy","cx","cy"}``, ``{"K": [9] or [[3],[3],[3]]}``, BOP ``{"cam_K": [9]}``."""
        for key in ("K", "k", "cam_K"):
            if key in d and d[key] is not None and len(np.ravel(d[key])) == 9:
                return cls(np.asarray(d[key], dtype=np.float64).reshape(3, 3))
        try:
            return cls.from_intrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]))
        except KeyError as e:
            raise ValueError(f"camera needs fx, fy, cx, cy or K[9]; missing {e}") from None

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

@dataclass(frozen=True, eq=False)
class RigidPose:
    """A model-to-camera pose: ``R`` (3, 3), ``t`` (3,) mm."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        _set(self, "R", _frozen_array(self.R, (3, 3), "R"))
        _set(self, "t", _frozen_array(self.t, (3,), "t"))

def _bbox(value: Sequence[float], name: str = "bbox") -> tuple[float, float, float, float]:
    b = tuple(float(v) for v in value)
    if len(b) != 4:
        raise ValueError(f"{name} must be [x, y, w, h], got {len(b)} numbers")
    if not (b[2] > 0 and b[3] > 0):
        raise ValueError(f"{name}: w and h must be > 0, got {b}")
    return b  # type: ignore[return-value]

@dataclass(frozen=True, eq=False)
class Detection:
    """One object to estimate: BOP ``obj_id``, ``bbox`` (x, y, w, h) px, optional detector score and
    initial pose (refine-only: iteration 0 is this pose)."""

    obj_id: int
    bbox: tuple[float, float, float, float]
    score: float | None = None
    initial_pose: RigidPose | None = None

    def __post_init__(self) -> None:
        _set(self, "obj_id", int(self.obj_id))
        _set(self, "bbox", _bbox(self.bbox))
        if self.score is not None:
            _set(self, "score", float(self.score))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Detection":
        init = d.get("initial_pose")
        return cls(
            obj_id=int(d["obj_id"]),
            bbox=d.get("bbox", d.get("bbox_obj", d.get("bbox_visib"))),
            score=d.get("score"),
            initial_pose=RigidPose(init["R"], init["t"]) if init else None,
        )

@dataclass(frozen=True)
class Options:
    """Per-request options. ``iterations``: refinement iterations (0..n_refiners, None = all);
    ``trace``: return every iteration's pose; ``trace_keypoints``: with trace, also the projected
    keypoints; ``deadline_ms``: server-side deadline (None: the client fills in its remaining budget);
    ``until``: when a crop stops refining (``all``, ``converged``: its last update moved it less than
    ``min_update_deg`` and ``min_update_mm``, ``deadline``: as many iterations as fit the deadline; None =
    the server's default, all); ``min_confidence``: poses below it come back in ``rejected``;
    ``track``: gRPC streams only, the frame takes part in the stream's tracking (``GrpcClient.stream(...,
    track=True)`` sets it on every frame; docs/tracking.md); ``track_min_confidence``: a track whose
    confidence falls below it ends (None: the server's default)."""

    iterations: int | None = None
    trace: bool = False
    trace_keypoints: bool = False
    deadline_ms: int | None = None
    until: str | None = None
    min_update_deg: float | None = None
    min_update_mm: float | None = None
    min_confidence: float | None = None
    track: bool = False
    track_min_confidence: float | None = None

    def __post_init__(self) -> None:
        if self.track_min_confidence is not None and not 0 <= self.track_min_confidence <= 1:
            raise ValueError(f"Options.track_min_confidence must be in [0, 1], got {self.track_min_confidence}")
        if self.iterations is not None and self.iterations < 0:
            raise ValueError(f"Options.iterations must be >= 0, got {self.iterations}")
        if self.until is not None and self.until not in ("all", "converged", "deadline"):
            raise ValueError(f"Options.until must be all, converged or deadline, got {self.until!r}")
        if self.min_confidence is not None and not 0 <= self.min_confidence <= 1:
            raise ValueError(f"Options.min_confidence must be in [0, 1], got {self.min_confidence}")
        if self.deadline_ms is not None and self.deadline_ms <= 0:
            raise ValueError(f"Options.deadline_ms must be > 0, got {self.deadline_ms}")

def image_from_bgr(image_bgr: np.ndarray) -> np.ndarray:
    """An RGB copy of an OpenCV (BGR) image, for :class:`EstimateRequest`."""
    return np.ascontiguousarray(np.asarray(image_bgr)[..., ::-1])

def load_image(path: str | Path) -> bytes:
    """The encoded bytes of an image file (sent as is)."""
    return Path(path).read_bytes()

@dataclass(frozen=True, eq=False)
class EstimateRequest:
    image: bytes | np.ndarray
    camera: Camera
    detections: tuple[Detection, ...]
    options: Options = field(default_factory=Options)
    request_id: str = ""
    frame_id: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.image, np.ndarray):
            img = np.ascontiguousarray(self.image)
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"image array must be HxWx3 uint8 RGB, got {img.dtype} {img.shape}")
            img = img.copy()
            img.setflags(write=False)
            _set(self, "image", img)
        elif isinstance(self.image, (bytes, bytearray, memoryview)):
            if len(self.image) == 0:
                raise ValueError("image bytes are empty")
            _set(self, "image", bytes(self.image))
        else:
            raise TypeError(f"image must be encoded bytes or an RGB array, got {type(self.image)}")
        if isinstance(self.camera, Mapping):
            _set(self, "camera", Camera.from_dict(self.camera))
        dets = tuple(d if isinstance(d, Detection) else Detection.from_dict(d) for d in self.detections)
        _set(self, "detections", dets)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], image: bytes | np.ndarray | None = None) -> "EstimateRequest":
        """From the REST JSON shape (``image`` base64, ``camera``, ``detections``, ``options``)."""
        import base64

        if image is None:
            image = base64.b64decode(d["image"])
        o = d.get("options") or {}
        return cls(
            image=image,
            camera=Camera.from_dict(d["camera"]),
            detections=tuple(Detection.from_dict(x) for x in d["detections"]),
            options=Options(
                iterations=o.get("iterations"),
                trace=bool(o.get("trace", False)),
                trace_keypoints=bool(o.get("trace_keypoints", False)),
                deadline_ms=o.get("deadline_ms"),
                until=o.get("until"),
                min_update_deg=o.get("min_update_deg"),
                min_update_mm=o.get("min_update_mm"),
                min_confidence=o.get("min_confidence"),
                track=bool(o.get("track", False)),
                track_min_confidence=o.get("track_min_confidence"),
            ),
            request_id=str(d.get("request_id", "") or ""),
            frame_id=int(d.get("frame_id", 0) or 0),
        )

@dataclass(frozen=True, eq=False)
class TraceStep:
    """The pose after refinement iteration ``iteration`` (0 = coarse or the given initial pose)."""

    iteration: int
    R: np.ndarray
    t: np.ndarray
    keypoints: np.ndarray | None = None  # (K, 2) full-image px, with Options.trace_keypoints
    confidence: float | None = None  # this iteration's confidence (None: the model has no verification head)

    def __post_init__(self) -> None:
        _set(self, "R", _frozen_array(self.R, (3, 3), "TraceStep.R"))
        _set(self, "t", _frozen_array(self.t, (3,), "TraceStep.t"))
        if self.keypoints is not None:
            kp = np.array(self.keypoints, dtype=np.float64).reshape(-1, 2)
            kp.setflags(write=False)
            _set(self, "keypoints", kp)

@dataclass(frozen=True, eq=False)
class PoseResult:
    obj_id: int
    bbox: tuple[float, float, float, float]
    R: np.ndarray
    t: np.ndarray
    score: float
    iterations_run: int
    trace: tuple[TraceStep, ...] = ()
    #: the server's notes on this pose's input, e.g. an initial R it projected onto the nearest rotation
    warnings: tuple[str, ...] = ()
    #: estimated probability that the pose is within 0.1 x diameter ADD(-S) of the truth (None: the model
    #: has no verification head); ``score`` stays the detector's
    confidence: float | None = None
    stop_reason: str = "max_iterations"  # max_iterations | converged | deadline
    detection: int = 0  # index of the detection in the request
    #: tracking frames (gRPC streams): the pose's track, > 0; 0 = not tracked
    track_id: int = 0

    def __post_init__(self) -> None:
        _set(self, "R", _frozen_array(self.R, (3, 3), "PoseResult.R"))
        _set(self, "t", _frozen_array(self.t, (3,), "PoseResult.t"))
        _set(self, "bbox", tuple(float(v) for v in self.bbox))
        _set(self, "trace", tuple(self.trace))
        _set(self, "warnings", tuple(str(w) for w in self.warnings))

@dataclass(frozen=True)
class Timing:
    """Server-side durations in milliseconds."""

    decode_ms: float = 0.0
    queue_ms: float = 0.0
    compute_ms: float = 0.0
    total_ms: float = 0.0

@dataclass(frozen=True)
class ModelInfo:
    name: str = ""
    preset: str = ""
    input_size: int = 0
    n_refiners: int = 0
    checkpoint: str = ""
    checkpoint_sha256: str = ""
    device: str = ""
    precision: str = ""
    random_weights: bool = False
    confidence: bool = False  # poses carry a confidence

@dataclass(frozen=True)
class RejectedPose:
    """A pose the server left out of ``poses`` (``Options.min_confidence``), with why."""

    detection: int
    obj_id: int
    bbox: tuple[float, ...]
    confidence: float
    reason: str

@dataclass(frozen=True)
class LostTrack:
    """Tracking: a track that ended with this frame (``reason``: low_confidence, left_image, implausible,
    superseded, duplicate or evicted; docs/tracking.md); the object's next detection starts a new track."""

    track_id: int
    obj_id: int
    reason: str

@dataclass(frozen=True, eq=False)
class EstimateResponse:
    poses: tuple[PoseResult, ...]
    timing: Timing = field(default_factory=Timing)
    model: ModelInfo = field(default_factory=ModelInfo)
    request_id: str = ""
    frame_id: int = 0
    #: client-measured round trip of the successful attempt, ms (not sent by the server)
    latency_ms: float = 0.0
    rejected: tuple[RejectedPose, ...] = ()  # poses below Options.min_confidence
    lost_tracks: tuple[LostTrack, ...] = ()  # tracking frames: the tracks that ended with this frame

@dataclass(frozen=True, eq=False)
class ObjectInfo:
    """An object the served model knows; ``bbox_min``/``bbox_size`` (3,) mm in the model frame."""

    obj_id: int
    name: str
    diameter: float
    bbox_min: np.ndarray
    bbox_size: np.ndarray
    n_keypoints: int = 0
    n_symmetries: int = 1

    def __post_init__(self) -> None:
        _set(self, "bbox_min", _frozen_array(self.bbox_min, (3,), "ObjectInfo.bbox_min"))
        _set(self, "bbox_size", _frozen_array(self.bbox_size, (3,), "ObjectInfo.bbox_size"))

    def box_corners(self) -> np.ndarray:
        """The 8 corners of the model-frame bounding box, (8, 3) mm (see :func:`box_corners`)."""
        return box_corners(self.bbox_min, self.bbox_size)

@dataclass(frozen=True, eq=False)
class ObjectList:
    objects: tuple[ObjectInfo, ...]
    model: ModelInfo = field(default_factory=ModelInfo)

    def by_id(self) -> dict[int, ObjectInfo]:
        return {o.obj_id: o for o in self.objects}
