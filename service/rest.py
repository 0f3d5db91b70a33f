"""REST transport (FastAPI): a thin converter between HTTP/JSON and :class:`PoseService`.

``POST /v1/estimate`` takes either ``application/json`` (:class:`EstimateBody`, image base64) or
``multipart/form-data`` with a file part ``image`` (raw PNG/JPEG bytes) and a part ``request`` holding the
same JSON without ``image``. Errors come from the one table in :mod:`crt6d.service.errors`; the body is
``{"error": {code, http_status, reason, message, field[, retry_after_s]}}`` and 429 adds ``Retry-After``.
Shape checks (lengths, finiteness, ranges) are left to the core so REST and gRPC report them alike;
pydantic only checks JSON types here.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import json
import math
import time
from typing import Any

from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from crt6d.service.core import PoseService
from crt6d.service.errors import ImageDecodeError, InvalidArgument, PayloadTooLarge, QueueFull, ServiceError, error_body, mapping_for
from crt6d.service.schemas import (
    CameraInput,
    DetectionInput,
    EstimateOptions,
    EstimateRequest,
    EstimateResult,
    ImageInput,
    PoseInput,
)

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


def error_response(exc: ServiceError) -> JSONResponse:
    m = mapping_for(exc)
    headers = {}
    if isinstance(exc, QueueFull):
        headers["Retry-After"] = str(max(1, math.ceil(exc.retry_after_s)))
    return SafeJSONResponse(error_body(exc), status_code=m.http_status, headers=headers)


# ------------------------------------------------------------------------------------------------ the app
async def _read_request(request: Request, service: PoseService) -> EstimateRequest:
    limit = service.config.max_request_bytes
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit:
        raise PayloadTooLarge(f"request body of {length} bytes exceeds the limit of {limit}", field="body")
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "multipart/form-data":
        form = await request.form(max_files=2, max_fields=4, max_part_size=limit)
        image_part, meta_part = form.get("image"), form.get("request")
        if image_part is None or isinstance(image_part, str):
            raise ImageDecodeError("multipart request needs a file part 'image'", field="image")
        data = await image_part.read()
        if meta_part is None:
            raise InvalidArgument("multipart request needs a JSON part 'request'", field="request")
        raw = meta_part if isinstance(meta_part, str) else (await meta_part.read()).decode("utf-8", "replace")
        try:
            meta = EstimateMeta.model_validate_json(raw)
        except ValidationError as exc:
            raise _from_validation_error(exc) from None
        return to_request(meta, ImageInput(encoded=data))
    body = await request.body()
    if len(body) > limit:
        raise PayloadTooLarge(f"request body of {len(body)} bytes exceeds the limit of {limit}", field="body")
    try:
        parsed = EstimateBody.model_validate_json(body)
    except ValidationError as exc:
        raise _from_validation_error(exc) from None
    try:
        data = base64.b64decode(parsed.image, validate=True)
    except (binascii.Error, ValueError):
        raise ImageDecodeError("is not valid base64", field="image") from None
    return to_request(parsed, ImageInput(encoded=data))


def create_app(service: PoseService) -> FastAPI:
    """The REST app over ``service`` (no global state: one app per service)."""
    app = FastAPI(
        title="CRT-6D Serve",
        version="1",
        description="6D object pose estimation (CRT-6D). Units: mm, px; R row-major model->camera; "
        "OpenCV camera axes. gRPC: crt6d.v1.PoseEstimator on the gRPC port.",
    )
    app.state.service = service
    error_responses = {s: {"model": ErrorModel} for s in (400, 404, 413, 429, 503, 504)}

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
        try:
            req = await _read_request(request, service)
        except ServiceError as exc:
            service.record(TRANSPORT, exc, started)
            return error_response(exc)
        try:
            result = await service.estimate(req, TRANSPORT)
        except ServiceError as exc:
            return error_response(exc)
        return SafeJSONResponse(result_to_json(result))

    @app.get("/v1/objects", summary="Objects the model knows")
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

    @app.get("/metrics", summary="Prometheus metrics")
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
