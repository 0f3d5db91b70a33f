"""PoseService: the transport-agnostic core that REST and gRPC both call.

It owns the engine, the batcher, the decode thread pool, the metrics and readiness:

* ``estimate(request, transport)``: validate -> decode + crop (thread pool) -> batcher (model thread) ->
  :class:`EstimateResult`; every failure is a :class:`~crt6d.service.errors.ServiceError` from the one
  error table, which the transports convert;
* readiness: not ready until :meth:`start` has loaded and warmed the model through the batcher; on
  :meth:`drain` it turns not-ready first (listeners, e.g. gRPC health, are told), refuses new requests
  with :class:`Draining` and waits for in-flight requests.

Validation order: options, camera, detection count, then per detection obj_id, bbox numbers, initial
pose; then the image (bytes, format, header size, decoding) and the bboxes against the image size.
Every number must be finite and within a physical range (:data:`LIMITS`), so the model never sees
values that overflow; a pose that still comes out non-finite fails the request with
:class:`NonFinitePose` naming the detection (never NaN / null in a 200). Anything unexpected becomes
:class:`InternalError` carrying only the call id (the stack goes to the log).
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from crt6d.service.batcher import Batcher
from crt6d.service.config import ServiceConfig
from crt6d.service.engine import Engine, decode_image
from crt6d.service.errors import (
    DeadlineExceeded,
    Draining,
    InvalidBBox,
    InvalidCamera,
    InvalidOption,
    InvalidPose,
    NonFinitePose,
    NotReady,
    ObjectNotFound,
    QueueFull,
    ServiceError,
    TooManyDetections,
    internal_error,
    mapping_for,
    new_request_id,
)
from crt6d.service.metrics import ServiceMetrics
from crt6d.service.model_thread import ModelThread
from crt6d.service.schemas import (
    CameraInput,
    CropJob,
    CropResult,
    DetectionInput,
    EstimateOptions,
    EstimateRequest,
    EstimateResult,
    ModelInfo,
    ObjectInfo,
    PoseResult,
    RejectedPose,
    Timing,
    TraceStep,
)

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------- validation
#: physical ranges of the numeric inputs (px, mm)
LIMITS = {
    "pixel_coord": 1e6,  # |x|, |y|, w, h of a bbox; |cx|, |cy|, |skew| of K; px
    "min_bbox_side": 1.0,  # px: a detection smaller than a pixel is no detection
    "focal": (1.0, 1e6),  # fx, fy in px
    "translation": 1e6,  # |t| components of an initial pose, mm (1 km)
    "min_depth": 1.0,  # tz of an initial pose, mm
    "request_id_chars": 256,
    "frame_id": 2**64 - 1,  # the gRPC field is uint64
}

#: [lo, hi] of each entry of a row-major K: focal lengths, skew and principal point, a zero below fx and
#: the last row 0 0 1 (to float round-off). Compared as written, so that the OpenAPI document (which
#: states these bounds, see ``rest.py``) and the server agree at the boundaries too.
_P = LIMITS["pixel_coord"]
K_BOUNDS = (
    LIMITS["focal"], (-_P, _P), (-_P, _P),
    (-1e-9, 1e-9), LIMITS["focal"], (-_P, _P),
    (-1e-6, 1e-6), (-1e-6, 1e-6), (1.0 - 1e-6, 1.0 + 1e-6),
)  # fmt: skip


def _finite_list(values, n: int, field: str, exc: type[ServiceError], what: str) -> np.ndarray:
    try:
        arr = np.asarray(list(values) if values is not None else [], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise exc(f"must be {n} numbers ({what})", field=field) from None
    if arr.size != n:
        raise exc(f"must be {n} numbers ({what}), got {arr.size}", field=field)
    if not np.all(np.isfinite(arr)):
        raise exc(f"must be finite numbers ({what}), got {arr.tolist()}", field=field)
    return arr


def validate_camera(camera: CameraInput | None) -> np.ndarray:
    """-> K [3,3] float64."""
    if camera is None:
        raise InvalidCamera("camera intrinsics are required (fx, fy, cx, cy or K)", field="camera")
    if camera.K is not None and len(camera.K) > 0:
        k = _finite_list(camera.K, 9, "camera.K", InvalidCamera, "row-major 3x3")
        bad = {i for i, (lo, hi) in enumerate(K_BOUNDS) if not lo <= k[i] <= hi}
        K = k.reshape(3, 3)
        if bad & {0, 4}:
            lo, hi = LIMITS["focal"]
            raise InvalidCamera(
                f"focal lengths K[0], K[4] must be in [{lo:g}, {hi:g}] px, got {K[0, 0]}, {K[1, 1]}", field="camera.K"
            )
        if bad & {3, 6, 7, 8}:
            raise InvalidCamera(f"must be a pinhole matrix with last row 0 0 1, got {K.tolist()}", field="camera.K")
        if bad:
            raise InvalidCamera(f"skew and principal point must be within +-{LIMITS['pixel_coord']:g} px", field="camera.K")
        return K
    values = {}
    for name in ("fx", "fy", "cx", "cy"):
        v = getattr(camera, name)
        if v is None:
            raise InvalidCamera("is required (or give K)", field=f"camera.{name}")
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise InvalidCamera(f"must be a number, got {v!r}", field=f"camera.{name}") from None
        if not math.isfinite(v):
            raise InvalidCamera(f"must be finite, got {v}", field=f"camera.{name}")
        if name in ("fx", "fy"):
            lo, hi = LIMITS["focal"]
            if not lo <= v <= hi:
                raise InvalidCamera(f"must be in [{lo:g}, {hi:g}] px, got {v}", field=f"camera.{name}")
        elif abs(v) > LIMITS["pixel_coord"]:
            raise InvalidCamera(f"must be within +-{LIMITS['pixel_coord']:g} px, got {v}", field=f"camera.{name}")
        values[name] = v
    return np.array([[values["fx"], 0.0, values["cx"]], [0.0, values["fy"], values["cy"]], [0.0, 0.0, 1.0]])


def validate_iterations(options: EstimateOptions, max_iterations: int) -> int:
    if options.iterations is None:
        return max_iterations
    it = options.iterations
    if isinstance(it, bool) or not isinstance(it, (int, np.integer)) or not 0 <= int(it) <= max_iterations:
        raise InvalidOption(f"must be an integer in [0, {max_iterations}], got {it!r}", field="options.iterations")
    return int(it)


#: an initial R closer than this to orthonormal (max |R^T R - I|) is used as given (float round-off)
ORTHONORMAL_EPS = 1e-6


class ValidPose(NamedTuple):
    R: np.ndarray  # [3,3] a rotation (orthonormal to ORTHONORMAL_EPS, det +1)
    t: np.ndarray  # [3] mm
    warning: str | None  # set when R was projected onto the nearest rotation


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation closest to ``R`` [3,3] in the Frobenius norm: ``U diag(1, 1, det(U V^T)) V^T`` from
    the SVD ``R = U S V^T``."""
    U, _, Vt = np.linalg.svd(R)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def validate_pose(pose, field: str, tolerance: float) -> ValidPose:
    """-> (R [3,3], t [3], warning) or raises InvalidPose naming ``field.R`` / ``field.t``. An R within
    ``tolerance`` of orthonormal (max |R^T R - I|) but not within :data:`ORTHONORMAL_EPS` - a rotation
    written with few digits, or another system's rounding - is replaced by :func:`nearest_rotation` and
    ``warning`` says so; beyond ``tolerance``, or a reflection, is refused."""
    R = _finite_list(pose.R, 9, f"{field}.R", InvalidPose, "row-major rotation").reshape(3, 3)
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tolerance or np.linalg.det(R) <= 0:
        raise InvalidPose(
            f"is not a rotation matrix (max |R^T R - I| = {err:.2g}, det = {np.linalg.det(R):.3g}, "
            f"tolerance {tolerance:g})",
            field=f"{field}.R",
        )
    warning = None
    if err > ORTHONORMAL_EPS:
        R = nearest_rotation(R)
        warning = (
            f"{field}.R: not orthonormal (max |R^T R - I| = {err:.2g}, tolerance {tolerance:g}); "
            f"projected onto the nearest rotation, which iteration 0 holds"
        )
    t = _finite_list(pose.t, 3, f"{field}.t", InvalidPose, "translation in mm")
    if t[2] < LIMITS["min_depth"]:
        raise InvalidPose(
            f"tz must be >= {LIMITS['min_depth']:g} mm (object in front of the camera), got {t[2]}", field=f"{field}.t"
        )
    if np.abs(t).max() > LIMITS["translation"]:
        raise InvalidPose(f"components must be within +-{LIMITS['translation']:g} mm, got {t.tolist()}", field=f"{field}.t")
    return ValidPose(R, t, warning)


def validate_bbox(bbox, field: str) -> np.ndarray:
    b = _finite_list(bbox, 4, field, InvalidBBox, "[x, y, w, h] px")
    if b[2] <= 0 or b[3] <= 0:
        raise InvalidBBox(f"is empty: width and height must be > 0, got {b.tolist()}", field=field)
    lo, hi = LIMITS["min_bbox_side"], LIMITS["pixel_coord"]
    if b[2] < lo or b[3] < lo:
        raise InvalidBBox(f"width and height must be >= {lo:g} px, got {b.tolist()}", field=field)
    if np.abs(b).max() > hi:
        raise InvalidBBox(f"numbers must be within +-{hi:g} px, got {b.tolist()}", field=field)
    return b


def check_bbox_in_image(b: np.ndarray, width: int, height: int, field: str) -> None:
    x, y, w, h = b
    if x + w <= 0 or y + h <= 0 or x >= width or y >= height:
        raise InvalidBBox(f"{b.tolist()} lies outside the {width}x{height} image", field=field)


#: anytime refinement (docs/architecture.md#anytime-refinement): ``options.until`` and its defaults
UNTIL_MODES = ("all", "converged", "deadline")
#: converged: the last update rotated the pose by less than this (degrees) and moved it by less than this (mm).
#: Chosen on renders (docs/training.md, 2026-12-23): the largest pair of the grid whose ADD(-S)@0.1d stays
#: within 0.5 points of every step on each render set; the bundled refiner's steps rarely get smaller.
DEFAULT_MIN_UPDATE_DEG = 6.0
DEFAULT_MIN_UPDATE_MM = 12.0
#: deadline mode: refinement ends this long before the request's deadline (at least), so that the answer
#: still leaves in time: max(DEADLINE_MARGIN_S, DEADLINE_MARGIN_SHARE x the request's budget)
DEADLINE_MARGIN_S = 0.005
DEADLINE_MARGIN_SHARE = 0.05


class Anytime(NamedTuple):
    until: str
    min_update_deg: float
    min_update_mm: float
    min_confidence: float | None


def validate_probability(v, field: str) -> float:
    """A confidence threshold: a number in [0, 1] (not a bool), else InvalidOption naming ``field``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 <= v <= 1:
        raise InvalidOption(f"must be a number in [0, 1], got {v!r}", field=field)
    return float(v)


def validate_anytime(options: EstimateOptions, has_confidence: bool) -> Anytime:
    """``options.until``, ``min_update_deg``, ``min_update_mm`` and ``min_confidence``, checked."""
    until = options.until or "all"
    if until not in UNTIL_MODES:
        raise InvalidOption(f"must be one of {', '.join(UNTIL_MODES)}, got {options.until!r}", field="options.until")
    values = {}
    for name, default in (("min_update_deg", DEFAULT_MIN_UPDATE_DEG), ("min_update_mm", DEFAULT_MIN_UPDATE_MM)):
        v = getattr(options, name)
        if v is None:
            values[name] = default
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise InvalidOption(f"must be a finite number >= 0, got {v!r}", field=f"options.{name}")
        values[name] = float(v)
    mc = options.min_confidence
    if mc is not None:
        mc = validate_probability(mc, "options.min_confidence")
        if not has_confidence:
            raise InvalidOption("this model has no verification head, so its poses have no confidence "
                                "(model.confidence is false)", field="options.min_confidence")
    return Anytime(until, values["min_update_deg"], values["min_update_mm"], mc)


class _Parsed:
    """A request after the image-independent validation."""

    __slots__ = ("K", "n_iter", "obj_idx", "bboxes", "scores", "init", "deadline", "anytime", "budget")

    def __init__(self, K, n_iter, obj_idx, bboxes, scores, init, deadline, anytime=None, budget=None):
        self.K, self.n_iter, self.obj_idx, self.bboxes = K, n_iter, obj_idx, bboxes
        self.scores, self.init, self.deadline = scores, init, deadline
        self.anytime = anytime if anytime is not None else Anytime("all", 0.0, 0.0, None)
        self.budget = budget  # seconds from arrival to the deadline (None: no deadline)

    def refine_deadline(self) -> float | None:
        """When a ``deadline`` crop's refinement must end (None: no deadline)."""
        if self.deadline is None:
            return None
        return self.deadline - max(DEADLINE_MARGIN_S, DEADLINE_MARGIN_SHARE * (self.budget or 0.0))


# -------------------------------------------------------------------------------------------------- service
class PoseService:
    def __init__(
        self,
        engine: Engine,
        config: ServiceConfig,
        *,
        metrics: ServiceMetrics | None = None,
        model_thread: ModelThread | None = None,
    ) -> None:
        """``model_thread``: the pool that loaded ``engine``; batches run on its threads (see
        :mod:`crt6d.service.model_thread`). None: the batcher starts ``config.model_workers`` (default 1)
        model threads of its own."""
        self.engine = engine
        self.config = config
        self.metrics = metrics if metrics is not None else ServiceMetrics()
        self.max_iterations = (
            engine.n_refiners if config.max_iterations is None else min(config.max_iterations, engine.n_refiners)
        )
        self.batcher = Batcher(
            prepare=self._prepare_batch,
            compute=self._run_batch,
            max_batch_size=config.max_batch_size,
            max_delay_s=config.max_delay_ms / 1000.0,
            max_queue=config.max_queue,
            metrics=self.metrics,
            model_thread=model_thread,
            workers=config.model_workers or 1,
            early_results=self._early_results,
        )
        self._pool = ThreadPoolExecutor(config.decode_workers, thread_name_prefix="crt6d-decode")
        self._decoding = 0  # requests waiting for or in the decode pool (bounded by max_decode_queue)
        self._ready = False
        self._draining = False
        self._inflight = 0
        self._crops_per_request = 1.0  # running mean of detections per request, for the early check
        self._idle: asyncio.Event | None = None
        self._listeners: list[Callable[[bool], None]] = []
        info = engine.info
        self.metrics.set_model_info(
            {
                "preset": info.preset, "input_size": info.input_size, "n_refiners": info.n_refiners,
                "checkpoint": info.checkpoint, "checkpoint_sha256": info.checkpoint_sha256[:16],
                "device": info.device, "precision": info.precision, "random_weights": info.random_weights,
                "confidence": info.confidence,
                "n_objects": len(engine.objects.obj_ids),
            }
        )

    # -------------------------------------------------------------------------------------- lifecycle
    @property
    def ready(self) -> bool:
        return self._ready and not self._draining

    @property
    def draining(self) -> bool:
        return self._draining

    @property
    def model_info(self) -> ModelInfo:
        return self.engine.info

    @property
    def inflight(self) -> int:
        return self._inflight

    def add_readiness_listener(self, callback: Callable[[bool], None]) -> None:
        """``callback(serving)`` now and on every readiness change (called on the event loop)."""
        self._listeners.append(callback)
        callback(self.ready)

    def _notify(self) -> None:
        for cb in self._listeners:
            try:
                cb(self.ready)
            except Exception:  # a listener must not break the service
                log.exception("readiness listener failed")

    async def start(self) -> None:
        """Start the model thread, warm the model up through the batcher, then turn ready."""
        self._idle = asyncio.Event()
        self.batcher.start()
        if self.config.warmup:
            t0 = time.monotonic()
            await self._warmup()
            log.info("warm-up done in %.2f s", time.monotonic() - t0)
        self._ready = True
        self._notify()

    async def _warmup(self) -> None:
        """The inference core's warm-up crops, through the batcher (batch sizes 1 and max_batch_size; with
        ``compile``, every padded batch size), one batch per model worker at once so that every worker
        runs each size."""
        n = self.config.max_batch_size
        for size in self.engine.core.warm_batch_sizes(n):
            futures = []
            for _ in range(max(1, min(self.batcher.workers, self.batcher.max_queue // size))):
                jobs = [
                    CropJob(crop=c.crop, obj_idx=c.obj_idx, box=c.box, K=c.K, n_iter=self.max_iterations,
                            init_R=c.init_R, init_t=c.init_t)
                    for c in self.engine.warmup_inputs(size)
                ]
                futures += self.batcher.submit(jobs)
            await asyncio.gather(*futures)

    async def drain(self, grace_s: float) -> bool:
        """Turn not-ready, refuse new work, wait up to ``grace_s`` for in-flight requests. True if all done."""
        self._draining = True
        self._notify()
        if self._inflight == 0:
            return True
        assert self._idle is not None
        self._idle.clear()
        try:
            await asyncio.wait_for(self._idle.wait(), timeout=grace_s)
            return True
        except asyncio.TimeoutError:
            log.warning("grace period over with %d requests in flight", self._inflight)
            return False

    async def close(self) -> None:
        self._ready = False
        await asyncio.to_thread(self.batcher.stop, 5.0)
        self._pool.shutdown(wait=False, cancel_futures=True)

    async def offload(self, fn, *args):
        """Run ``fn(*args)`` in the decode pool (parsing, base64): CPU work stays off the event loop. It counts
        against ``max_decode_queue`` like a decode (:class:`QueueFull` when that is full)."""
        loop = asyncio.get_running_loop()
        self._enter_decode()
        job = self._pool.submit(fn, *args)
        job.add_done_callback(lambda _: loop.call_soon_threadsafe(self._decoded))
        return await asyncio.wrap_future(job)

    def _enter_decode(self) -> None:
        if self._decoding >= self.config.max_decode_queue:
            raise QueueFull(
                f"decode queue full ({self._decoding} of {self.config.max_decode_queue} requests)",
                retry_after_s=1.0,
            )
        self._decoding += 1

    # ------------------------------------------------------------------------------------------ queries
    def list_objects(self) -> list[ObjectInfo]:
        return self.engine.object_infos()

    # --------------------------------------------------------------------------------------- accounting
    def record(self, transport: str, error: BaseException | None, started: float) -> None:
        """Count one finished request (transports call this for errors raised before :meth:`estimate`)."""
        code = "OK" if error is None else mapping_for(error).code_name
        self.metrics.observe_request(transport, code, time.monotonic() - started)
        if error is not None:
            self.metrics.rejected.labels(reason=mapping_for(error).reason).inc()

    # ----------------------------------------------------------------------------------------- estimate
    async def estimate(self, request: EstimateRequest, transport: str = "internal", track=None) -> EstimateResult:
        """``track``: (TrackSet, FrameTurn) of a gRPC stream's tracking frame (``service/tracking.py``); a
        request with ``options.track`` and no stream is refused."""
        started = time.monotonic()
        try:
            result = await self._estimate(request, started, track)
        except asyncio.CancelledError:
            self.metrics.observe_request(transport, "CANCELLED", time.monotonic() - started)
            raise
        except ServiceError as exc:
            self.record(transport, exc, started)
            raise
        except Exception as exc:
            call_id = request.call_id or new_request_id()
            log.exception("estimate failed (request id %s)", call_id)
            err = internal_error(call_id)
            self.record(transport, err, started)
            raise err from exc
        self.record(transport, None, started)
        return result

    async def _estimate(self, request: EstimateRequest, started: float, track=None) -> EstimateResult:
        if self._draining:
            raise Draining("server is shutting down")
        if not self._ready:
            raise NotReady("model is loading")
        self._inflight += 1
        self.metrics.inflight.set(self._inflight)
        try:
            return await self._run(request, started, track)
        finally:
            self._inflight -= 1
            self.metrics.inflight.set(self._inflight)
            if self._inflight == 0 and self._idle is not None:
                self._idle.set()

    def _parse(self, request: EstimateRequest, started: float) -> _Parsed:
        cfg = self.config
        opts = request.options or EstimateOptions()
        n_iter = validate_iterations(opts, self.max_iterations)
        anytime = validate_anytime(opts, self.engine.info.confidence)
        budgets = []
        if opts.deadline_ms is not None:
            d = opts.deadline_ms
            if isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d) or d <= 0:
                raise InvalidOption(f"must be a positive number of milliseconds, got {d!r}", field="options.deadline_ms")
            if d > cfg.max_deadline_ms:
                raise InvalidOption(f"must be <= {cfg.max_deadline_ms:g} ms, got {d}", field="options.deadline_ms")
            budgets.append(d / 1000.0)
        if request.transport_deadline_s is not None:
            budgets.append(request.transport_deadline_s)
        if not budgets and cfg.default_deadline_ms is not None:
            budgets.append(cfg.default_deadline_ms / 1000.0)
        deadline = started + min(budgets) if budgets else None
        if not isinstance(request.request_id, str) or len(request.request_id) > LIMITS["request_id_chars"]:
            raise InvalidOption(f"must be a string of at most {LIMITS['request_id_chars']} characters", field="request_id")
        fid = request.frame_id
        if isinstance(fid, bool) or not isinstance(fid, (int, np.integer)) or not 0 <= fid <= LIMITS["frame_id"]:
            raise InvalidOption(f"must be an integer in [0, 2^64 - 1], got {fid!r}", field="frame_id")
        K = validate_camera(request.camera)
        dets: list[DetectionInput] = list(request.detections or [])
        if len(dets) > cfg.max_detections:
            raise TooManyDetections(f"{len(dets)} detections exceed the limit of {cfg.max_detections}", field="detections")
        obj_idx, bboxes, scores, init = [], [], [], []
        for i, det in enumerate(dets):
            f = f"detections[{i}]"
            idx = self.engine.object_index(det.obj_id) if isinstance(det.obj_id, (int, np.integer)) else None
            if idx is None:
                known = ", ".join(str(o) for o in self.engine.objects.obj_ids)
                raise ObjectNotFound(f"unknown obj_id {det.obj_id!r} (known: {known})", field=f"{f}.obj_id")
            obj_idx.append(idx)
            bboxes.append(validate_bbox(det.bbox, f"{f}.bbox"))
            score = 1.0 if det.score is None else det.score
            if not isinstance(score, (int, float)) or not math.isfinite(score):
                raise InvalidOption(f"must be a finite number, got {score!r}", field=f"{f}.score")
            scores.append(float(score))
            init.append(
                None if det.initial_pose is None
                else validate_pose(det.initial_pose, f"{f}.initial_pose", cfg.rotation_tolerance)
            )
        return _Parsed(K, n_iter, obj_idx, np.array(bboxes).reshape(-1, 4), scores, init, deadline, anytime,
                       min(budgets) if budgets else None)

    def _decoded(self) -> None:
        self._decoding -= 1

    def _prepare(self, request: EstimateRequest, parsed: _Parsed) -> tuple[list[np.ndarray], np.ndarray]:
        """Decode thread: image -> validated bboxes -> crops."""
        cfg = self.config
        image = decode_image(request.image, max_bytes=cfg.max_image_bytes, max_pixels=cfg.max_image_pixels)
        h, w = image.shape[:2]
        for i, b in enumerate(parsed.bboxes):
            check_bbox_in_image(b, w, h, f"detections[{i}].bbox")
        return self.engine.make_crops(image, parsed.bboxes)

    def admit(self, n: int | None = None) -> None:
        """Raise :class:`QueueFull` when ``n`` crops would not fit in the queue now: the cheap early check
        a transport runs before it reads or parses a request. ``n`` None: as many crops as recent requests
        brought on average (the body, not yet read, says how many), so that under overload a request is
        refused before its body is read rather than after parsing it."""
        if n is None:
            n = max(1, int(self._crops_per_request + 0.5))
        if n > self.batcher.free:
            raise self.batcher.queue_full(n)

    async def _run(self, request: EstimateRequest, started: float, track=None) -> EstimateResult:
        opts = request.options or EstimateOptions()
        if opts.track is not True and opts.track is not False:
            raise InvalidOption(f"must be a boolean, got {opts.track!r}", field="options.track")
        if opts.track and track is None:
            raise InvalidOption("tracking needs a stream: send the frames through gRPC StreamEstimate (REST and "
                                "the unary Estimate have no stream, so nothing to track)", field="options.track")
        parsed = self._parse(request, started)
        if opts.track:
            from crt6d.service.tracking import run_tracked  # noqa: PLC0415 - tracking imports this module

            tracks, turn = track
            return await run_tracked(self, request, parsed, turn, tracks, started)
        # admission before work: the crops' queue slots are held before the image is decoded, so a full
        # queue answers at once and decodes nothing; they go back when the request ends early
        n = len(parsed.obj_idx)
        self._crops_per_request += 0.1 * (n - self._crops_per_request)
        reservation = self.batcher.reserve(n) if n else None
        try:
            return await self._decode_and_run(request, opts, parsed, reservation, started)
        finally:
            if reservation is not None:
                reservation.release()

    async def _decode_and_run(self, request, opts, parsed: _Parsed, reservation, started: float) -> EstimateResult:
        loop = asyncio.get_running_loop()
        self._enter_decode()
        job = self._pool.submit(self._prepare, request, parsed)
        # counted until the thread is done with it, even when the caller gives up first
        job.add_done_callback(lambda _: loop.call_soon_threadsafe(self._decoded))
        crops, boxes = await asyncio.wrap_future(job)
        decoded = time.monotonic()
        self.metrics.observe_stage("decode", decoded - started)
        results: list[CropResult] = []
        if crops:
            if parsed.deadline is not None and decoded >= parsed.deadline:
                raise DeadlineExceeded("deadline expired before the model could run")
            jobs = [
                CropJob(
                    crop=crops[i], obj_idx=parsed.obj_idx[i], box=boxes[i], K=parsed.K, n_iter=parsed.n_iter,
                    init_R=None if parsed.init[i] is None else parsed.init[i].R,
                    init_t=None if parsed.init[i] is None else parsed.init[i].t,
                    keypoints=opts.trace and opts.trace_keypoints, deadline=parsed.deadline,
                    bbox=parsed.bboxes[i], until=parsed.anytime.until,
                    min_update_deg=parsed.anytime.min_update_deg, min_update_mm=parsed.anytime.min_update_mm,
                    refine_deadline=parsed.refine_deadline() if parsed.anytime.until == "deadline" else None,
                )
                for i in range(len(crops))
            ]
            futures = self.batcher.submit(jobs, reservation)
            timeout = None if parsed.deadline is None else max(0.0, parsed.deadline - time.monotonic())
            try:
                results = await asyncio.wait_for(asyncio.gather(*futures), timeout=timeout)
            except asyncio.TimeoutError:
                raise DeadlineExceeded("deadline expired while waiting for the model") from None
            finally:
                for fut in futures:
                    fut.cancel()  # no-op when done; frees the slots of still-queued crops at once
        for i, r in enumerate(results):
            parts = (r.R, r.t) if r.kp2d is None else (r.R, r.t, r.kp2d)
            if getattr(r, "confidence", None) is not None:
                parts = (*parts, r.confidence)
            if not all(np.isfinite(p).all() for p in parts):
                raise NonFinitePose(
                    "the model's estimate for this detection is not finite (NaN or infinity); "
                    "check its bbox, the camera and the initial pose",
                    field=f"detections[{i}]",
                )
        finished = time.monotonic()
        self.metrics.observe_stage("total", finished - started)
        poses = [self._pose(request.detections[i], parsed, i, r, opts) for i, r in enumerate(results)]
        rejected = []
        mc = parsed.anytime.min_confidence
        if mc is not None:  # below min_confidence: listed as rejected, with the reason, never dropped silently
            kept = []
            for p in poses:
                if p.confidence is not None and p.confidence < mc:
                    rejected.append(RejectedPose(detection=p.detection, obj_id=p.obj_id, bbox=p.bbox,
                                                 confidence=p.confidence,
                                                 reason=f"confidence {p.confidence:.3g} below min_confidence {mc:g}"))
                else:
                    kept.append(p)
            poses = kept
        timing = Timing(
            decode_ms=(decoded - started) * 1e3,
            queue_ms=max((r.queue_s for r in results), default=0.0) * 1e3,
            compute_ms=max((r.compute_s for r in results), default=0.0) * 1e3,
            total_ms=(finished - started) * 1e3,
        )
        return EstimateResult(
            poses=poses, timing=timing, model=self.engine.info,
            request_id=request.request_id, frame_id=request.frame_id, rejected=rejected,
        )

    @staticmethod
    def _pose(det: DetectionInput, parsed: _Parsed, i: int, r: CropResult, opts: EstimateOptions) -> PoseResult:
        trace = None
        conf = getattr(r, "confidence", None)
        if opts.trace:
            trace = [
                TraceStep(
                    iteration=k, R=r.R[k].reshape(9).tolist(), t=r.t[k].tolist(),
                    keypoints=None if r.kp2d is None else r.kp2d[k].tolist(),
                    confidence=None if conf is None else float(conf[k]),
                )
                for k in range(len(r.R))
            ]
        init = parsed.init[i]
        return PoseResult(
            obj_id=int(det.obj_id), bbox=parsed.bboxes[i].tolist(), R=r.R[-1].reshape(9).tolist(),
            t=r.t[-1].tolist(), score=parsed.scores[i], iterations_run=len(r.R) - 1, trace=trace,
            warnings=[init.warning] if init is not None and init.warning else None,
            confidence=None if conf is None else float(conf[-1]),
            stop_reason=getattr(r, "stop_reason", "max_iterations"), detection=i,
        )

    # ------------------------------------------------------------------------- assembly and model threads
    def _prepare_batch(self, jobs: list[CropJob]):
        """Assembly thread: the engine stacks the crops and copies them to the device ahead of the model."""
        prepare = getattr(self.engine, "prepare", None)
        return jobs if prepare is None else prepare(jobs)

    @property
    def _early_results(self) -> bool:
        """The engine can hand over a crop's result as soon as it stops refining (``deliver``)."""
        try:
            return "deliver" in inspect.signature(self.engine.run_batch).parameters
        except (TypeError, ValueError):
            return False

    def _run_batch(self, jobs: list[CropJob], deliver=None) -> list[CropResult]:
        if deliver is not None:
            results, timing = self.engine.run_batch(jobs, deliver)
        else:
            results, timing = self.engine.run_batch(jobs)
        if not self._ready:  # warm-up batches stay out of the metrics
            return results
        m = self.metrics
        m.batch_size.observe(len(jobs))
        m.crops.inc(len(jobs))
        m.observe_stage("backbone", timing.backbone_s)
        m.observe_stage("refiners", timing.refiners_s)
        for r in results:
            m.observe_stage("queue", r.queue_s)
        return results
