"""REST transport (FastAPI): a thin converter between HTTP/JSON and :class:`PoseService`.

``POST /v1/estimate`` takes either ``application/json`` (:class:`EstimateBody`, image base64) or
``multipart/form-data`` with a file part ``image`` (raw PNG/JPEG bytes) and a part ``request`` holding the
same JSON without ``image``. Errors come from the one table in :mod:`crt6d.service.errors`; the body is
``{"error": {code, http_status, reason, message, field[, retry_after_s]}}`` and 429 adds ``Retry-After``.
Shape checks (lengths, finiteness, ranges) are left to the core so REST and gRPC report them alike;
pydantic only checks JSON types here.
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
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from crt6d.service.core import PoseService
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
    model_config = ConfigDict(extra="forbid")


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
    obj_id: int
    bbox: list[float] = Field(..., description="[x, y, w, h] full-image px")
    score: float | None = Field(None, description="detector score, echoed (default 1)")
    initial_pose: PoseModel | None = Field(None, description="refine-only: iteration 0 is this pose")


class OptionsModel(_Model):
    iterations: int | None = Field(None, description="refinement iterations, 0..n_refiners (default all)")
    trace: bool = Field(False, description="return every iteration's pose")
    trace_keypoints: bool = Field(False, description="with trace: projected keypoints per iteration")
    deadline_ms: float | None = Field(None, description="drop the request when not done in time (504)")


class EstimateMeta(_Model):
    """The multipart ``request`` part: everything but the image."""

    camera: CameraModel
    detections: list[DetectionModel] = Field(default_factory=list)
    options: OptionsModel = Field(default_factory=OptionsModel)
    request_id: str = ""
    frame_id: int = 0


class EstimateBody(EstimateMeta):
    image: str = Field(..., description="the encoded image file (PNG, JPEG, ...), base64")


class TraceStepModel(_Model):
    iteration: int
    R: list[float]
    t: list[float]
    keypoints: list[list[float]] | None = None


class PoseResultModel(_Model):
    obj_id: int
    bbox: list[float]
    R: list[float]
    t: list[float]
    score: float
    iterations_run: int
    trace: list[TraceStepModel] | None = None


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


class EstimateResponseModel(_Model):
    poses: list[PoseResultModel]
    timing: TimingModel
    model: ModelInfoModel
    request_id: str = ""
    frame_id: int = 0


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
        if name in ("image", "request") and name not in parts:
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
        elif exc.status_code < 500:
            err = InvalidArgument(str(exc.detail), field="")
        else:
            err = as_service_error(exc, _request_id(request))
        return error_response(err, _request_id(request))

    async def on_validation_error(request: Request, exc: RequestValidationError) -> Response:
        errs = exc.errors()
        loc = tuple(p for p in (errs[0].get("loc", ()) if errs else ()) if p != "body")
        err = InvalidArgument(str(errs[0].get("msg", "invalid")) if errs else "invalid", field=_loc_to_field(loc) or "body")
        return error_response(err, _request_id(request))

    app.add_exception_handler(ServiceError, on_service_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
    codes = (400, 404, 413, 415, 422, 429, 500, 503, 504) + ((401,) if auth is not None else ())
    error_responses = {s: {"model": ErrorModel} for s in codes}
    common_errors = {s: {"model": ErrorModel} for s in (500,) + ((401,) if auth is not None else ())}

    @app.post(
        "/v1/estimate",
        summary="Estimate the 6D pose of every detection in one image",
        responses={200: {"model": EstimateResponseModel}, **error_responses},
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "application/json": {"schema": {"$ref": "#/components/schemas/EstimateBody"}},
                    "multipart/form-data": {
                        "schema": {
                            "type": "object",
                            "required": ["image", "request"],
                            "properties": {
                                "image": {"type": "string", "format": "binary", "description": "image file"},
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

    @app.get("/v1/objects", summary="Objects the model knows", responses=common_errors)
    async def objects() -> dict:
        return {
            "objects": [dataclasses.asdict(o) for o in service.list_objects()],
            "model": dataclasses.asdict(service.model_info),
        }

    @app.get("/healthz", summary="Liveness")
    async def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", summary="Readiness: model loaded and warmed up, not draining")
    async def readyz() -> Response:
        if service.ready:
            return JSONResponse({"status": "ready"})
        status = "draining" if service.draining else "loading"
        return JSONResponse({"status": status}, status_code=503)

    @app.get("/metrics", summary="Prometheus metrics", responses=common_errors if service.config.metrics_auth else {})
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
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
