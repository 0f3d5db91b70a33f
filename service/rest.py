"""REST transport (FastAPI): a thin converter between HTTP/JSON and :class:`PoseService`.

``POST /v1/estimate`` takes either ``application/json`` (:class:`EstimateBody`, image base64) or
``multipart/form-data`` with a file part ``image`` (raw PNG/JPEG bytes) and a part ``request`` holding the
same JSON without ``image``. Errors come from the one table in :mod:`crt6d.service.errors`; the body is
``{"error": {code, http_status, reason, message, field[, retry_after_s]}}`` and 429 adds ``Retry-After``.
Shape checks (lengths, finiteness, ranges) are left to the core so REST and gRPC report them alike;
pydantic only checks JSON types here (strictly). The OpenAPI document states those limits too
(:func:`request_limits`), and every status a path can answer.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import json
import logging
import math
import re
import time
from typing import Annotated, Any, Literal

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match

from crt6d.service.core import DEFAULT_MIN_UPDATE_DEG, DEFAULT_MIN_UPDATE_MM, K_BOUNDS, LIMITS, PoseService
from crt6d.service.errors import (
    ImageDecodeError,
    InvalidArgument,
    MethodNotAllowed,
    PayloadTooLarge,
    QueueFull,
    RouteNotFound,
    ServiceError,
    Unauthenticated,
    UnsupportedMediaType,
    as_service_error,
    error_body,
    mapping_for,
    new_request_id,
)
from crt6d.service.images import FORMAT_NAMES
from crt6d.service.schemas import (
    CameraInput,
    DetectionInput,
    EstimateOptions,
    EstimateRequest,
    EstimateResult,
    ImageInput,
    PoseInput,
)
from crt6d.service.security import TokenAuth, rest_path_is_open

log = logging.getLogger(__name__)

TRANSPORT = "rest"


# ------------------------------------------------------------------------------------------ wire models
class _Model(BaseModel):
    # strict: JSON types as the OpenAPI document states them ("1" is no number, 1 no boolean)
    model_config = ConfigDict(extra="forbid", strict=True)


def _integral(value: Any) -> Any:
    """A float with no fraction is a JSON Schema integer too (``1.0``)."""
    return int(value) if isinstance(value, float) and value.is_integer() else value


Int = Annotated[int, BeforeValidator(_integral)]


class CameraModel(_Model):
    """Pinhole intrinsics: fx, fy, cx, cy, or K (9, row-major); K wins when both are given."""

    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    K: list[float] | None = Field(None, description="3x3 row-major, last row 0 0 1")


class PoseModel(_Model):
    R: list[float] = Field(..., description="rotation model->camera, 9 numbers row-major")
    t: list[float] = Field(..., description="translation in mm, tz > 0")


class DetectionModel(_Model):
    obj_id: Int
    bbox: list[float] = Field(..., description="[x, y, w, h] full-image px")
    score: float | None = Field(None, description="detector score, echoed (default 1)")
    initial_pose: PoseModel | None = Field(None, description="refine-only: iteration 0 is this pose")


class OptionsModel(_Model):
    iterations: Int | None = Field(None, description="refinement iterations, 0..n_refiners (default all)")
    trace: bool = Field(False, description="return every iteration's pose")
    trace_keypoints: bool = Field(False, description="with trace: projected keypoints per iteration")
    deadline_ms: float | None = Field(None, description="drop the request when not done in time (504)")
    until: Literal["all", "converged", "deadline"] | None = Field(
        None, description="when a crop stops refining: all (default: every iteration), converged (the last update "
        "moved it less than min_update_deg and min_update_mm) or deadline (as many iterations as fit the deadline)")
    min_update_deg: float | None = Field(None, ge=0, description=f"with until=converged, degrees (default "
                                         f"{DEFAULT_MIN_UPDATE_DEG:g})")
    min_update_mm: float | None = Field(None, ge=0, description=f"with until=converged, mm (default "
                                        f"{DEFAULT_MIN_UPDATE_MM:g})")
    min_confidence: float | None = Field(None, ge=0, le=1, description="poses with a lower confidence are listed "
                                         "in rejected instead of poses (needs model.confidence)")
    track: bool = Field(False, description="tracking is for gRPC StreamEstimate streams only (docs/tracking.md): "
                        "REST has no stream, so true is refused with 400 naming options.track")


class EstimateMeta(_Model):
    """The multipart ``request`` part: everything but the image."""

    camera: CameraModel
    detections: list[DetectionModel] = Field(default_factory=list)
    options: OptionsModel = Field(default_factory=OptionsModel)
    request_id: str = ""
    frame_id: Int = 0


class EstimateBody(EstimateMeta):
    image: str = Field(..., description="the encoded image file (PNG, JPEG, ...), base64")


class TraceStepModel(_Model):
    iteration: int
    R: list[float]
    t: list[float]
    keypoints: list[list[float]] | None = None
    confidence: float | None = Field(None, description="this iteration's confidence (absent without a "
                                     "verification head)")


class PoseResultModel(_Model):
    obj_id: int
    bbox: list[float]
    R: list[float]
    t: list[float]
    score: float
    iterations_run: int
    trace: list[TraceStepModel] | None = None
    warnings: list[str] | None = Field(None, description="present when the input was corrected, e.g. an initial R "
                                       "projected onto the nearest rotation")
    confidence: float | None = Field(None, ge=0, le=1, description="estimated probability that the pose is within "
                                     "0.1 x diameter ADD(-S) of the truth; absent when model.confidence is false "
                                     "(score stays the detector's score)")
    stop_reason: Literal["max_iterations", "converged", "deadline"] = Field(
        "max_iterations", description="why refinement stopped after iterations_run iterations")
    detection: int = Field(0, description="index of the detection in the request")


class RejectedPoseModel(_Model):
    detection: int = Field(..., description="index of the detection in the request")
    obj_id: int
    bbox: list[float]
    confidence: float
    reason: str


class TimingModel(_Model):
    decode_ms: float
    queue_ms: float
    compute_ms: float
    total_ms: float


class ModelInfoModel(_Model):
    name: str
    preset: str
    input_size: int
    n_refiners: int
    checkpoint: str
    checkpoint_sha256: str
    device: str
    precision: str
    random_weights: bool
    confidence: bool = Field(False, description="poses carry a confidence (the checkpoint has a verification head)")


class EstimateResponseModel(_Model):
    poses: list[PoseResultModel]
    timing: TimingModel
    model: ModelInfoModel
    request_id: str = ""
    frame_id: int = 0
    rejected: list[RejectedPoseModel] = Field(default_factory=list,
                                              description="poses left out for options.min_confidence, with why")


class ErrorDetail(_Model):
    code: str
    http_status: int
    reason: str
    message: str
    field: str
    retry_after_s: float | None = None
    request_id: str | None = Field(None, description="names this call in the server log (also X-Request-ID)")


class ErrorModel(_Model):
    error: ErrorDetail


class ObjectInfoModel(_Model):
    obj_id: int
    name: str
    diameter: float = Field(..., description="mm")
    bbox_min: list[float] = Field(..., description="model-space box corner, mm")
    bbox_size: list[float] = Field(..., description="model-space box size, mm")
    n_keypoints: int
    n_symmetries: int


class ObjectsResponseModel(_Model):
    objects: list[ObjectInfoModel]
    model: ModelInfoModel


class StatusModel(_Model):
    status: str = Field(..., description="ok (healthz); ready, loading or draining (readyz)")


# ----------------------------------------------------------------------------- the documented limits
def _number(lo: float, hi: float, **extra: Any) -> dict:
    return {"type": "number", "minimum": lo, "maximum": hi, **extra}


def request_limits(service: PoseService) -> dict[str, dict]:
    """JSON Schema keywords of the limits the core enforces (:data:`crt6d.service.core.LIMITS`,
    :data:`~crt6d.service.core.K_BOUNDS`, the config and the model), per request component of the OpenAPI
    document: a body that breaks one of them is refused (400, 404 for an unknown obj_id, 413 past
    ``maxItems`` / ``maxLength``). What no schema can say stays a rule checked at run time: the image
    decodes (PNG, JPEG, WebP, BMP, TIFF within the pixel limit), each bbox overlaps it, an initial R is a
    rotation (to ``rotation_tolerance``)."""
    cfg = service.config
    px, (f_lo, f_hi) = LIMITS["pixel_coord"], LIMITS["focal"]
    mm, r_max = LIMITS["translation"], 1.0 + cfg.rotation_tolerance  # |R_ij| <= sqrt(1 + tolerance) < r_max
    side = LIMITS["min_bbox_side"]
    pixel = _number(-px, px)
    detections = {"maxItems": cfg.max_detections, "description": f"at most {cfg.max_detections} (413 beyond)"}
    common = {
        "detections": detections,
        "request_id": {"maxLength": LIMITS["request_id_chars"], "description": "echoed in the response"},
        "frame_id": {"minimum": 0, "maximum": LIMITS["frame_id"], "description": "echoed in the response"},
    }
    b64_max = 4 * -(-cfg.max_image_bytes // 3)
    options: dict[str, Any] = {
        "iterations": {"anyOf": [{"type": "integer", "minimum": 0, "maximum": service.max_iterations},
                                 {"type": "null"}]},
        "deadline_ms": {"anyOf": [{"type": "number", "exclusiveMinimum": 0, "maximum": cfg.max_deadline_ms},
                                  {"type": "null"}]},
    }
    if "min_confidence" in OptionsModel.model_fields and not getattr(service.model_info, "confidence", False):
        options["min_confidence"] = {"anyOf": None, "type": "null",
                                     "description": "null: this model's poses have no confidence (model.confidence)"}
    if "track" in OptionsModel.model_fields:  # tracking is for gRPC streams: REST refuses true
        options["track"] = {"enum": [False]}
    return {
        "EstimateBody": {
            "properties": {
                **common,
                "image": {
                    "minLength": 4, "maxLength": b64_max, "contentEncoding": "base64",
                    "description": f"the encoded image file ({FORMAT_NAMES}, at most {cfg.max_image_bytes} bytes "
                    f"and {cfg.max_image_pixels} pixels), base64",
                },
            }
        },
        "EstimateMeta": {"properties": common},
        "CameraModel": {
            # each branch of oneOf bounds every item of K: pydantic's "items" would only add a rule no K can break
            "properties": {"K": {"anyOf": [{"type": "array"}, {"type": "null"}]}},
            "oneOf": [
                {
                    "title": "K",
                    "required": ["K"],
                    "properties": {
                        "K": {
                            "type": "array", "minItems": 9, "maxItems": 9,
                            "prefixItems": [_number(lo, hi) for lo, hi in K_BOUNDS],
                        }
                    },
                },
                {
                    "title": "fx, fy, cx, cy",
                    "required": ["fx", "fy", "cx", "cy"],
                    "properties": {
                        "fx": _number(f_lo, f_hi, description="px"), "fy": _number(f_lo, f_hi, description="px"),
                        "cx": {**pixel, "description": "px"}, "cy": {**pixel, "description": "px"},
                        "K": {"anyOf": [{"type": "null"}, {"type": "array", "maxItems": 0}]},
                    },
                },
            ]
        },
        "DetectionModel": {
            "properties": {
                "obj_id": {"enum": [int(o) for o in service.engine.objects.obj_ids],
                           "description": "one of GET /v1/objects (404 for another)"},
                "bbox": {
                    "minItems": 4, "maxItems": 4, "items": None,
                    "prefixItems": [pixel, pixel, _number(side, px), _number(side, px)],
                    "description": "[x, y, w, h] full-image px; must overlap the image",
                },
            }
        },
        "PoseModel": {
            "properties": {
                "R": {
                    "minItems": 9, "maxItems": 9, "items": _number(-r_max, r_max),
                    "description": "rotation model->camera, 9 numbers row-major; max |R^T R - I| <= "
                    f"{cfg.rotation_tolerance:g}, det > 0",
                },
                "t": {
                    "minItems": 3, "maxItems": 3, "items": None,
                    "prefixItems": [_number(-mm, mm), _number(-mm, mm), _number(LIMITS["min_depth"], mm)],
                    "description": "translation in mm (within 1 km), tz >= 1 mm",
                },
            }
        },
        "OptionsModel": {"properties": options},
    }


def _nullable_types(node: Any) -> None:
    """``anyOf: [{type: T, ...}, {type: null}]`` (pydantic's ``T | None``) -> ``type: [T, null]``, in place: the
    same values, in the form whose mutations keep meaning (changing the null branch of the anyOf to a type the
    other branch admits would admit nothing new, yet a fuzzer would count the change a violation)."""
    if isinstance(node, list):
        for item in node:
            _nullable_types(item)
        return
    if not isinstance(node, dict):
        return
    branches = node.get("anyOf")
    if isinstance(branches, list) and len(branches) == 2 and {"type": "null"} in branches:
        other = branches[1] if branches[0] == {"type": "null"} else branches[0]
        if isinstance(other.get("type"), str) and "$ref" not in other and "const" not in other:
            del node["anyOf"]
            node.update(other, type=[other["type"], "null"])
            if "enum" in other:
                node["enum"] = [*other["enum"], None]
    for value in node.values():
        _nullable_types(value)


def _merge(schema: dict, extra: dict) -> None:
    """``extra`` into ``schema`` (nested dicts merged, None removes the key, anything else replaced)."""
    for key, value in extra.items():
        if value is None:
            schema.pop(key, None)
        elif isinstance(value, dict) and isinstance(schema.get(key), dict):
            _merge(schema[key], value)
        else:
            schema[key] = value


# ------------------------------------------------------------------------------------------- converters
def _loc_to_field(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _from_validation_error(exc: ValidationError, prefix: str = "") -> InvalidArgument:
    err = exc.errors()[0]
    loc = tuple(p for p in err.get("loc", ()) if p not in ("body",))
    field = _loc_to_field(loc)
    if prefix:
        field = f"{prefix}.{field}" if field else prefix
    return InvalidArgument(str(err.get("msg", "invalid")), field=field or "body")


def to_request(meta: EstimateMeta, image: ImageInput) -> EstimateRequest:
    cam = meta.camera
    return EstimateRequest(
        image=image,
        camera=CameraInput(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, K=cam.K),
        detections=[
            DetectionInput(
                obj_id=d.obj_id, bbox=list(d.bbox), score=d.score,
                initial_pose=None if d.initial_pose is None else PoseInput(R=d.initial_pose.R, t=d.initial_pose.t),
            )
            for d in meta.detections
        ],
        options=EstimateOptions(
            iterations=meta.options.iterations, trace=meta.options.trace,
            trace_keypoints=meta.options.trace_keypoints, deadline_ms=meta.options.deadline_ms,
            until=meta.options.until, min_update_deg=meta.options.min_update_deg,
            min_update_mm=meta.options.min_update_mm, min_confidence=meta.options.min_confidence,
            track=meta.options.track,
        ),
        request_id=meta.request_id,
        frame_id=meta.frame_id,
    )


def _drop_none(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _drop_none(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [_drop_none(v) for v in obj]
    return obj


def result_to_json(result: EstimateResult) -> dict:
    return _drop_none(dataclasses.asdict(result))


def _sanitise(obj: Any) -> Any:
    """Non-finite floats -> null (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _sanitise(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_sanitise(v) for v in obj]
    return obj


class SafeJSONResponse(JSONResponse):
    def render(self, content: Any) -> bytes:
        try:
            return json.dumps(content, allow_nan=False, separators=(",", ":")).encode()
        except ValueError:
            return json.dumps(_sanitise(content), allow_nan=False, separators=(",", ":")).encode()


def error_response(exc: ServiceError, request_id: str = "") -> JSONResponse:
    """The one REST rendering of an error of the table (status, body, Retry-After, WWW-Authenticate)."""
    m = mapping_for(exc)
    headers = {}
    if isinstance(exc, QueueFull):
        headers["Retry-After"] = str(max(1, math.ceil(exc.retry_after_s)))
    if isinstance(exc, Unauthenticated):
        headers["WWW-Authenticate"] = 'Bearer realm="crt6d"'
    return SafeJSONResponse(error_body(exc, request_id), status_code=m.http_status, headers=headers)


def _request_id(request: Request) -> str:
    return getattr(request.state, "request_id", "") or ""


# ------------------------------------------------------------------------------------------ body reading
JSON_TYPES = ("application/json", "")
MULTIPART_MAX_PARTS = 8
MULTIPART_MAX_META_BYTES = 1024 * 1024


def _disposition_name(value: bytes) -> str:
    from python_multipart.multipart import parse_options_header

    _, params = parse_options_header(value)
    raw = params.get(b"name", b"")
    return raw.decode("utf-8", "replace")


async def _read_multipart(request: Request, content_type: str) -> tuple[bytes, bytes]:
    """(image bytes, request JSON bytes) from a multipart body, parsed as it streams in: parts are kept in
    memory (the body size is bounded by :class:`GuardMiddleware`), nothing is spooled to disk."""
    from python_multipart.exceptions import MultipartParseError
    from python_multipart.multipart import MultipartParser, parse_options_header

    _, params = parse_options_header(content_type)
    boundary = params.get(b"boundary")
    if not boundary:
        raise InvalidArgument("multipart/form-data needs a boundary parameter", field="content-type")
    parts: dict[str, bytearray] = {}
    state = {"name": "", "header": b"", "headers": {}, "count": 0, "buf": None}

    def on_part_begin() -> None:
        state["count"] += 1
        if state["count"] > MULTIPART_MAX_PARTS:
            raise InvalidArgument(f"more than {MULTIPART_MAX_PARTS} multipart parts", field="body")
        state["headers"] = {}
        state["buf"] = None

    def on_header_field(data: bytes, start: int, end: int) -> None:
        state["header"] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        key = state["header"].lower()
        state["headers"][key] = state["headers"].get(key, b"") + data[start:end]

    def on_header_end() -> None:
        state["header"] = b""

    def on_headers_finished() -> None:
        name = _disposition_name(state["headers"].get(b"content-disposition", b""))
        if name not in ("image", "request"):  # as the OpenAPI document says (additionalProperties: false)
            raise InvalidArgument(f"unexpected multipart part {name!r}: only 'image' and 'request'", field="body")
        if name in parts:
            raise InvalidArgument(f"more than one multipart part {name!r}", field=name)
        parts[name] = bytearray()
        state["buf"] = parts[name]
        state["name"] = name

    def on_part_data(data: bytes, start: int, end: int) -> None:
        buf = state["buf"]
        if buf is not None:
            buf += data[start:end]
            if state["name"] == "request" and len(buf) > MULTIPART_MAX_META_BYTES:
                raise PayloadTooLarge(f"part 'request' exceeds {MULTIPART_MAX_META_BYTES} bytes", field="request")

    parser = MultipartParser(
        boundary,
        {
            "on_part_begin": on_part_begin, "on_part_data": on_part_data, "on_header_field": on_header_field,
            "on_header_value": on_header_value, "on_header_end": on_header_end,
            "on_headers_finished": on_headers_finished,
        },
    )
    try:
        async for chunk in request.stream():
            parser.write(chunk)
        parser.finalize()
    except MultipartParseError as exc:
        raise InvalidArgument(f"malformed multipart body ({type(exc).__name__})", field="body") from None
    if "image" not in parts:
        raise ImageDecodeError("multipart request needs a file part 'image'", field="image")
    if "request" not in parts:
        raise InvalidArgument("multipart request needs a JSON part 'request'", field="request")
    return bytes(parts["image"]), bytes(parts["request"])


def _parse_json(model: type[_Model], raw: bytes) -> _Model:
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        raise _from_validation_error(exc) from None


async def _read_request(request: Request, service: PoseService) -> EstimateRequest:
    """The body (its size is enforced while it streams in, by :class:`GuardMiddleware`) -> EstimateRequest.
    JSON parsing runs in the decode pool, not on the event loop; the base64 image is decoded there too, later,
    after the request's crops were admitted to the queue (:meth:`PoseService.estimate`)."""
    content_type = request.headers.get("content-type", "")
    ctype = content_type.split(";")[0].strip().lower()
    if ctype == "multipart/form-data":
        data, raw = await _read_multipart(request, content_type)
        meta = await service.offload(_parse_json, EstimateMeta, raw)
        return to_request(meta, ImageInput(encoded=data))
    if ctype not in JSON_TYPES:
        raise UnsupportedMediaType(
            f"Content-Type {ctype!r} is not application/json or multipart/form-data", field="content-type"
        )
    body = await request.body()
    parsed = await service.offload(_parse_json, EstimateBody, body)
    return to_request(parsed, ImageInput(base64=parsed.image))


async def _disconnected(receive) -> None:
    """Returns when the client has gone (the ASGI ``http.disconnect`` after the body was read)."""
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return


# ------------------------------------------------------------------------------------------ the guard
_REQUEST_ID_RE = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")
SMALL_BODY_LIMIT = 64 * 1024  # every path but POST /v1/estimate
_RETRY_MEMORY = 4096  # connections whose Retry-After is remembered
_MAX_RETRY_HOLD_S = 1.0  # an early retry waits at most this long (Retry-After may say more)


class GuardMiddleware:
    """Pure ASGI, outside every route: request id, bearer token, body size (Content-Length and while
    streaming, chunked or not, JSON or multipart), concurrent estimate requests, and the last resort for
    anything unexpected (500 with the error body and the request id; the stack goes to the log)."""

    def __init__(self, app, service: PoseService, auth: TokenAuth | None) -> None:
        self.app = app
        self.service = service
        self.auth = auth
        self.active = 0
        # connection (client address, port) -> when its last 429's Retry-After ends (oldest first)
        self._retry_at: collections.OrderedDict[tuple, float] = collections.OrderedDict()

    async def _admit(self, scope) -> None:
        """The early admission check of POST /v1/estimate. A connection that comes back before the
        Retry-After of its last 429 first waits for it (at most ``_MAX_RETRY_HOLD_S``; unread, its body
        costs nothing meanwhile), then is checked like any request: clients that retry at once cannot
        keep the server busy refusing them."""
        client = scope.get("client")
        key = tuple(client) if client and self.service.config.enforce_retry_after else None
        if key is not None:
            wait = self._retry_at.pop(key, 0.0) - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
        try:
            self.service.admit()
        except QueueFull as exc:
            if key is not None:
                self._retry_at[key] = time.monotonic() + min(exc.retry_after_s, _MAX_RETRY_HOLD_S)
                while len(self._retry_at) > _RETRY_MEMORY:
                    self._retry_at.popitem(last=False)
            raise

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.lower(): v for k, v in scope.get("headers", [])}
        rid = headers.get(b"x-request-id", b"").decode("latin-1")
        if not _REQUEST_ID_RE.match(rid):
            rid = new_request_id()
        scope.setdefault("state", {})["request_id"] = rid
        started = False

        async def send_with_id(message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                message = {**message, "headers": [*message.get("headers", []), (b"x-request-id", rid.encode())]}
            await send(message)

        counted = False
        t0 = time.monotonic()
        path = scope.get("path", "")
        estimate = path == "/v1/estimate"
        try:
            cfg = self.service.config
            if self.auth is not None and not rest_path_is_open(path, cfg):
                if not self.auth.check(headers.get(b"authorization")):
                    raise Unauthenticated("missing or invalid bearer token (Authorization: Bearer <token>)")
            limit = cfg.max_request_bytes if estimate else SMALL_BODY_LIMIT
            length = headers.get(b"content-length")
            if length is not None:
                if not length.isdigit():
                    raise InvalidArgument("Content-Length is not a number", field="content-length")
                if int(length) > limit:
                    raise PayloadTooLarge(f"request body of {int(length)} bytes exceeds the limit of {limit}", field="body")
            if estimate and scope.get("method") == "POST":
                await self._admit(scope)  # a full queue answers here: before routing, reading or parsing
                if self.active >= cfg.http_max_concurrent_requests:
                    raise QueueFull(
                        f"too many concurrent requests ({self.active} of {cfg.http_max_concurrent_requests})",
                        retry_after_s=1.0,
                    )
                self.active += 1
                counted = True
            await self.app(scope, _limited(receive, limit), send_with_id)
        except ClientDisconnect:  # gone mid-body, or closed as too slow (http_protocol): nobody to answer
            if estimate:
                self.service.metrics.observe_request(TRANSPORT, "CANCELLED", time.monotonic() - t0)
        except Exception as exc:
            err = as_service_error(exc, rid)
            if err is not exc:
                log.error("unhandled error in %s %s (request id %s)", scope.get("method"), path, rid, exc_info=exc)
            if estimate:
                self.service.record(TRANSPORT, err, t0)
            if started:  # too late for an error response: the client sees the connection end
                return
            await error_response(err, rid)(scope, receive, send_with_id)
        finally:
            if counted:
                self.active -= 1


def _limited(receive, limit: int):
    """``receive`` that raises PayloadTooLarge as soon as more than ``limit`` body bytes came in."""
    total = 0

    async def wrapped():
        nonlocal total
        message = await receive()
        if message["type"] == "http.request":
            total += len(message.get("body", b""))
            if total > limit:
                raise PayloadTooLarge(f"request body exceeds the limit of {limit} bytes", field="body")
        return message

    return wrapped


def create_app(service: PoseService, *, auth: TokenAuth | None = None) -> FastAPI:
    """The REST app over ``service`` (no global state: one app per service); ``auth``: bearer tokens
    (None = from ``service.config.auth_token_file``, when set)."""
    if auth is None:
        auth = TokenAuth.from_config(service.config)
    app = FastAPI(
        title="CRT-6D Serve",
        version="1",
        description="6D object pose estimation (CRT-6D). Units: mm, px; R row-major model->camera; "
        "OpenCV camera axes. gRPC: crt6d.v1.PoseEstimator on the gRPC port.",
    )
    app.state.service = service
    app.add_middleware(GuardMiddleware, service=service, auth=auth)

    async def on_service_error(request: Request, exc: ServiceError) -> Response:
        return error_response(exc, _request_id(request))

    async def on_http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 404:
            err: ServiceError = RouteNotFound(f"no such path {request.url.path!r}", field="path")
        elif exc.status_code == 405:
            err = MethodNotAllowed(f"{request.method} is not allowed on {request.url.path!r}", field="method")
            resp = error_response(err, _request_id(request))
            resp.headers["Allow"] = ", ".join(_allowed_methods(request.scope))  # RFC 9110: a 405 lists them
            return resp
        elif exc.status_code < 500:
            err = InvalidArgument(str(exc.detail), field="")
        else:
            err = as_service_error(exc, _request_id(request))
        return error_response(err, _request_id(request))

    def _allowed_methods(scope) -> list[str]:
        """The methods of every route whose path matches ``scope`` (GET routes answer HEAD too)."""
        methods: set[str] = set()
        for route in app.router.routes:
            if getattr(route, "methods", None) and route.matches(scope)[0] != Match.NONE:
                methods |= route.methods
        return sorted(methods)

    async def on_validation_error(request: Request, exc: RequestValidationError) -> Response:
        errs = exc.errors()
        loc = tuple(p for p in (errs[0].get("loc", ()) if errs else ()) if p != "body")
        err = InvalidArgument(str(errs[0].get("msg", "invalid")) if errs else "invalid", field=_loc_to_field(loc) or "body")
        return error_response(err, _request_id(request))

    app.add_exception_handler(ServiceError, on_service_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
    cfg = service.config

    plain = {"text/plain": {"schema": {"type": "string"}}}

    def errors(path: str, *codes: int) -> dict:
        """The error responses of ``path``: ``codes``, those :class:`GuardMiddleware` gives on every path
        (400 for a malformed Content-Length, 413 for a body over the limit, 500), 401 where a token is
        needed, and the plain-text ones of the connection limits on every path (408 for a slow client, 503
        past ``http_max_connections``; docs/architecture.md#slow-clients-and-connection-limits)."""
        token = auth is not None and not rest_path_is_open(path, service.config)
        statuses = {400, 413, 500, *codes} | ({401} if token else set())
        out: dict[int, dict] = {s: {"model": ErrorModel} for s in sorted(statuses)}
        out[408] = {"description": "Request Timeout (the connection closes)", "content": plain}
        out.setdefault(503, {"description": "Service Unavailable"})["content"] = dict(plain)
        if 401 in out:
            out[401]["headers"] = {"WWW-Authenticate": {"required": True, "schema": {"type": "string"},
                                                        "description": 'Bearer realm="crt6d"'}}
        if 429 in out:
            seconds = {"type": "string", "pattern": "^[0-9]+$"}
            out[429]["headers"] = {"Retry-After": {"required": True, "schema": seconds,
                                                   "description": "seconds to wait before retrying"}}
        return out

    @app.post(
        "/v1/estimate",
        summary="Estimate the 6D pose of every detection in one image",
        responses={200: {"model": EstimateResponseModel}, **errors("/v1/estimate", 404, 415, 422, 429, 503, 504)},
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "application/json": {"schema": {"$ref": "#/components/schemas/EstimateBody"}},
                    "multipart/form-data": {
                        "schema": {
                            "type": "object",
                            "required": ["image", "request"],
                            "additionalProperties": False,
                            "properties": {
                                "image": {
                                    "type": "string", "format": "binary",
                                    "description": f"the image file ({FORMAT_NAMES}, at most {cfg.max_image_bytes} "
                                    f"bytes and {cfg.max_image_pixels} pixels)",
                                },
                                "request": {"$ref": "#/components/schemas/EstimateMeta"},
                            },
                        },
                        "encoding": {"request": {"contentType": "application/json"}},
                    },
                },
            }
        },
    )
    async def estimate(request: Request) -> Response:
        started = time.monotonic()
        rid = _request_id(request)
        try:
            req = await _read_request(request, service)  # GuardMiddleware admitted it (queue not full)
        except ServiceError as exc:
            service.record(TRANSPORT, exc, started)
            return error_response(exc, rid)
        req.call_id = rid
        # a client that disconnects cancels its request: its crops leave the queue at once
        work = asyncio.ensure_future(service.estimate(req, TRANSPORT))
        gone = asyncio.ensure_future(_disconnected(request.receive))
        try:
            await asyncio.wait((work, gone), return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            work.cancel()
            raise
        finally:
            gone.cancel()
        if not work.done():
            work.cancel()
            try:
                await work
            except (asyncio.CancelledError, Exception):
                pass
            return Response(status_code=499)  # nobody reads it: the client is gone
        try:
            result = work.result()
        except ServiceError as exc:
            return error_response(exc, rid)
        return SafeJSONResponse(result_to_json(result))

    @app.get("/v1/objects", summary="Objects the model knows",
             responses={200: {"model": ObjectsResponseModel}, **errors("/v1/objects")})  # fmt: skip
    async def objects() -> dict:
        return {
            "objects": [dataclasses.asdict(o) for o in service.list_objects()],
            "model": dataclasses.asdict(service.model_info),
        }

    @app.get("/healthz", summary="Liveness", responses={200: {"model": StatusModel}, **errors("/healthz")})
    async def healthz() -> dict:
        return {"status": "ok"}

    not_ready = {"model": StatusModel, "description": "loading or draining", "content": dict(plain)}

    @app.get("/readyz", summary="Readiness: model loaded and warmed up, not draining",
             responses={**errors("/readyz"), 200: {"model": StatusModel}, 503: not_ready})  # fmt: skip
    async def readyz() -> Response:
        if service.ready:
            return JSONResponse({"status": "ready"})
        status = "draining" if service.draining else "loading"
        return JSONResponse({"status": status}, status_code=503)

    metrics_type = service.metrics.content_type.replace("; charset=utf-8", "")  # the Prometheus text format
    metrics_doc = {"description": "Prometheus text format", "content": {metrics_type: {"schema": {"type": "string"}}}}

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response,
             responses={200: metrics_doc, **errors("/metrics")})  # fmt: skip
    async def metrics() -> Response:
        return Response(service.metrics.render(), media_type=service.metrics.content_type)

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            comps = schema.setdefault("components", {}).setdefault("schemas", {})
            for model in (EstimateBody, EstimateMeta):
                js = model.model_json_schema(ref_template="#/components/schemas/{model}")
                comps.update(js.pop("$defs", {}))
                comps[model.__name__] = js
            for name, extra in request_limits(service).items():
                _merge(comps[name], extra)
            _nullable_types(comps)
            if auth is not None:
                schema["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
                for path, ops in schema["paths"].items():
                    if not rest_path_is_open(path, service.config):
                        for op in ops.values():
                            op["security"] = [{"bearer": []}]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
