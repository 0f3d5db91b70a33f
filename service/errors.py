"""Domain errors of the pose service and the ONE table mapping them to HTTP and gRPC status.

Hierarchy (every concrete class has its own row in :data:`ERROR_TABLE`; ``tests/test_service_units.py``
checks that none is missing)::

    ServiceError
    ├── InvalidArgument            400  INVALID_ARGUMENT    bad input; ``field`` names it
    │   ├── ImageDecodeError            undecodable / empty image bytes
    │   ├── InvalidCamera               NaN / non-positive intrinsics, malformed K
    │   ├── InvalidBBox                 empty bbox, or one outside the image
    │   ├── InvalidPose                 initial pose: R not a rotation, t not finite, tz out of range
    │   ├── InvalidOption               iterations out of range, bad deadline_ms, ...
    │   ├── UnsupportedMediaType   415  INVALID_ARGUMENT    request Content-Type not JSON / multipart
    │   ├── UnsupportedImageFormat 415  INVALID_ARGUMENT    image format outside the allow-list
    │   └── NonFinitePose          422  INVALID_ARGUMENT    the estimate of a detection came out non-finite
    │                                                       (``field`` = ``detections[i]``; never NaN in a 200)
    ├── Unauthenticated            401  UNAUTHENTICATED     missing or wrong bearer token
    ├── ObjectNotFound             404  NOT_FOUND           unknown obj_id
    ├── RouteNotFound              404  NOT_FOUND           REST: no such path
    ├── MethodNotAllowed           405  UNIMPLEMENTED       REST: path exists, method does not
    ├── PayloadTooLarge            413  RESOURCE_EXHAUSTED  request exceeds a configured size limit
    │   ├── ImageTooLarge               too many bytes or pixels
    │   └── TooManyDetections
    ├── QueueFull                  429  RESOURCE_EXHAUSTED  batcher queue full; ``retry_after_s``
    ├── DeadlineExceeded           504  DEADLINE_EXCEEDED   the request's deadline passed
    ├── Unavailable                503  UNAVAILABLE
    │   ├── NotReady                    model still loading / warming up
    │   └── Draining                    shutting down (SIGTERM)
    └── InternalError              500  INTERNAL            a bug or a model failure

Transports never choose a status themselves: they call :func:`mapping_for` and convert. Anything that
is not a :class:`ServiceError` is INTERNAL: the client gets the error body with a request id (never the
exception's text, see :func:`internal_error`); the stack goes to the log under the same id.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

import grpc


class ServiceError(Exception):
    """Base class. ``field`` is the dotted path of the offending request field ('' when none)."""

    def __init__(self, message: str, *, field: str = "") -> None:
        if field and field not in message:
            message = f"{field}: {message}"
        super().__init__(message)
        self.message = message
        self.field = field


class InvalidArgument(ServiceError):
    pass


class ImageDecodeError(InvalidArgument):
    pass


class InvalidCamera(InvalidArgument):
    pass


class InvalidBBox(InvalidArgument):
    pass


class InvalidPose(InvalidArgument):
    pass


class InvalidOption(InvalidArgument):
    pass


class UnsupportedMediaType(InvalidArgument):
    pass


class UnsupportedImageFormat(InvalidArgument):
    pass


class NonFinitePose(InvalidArgument):
    pass


class Unauthenticated(ServiceError):
    pass


class ObjectNotFound(ServiceError):
    pass


class RouteNotFound(ServiceError):
    pass


class MethodNotAllowed(ServiceError):
    pass


class PayloadTooLarge(ServiceError):
    pass


class ImageTooLarge(PayloadTooLarge):
    pass


class TooManyDetections(PayloadTooLarge):
    pass


class QueueFull(ServiceError):
    def __init__(self, message: str, *, retry_after_s: float = 1.0, field: str = "") -> None:
        super().__init__(message, field=field)
        self.retry_after_s = float(retry_after_s)


class DeadlineExceeded(ServiceError):
    pass


class Unavailable(ServiceError):
    pass


class NotReady(Unavailable):
    pass


class Draining(Unavailable):
    pass


class InternalError(ServiceError):
    pass


@dataclass(frozen=True)
class ErrorMapping:
    http_status: int
    grpc_code: grpc.StatusCode
    reason: str  # low-cardinality label for metrics and the error body

    @property
    def code_name(self) -> str:
        return self.grpc_code.name


ERROR_TABLE: dict[type[ServiceError], ErrorMapping] = {
    ServiceError: ErrorMapping(500, grpc.StatusCode.INTERNAL, "internal"),
    InvalidArgument: ErrorMapping(400, grpc.StatusCode.INVALID_ARGUMENT, "invalid_argument"),
    ImageDecodeError: ErrorMapping(400, grpc.StatusCode.INVALID_ARGUMENT, "invalid_image"),
    InvalidCamera: ErrorMapping(400, grpc.StatusCode.INVALID_ARGUMENT, "invalid_camera"),
    InvalidBBox: ErrorMapping(400, grpc.StatusCode.INVALID_ARGUMENT, "invalid_bbox"),
    InvalidPose: ErrorMapping(400, grpc.StatusCode.INVALID_ARGUMENT, "invalid_pose"),
    InvalidOption: ErrorMapping(400, grpc.StatusCode.INVALID_ARGUMENT, "invalid_option"),
    UnsupportedMediaType: ErrorMapping(415, grpc.StatusCode.INVALID_ARGUMENT, "unsupported_media_type"),
    UnsupportedImageFormat: ErrorMapping(415, grpc.StatusCode.INVALID_ARGUMENT, "unsupported_image_format"),
    NonFinitePose: ErrorMapping(422, grpc.StatusCode.INVALID_ARGUMENT, "non_finite_pose"),
    Unauthenticated: ErrorMapping(401, grpc.StatusCode.UNAUTHENTICATED, "unauthenticated"),
    ObjectNotFound: ErrorMapping(404, grpc.StatusCode.NOT_FOUND, "unknown_object"),
    RouteNotFound: ErrorMapping(404, grpc.StatusCode.NOT_FOUND, "no_route"),
    MethodNotAllowed: ErrorMapping(405, grpc.StatusCode.UNIMPLEMENTED, "method_not_allowed"),
    PayloadTooLarge: ErrorMapping(413, grpc.StatusCode.RESOURCE_EXHAUSTED, "too_large"),
    ImageTooLarge: ErrorMapping(413, grpc.StatusCode.RESOURCE_EXHAUSTED, "image_too_large"),
    TooManyDetections: ErrorMapping(413, grpc.StatusCode.RESOURCE_EXHAUSTED, "too_many_detections"),
    QueueFull: ErrorMapping(429, grpc.StatusCode.RESOURCE_EXHAUSTED, "queue_full"),
    DeadlineExceeded: ErrorMapping(504, grpc.StatusCode.DEADLINE_EXCEEDED, "deadline_exceeded"),
    Unavailable: ErrorMapping(503, grpc.StatusCode.UNAVAILABLE, "unavailable"),
    NotReady: ErrorMapping(503, grpc.StatusCode.UNAVAILABLE, "not_ready"),
    Draining: ErrorMapping(503, grpc.StatusCode.UNAVAILABLE, "draining"),
    InternalError: ErrorMapping(500, grpc.StatusCode.INTERNAL, "internal"),
}


def mapping_for(error: BaseException) -> ErrorMapping:
    """The table row of ``error``'s class (nearest mapped ancestor); non-service errors are INTERNAL."""
    for cls in type(error).__mro__:
        if cls in ERROR_TABLE:
            return ERROR_TABLE[cls]  # type: ignore[index]
    return ERROR_TABLE[InternalError]


def new_request_id() -> str:
    """A short random id naming one call in the error body, the response headers and the log (not a
    secret: Python's PRNG, which costs a fraction of an os.urandom call on every request)."""
    return f"{random.getrandbits(64):016x}"


def internal_error(request_id: str) -> InternalError:
    """The error a client sees for anything unexpected: no exception text, only the request id."""
    return InternalError(f"internal error (request id {request_id}); the server log has the details")


def as_service_error(error: BaseException, request_id: str) -> ServiceError:
    """``error`` itself when it is a :class:`ServiceError`, else :func:`internal_error`."""
    return error if isinstance(error, ServiceError) else internal_error(request_id)


def error_body(error: ServiceError, request_id: str = "") -> dict:
    """The JSON error body of the REST API (the gRPC stream's in-band Error carries the same fields)."""
    m = mapping_for(error)
    body = {
        "code": m.code_name,
        "http_status": m.http_status,
        "reason": m.reason,
        "message": error.message,
        "field": error.field,
    }
    if isinstance(error, QueueFull):
        body["retry_after_s"] = error.retry_after_s
    if request_id:
        body["request_id"] = request_id
    return {"error": body}
