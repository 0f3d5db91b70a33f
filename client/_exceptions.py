"""One exception hierarchy for both transports (REST and gRPC).

Every error a client method raises derives from :class:`CRT6DError`::

    CRT6DError
    ├── TransportError            the server never answered (no status to map)
    │   ├── ConnectError          connection refused / reset, DNS, TLS handshake failed (retried)
    │   └── ReadTimeout           no answer within the client's deadline (also a DeadlineExceeded)
    ├── ProtocolError             the server answered something we cannot decode
    └── StatusError               the server answered with an error status
        ├── InvalidArgument       400, 415, 422 / INVALID_ARGUMENT, FAILED_PRECONDITION, OUT_OF_RANGE
        ├── Unauthenticated       401 / UNAUTHENTICATED
        ├── PermissionDenied      403 / PERMISSION_DENIED
        ├── NotFound              404 / NOT_FOUND                 (e.g. unknown obj_id)
        ├── Conflict              409 / ALREADY_EXISTS, ABORTED
        ├── ResourceExhausted     - / RESOURCE_EXHAUSTED          (gRPC, reason not given)
        │   ├── PayloadTooLarge   413 / RESOURCE_EXHAUSTED        (image or request too large)
        │   └── Overloaded        429 / RESOURCE_EXHAUSTED + retry-after   (queue full; retried)
        ├── Cancelled             499 / CANCELLED
        ├── DeadlineExceeded      408, 504 / DEADLINE_EXCEEDED
        ├── Unavailable           502, 503 / UNAVAILABLE          (not ready, draining; retried)
        ├── Unimplemented         405, 501 / UNIMPLEMENTED
        ├── RequestError          any other 4xx
        └── InternalError         500 and any other 5xx / INTERNAL, UNKNOWN, DATA_LOSS

:data:`STATUS_TABLE` is the single mapping from HTTP statuses and gRPC codes to these classes; the
service's own error table (docs/architecture.md#errors) is a subset of it. ``tests/test_client_errors.py`` checks that
every gRPC code and every HTTP 4xx/5xx status resolves to a class.

A gRPC ``RESOURCE_EXHAUSTED`` is ambiguous (413 and 429 share it). The service disambiguates with
trailing metadata: ``retry-after`` (seconds) marks a full queue; a ``crt6d-reason`` entry (or the
stream Error's ``reason``: ``queue_full``, ``too_large``, ``image_too_large``, ...) is used when present.
Without either the client raises the generic ResourceExhausted.
"""

from __future__ import annotations

import http
from dataclasses import dataclass
from typing import Any, Mapping

__all__ = [
    "CRT6DError",
    "TransportError",
    "ConnectError",
    "ReadTimeout",
    "ProtocolError",
    "StatusError",
    "InvalidArgument",
    "Unauthenticated",
    "PermissionDenied",
    "NotFound",
    "Conflict",
    "ResourceExhausted",
    "PayloadTooLarge",
    "Overloaded",
    "Cancelled",
    "DeadlineExceeded",
    "Unavailable",
    "Unimplemented",
    "RequestError",
    "InternalError",
    "STATUS_TABLE",
    "error_for_http",
    "error_for_grpc",
    "error_for_stream",
    "GRPC_CODE_NAMES",
]


class CRT6DError(Exception):
    """Base class of every error raised by :mod:`crt6d.client`."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class TransportError(CRT6DError):
    """The request did not get an answer from the server."""


class ConnectError(TransportError):
    """Could not connect (refused, name resolution, TLS handshake)."""


class ProtocolError(CRT6DError):
    """The server's answer could not be decoded into the client's types."""


class StatusError(CRT6DError):
    """The server answered with an error status.

    Attributes:
        status: HTTP status (for gRPC errors the status of the equivalent REST error).
        code: gRPC status code name, e.g. ``"INVALID_ARGUMENT"`` (for REST errors: the equivalent code).
        message: the server's message.
        field: the offending request field, where the server names one (``detections[1].bbox``).
        reason: the server's machine-readable reason (``invalid_bbox``, ``queue_full``, ...), or None.
        retry_after: seconds the server asked us to wait before retrying, or None.
        details: the decoded error body / trailing metadata, for debugging.
    """

    #: default HTTP status and gRPC code of the class (used when raised without a status)
    http_status: int = 500
    grpc_code: str = "UNKNOWN"

    def __init__(
        self,
        message: str,
        *,
        status: int | None = None,
        code: str | None = None,
        field: str | None = None,
        retry_after: float | None = None,
        reason: str | None = None,
        details: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(message)
        self.status = self.http_status if status is None else int(status)
        self.code = self.grpc_code if code is None else code
        self.field = field
        self.reason = reason
        self.retry_after = retry_after
        self.details = dict(details or {})

    def __str__(self) -> str:
        where = f" (field {self.field})" if self.field else ""
        return f"{self.status} {self.code}: {self.message}{where}"


class InvalidArgument(StatusError):
    http_status, grpc_code = 400, "INVALID_ARGUMENT"


class Unauthenticated(StatusError):
    http_status, grpc_code = 401, "UNAUTHENTICATED"


class PermissionDenied(StatusError):
    http_status, grpc_code = 403, "PERMISSION_DENIED"


class NotFound(StatusError):
    http_status, grpc_code = 404, "NOT_FOUND"


class Conflict(StatusError):
    http_status, grpc_code = 409, "ALREADY_EXISTS"


class ResourceExhausted(StatusError):
    http_status, grpc_code = 429, "RESOURCE_EXHAUSTED"


class PayloadTooLarge(ResourceExhausted):
    http_status, grpc_code = 413, "RESOURCE_EXHAUSTED"


class Overloaded(ResourceExhausted):
    http_status, grpc_code = 429, "RESOURCE_EXHAUSTED"


class Cancelled(StatusError):
    http_status, grpc_code = 499, "CANCELLED"


class DeadlineExceeded(StatusError):
    http_status, grpc_code = 504, "DEADLINE_EXCEEDED"


class ReadTimeout(TransportError, DeadlineExceeded):
    """The client-side deadline elapsed before the server answered (REST; a gRPC call's own deadline
    surfaces as DEADLINE_EXCEEDED). ``except DeadlineExceeded`` catches both."""


class Unavailable(StatusError):
    http_status, grpc_code = 503, "UNAVAILABLE"


class Unimplemented(StatusError):
    http_status, grpc_code = 501, "UNIMPLEMENTED"


class RequestError(StatusError):
    http_status, grpc_code = 400, "FAILED_PRECONDITION"


class InternalError(StatusError):
    http_status, grpc_code = 500, "INTERNAL"


@dataclass(frozen=True)
class _Row:
    error: type[StatusError]
    http: tuple[int, ...]
    grpc: tuple[str, ...]


#: THE mapping. HTTP statuses and gRPC codes -> exception class. Each status/code appears once.
STATUS_TABLE: tuple[_Row, ...] = (
    _Row(InvalidArgument, (400, 415, 422), ("INVALID_ARGUMENT", "FAILED_PRECONDITION", "OUT_OF_RANGE")),
    _Row(Unauthenticated, (401,), ("UNAUTHENTICATED",)),
    _Row(PermissionDenied, (403,), ("PERMISSION_DENIED",)),
    _Row(NotFound, (404,), ("NOT_FOUND",)),
    _Row(Conflict, (409,), ("ALREADY_EXISTS", "ABORTED")),
    _Row(PayloadTooLarge, (413,), ()),
    _Row(Overloaded, (429,), ()),
    _Row(ResourceExhausted, (), ("RESOURCE_EXHAUSTED",)),
    _Row(Cancelled, (499,), ("CANCELLED",)),
    _Row(DeadlineExceeded, (408, 504), ("DEADLINE_EXCEEDED",)),
    _Row(Unavailable, (502, 503), ("UNAVAILABLE",)),
    _Row(Unimplemented, (405, 501), ("UNIMPLEMENTED",)),
    _Row(InternalError, (500,), ("INTERNAL", "UNKNOWN", "DATA_LOSS")),
)

_BY_HTTP: dict[int, type[StatusError]] = {s: row.error for row in STATUS_TABLE for s in row.http}
_BY_GRPC: dict[str, type[StatusError]] = {c: row.error for row in STATUS_TABLE for c in row.grpc}

#: every non-OK gRPC status code name (kept here so the table test does not need grpc's enum)
GRPC_CODE_NAMES: tuple[str, ...] = (
    "CANCELLED", "UNKNOWN", "INVALID_ARGUMENT", "DEADLINE_EXCEEDED", "NOT_FOUND", "ALREADY_EXISTS",
    "PERMISSION_DENIED", "RESOURCE_EXHAUSTED", "FAILED_PRECONDITION", "ABORTED", "OUT_OF_RANGE",
    "UNIMPLEMENTED", "INTERNAL", "UNAVAILABLE", "DATA_LOSS", "UNAUTHENTICATED",
)  # fmt: skip

# the HTTP status the service's REST side uses for each gRPC code (to fill StatusError.status)
_HTTP_FOR_GRPC: dict[str, int] = {
    "CANCELLED": 499, "UNKNOWN": 500, "INVALID_ARGUMENT": 400, "DEADLINE_EXCEEDED": 504,
    "NOT_FOUND": 404, "ALREADY_EXISTS": 409, "PERMISSION_DENIED": 403, "RESOURCE_EXHAUSTED": 429,
    "FAILED_PRECONDITION": 400, "ABORTED": 409, "OUT_OF_RANGE": 400, "UNIMPLEMENTED": 501,
    "INTERNAL": 500, "UNAVAILABLE": 503, "DATA_LOSS": 500, "UNAUTHENTICATED": 401,
}  # fmt: skip


def error_class_for_http(status: int) -> type[StatusError]:
    """Exception class for an HTTP error status (>= 400)."""
    if status in _BY_HTTP:
        return _BY_HTTP[status]
    return RequestError if 400 <= status < 500 else InternalError


_TOO_LARGE_REASONS = frozenset({"too_large", "image_too_large", "too_many_detections"})


def error_class_for_grpc(
    code: str, metadata: Mapping[str, str] | None = None, reason: str | None = None
) -> type[StatusError]:
    """Exception class for a gRPC status code name; ``metadata``/``reason`` disambiguate
    RESOURCE_EXHAUSTED (queue full -> Overloaded, size limit -> PayloadTooLarge)."""
    cls = _BY_GRPC.get(code, InternalError)
    if cls is ResourceExhausted:
        metadata = metadata or {}
        reason = reason or metadata.get("crt6d-reason", "")
        if reason in _TOO_LARGE_REASONS:
            return PayloadTooLarge
        if reason == "queue_full" or "retry-after" in metadata:
            return Overloaded
    return cls


def parse_retry_after(value: str | None) -> float | None:
    """Seconds from a Retry-After value (delta-seconds; an HTTP date is converted to a delta)."""
    if value is None or str(value).strip() == "":
        return None
    value = str(value).strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    from email.utils import parsedate_to_datetime
    from datetime import datetime, timezone

    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return max(0.0, (when - datetime.now(timezone.utc)).total_seconds())


def error_for_http(
    status: int, body: Any = None, headers: Mapping[str, str] | None = None
) -> StatusError:
    """Build the exception for an HTTP error response.

    ``body`` is the decoded JSON body (the service answers ``{"error": {"code", "message", "field"}}``;
    FastAPI's ``{"detail": ...}`` is understood too) or raw text.
    """
    headers = {k.lower(): v for k, v in (headers or {}).items()}
    message, field, code = _message_from_body(body)
    err = body.get("error") if isinstance(body, Mapping) else None
    err = err if isinstance(err, Mapping) else {}
    retry_after = parse_retry_after(headers.get("retry-after"))
    if retry_after is None and err.get("retry_after_s") is not None:
        retry_after = parse_retry_after(str(err["retry_after_s"]))
    if not message:
        try:
            message = http.HTTPStatus(status).phrase
        except ValueError:
            message = f"HTTP {status}"
    cls = error_class_for_http(status)
    details = body if isinstance(body, Mapping) else ({"body": body} if body else {})
    return cls(
        message,
        status=status,
        code=code or cls.grpc_code,
        field=field,
        retry_after=retry_after,
        reason=err.get("reason") or None,
        details=details,
    )


def error_for_grpc(code: str, message: str, metadata: Mapping[str, str] | None = None) -> StatusError:
    """Build the exception for a gRPC error (code name, details string, trailing metadata)."""
    metadata = dict(metadata or {})
    cls = error_class_for_grpc(code, metadata)
    status = cls.http_status if cls in (PayloadTooLarge, Overloaded) else _HTTP_FOR_GRPC.get(code, 500)
    return cls(
        message or code,
        status=status,
        code=code,
        field=metadata.get("crt6d-field") or None,
        retry_after=parse_retry_after(metadata.get("retry-after")),
        reason=metadata.get("crt6d-reason") or None,
        details=metadata,
    )


def error_for_stream(
    code: str, message: str, *, http_status: int = 0, field: str = "", reason: str = "",
    retry_after_s: float = 0.0,
) -> StatusError:
    """Build the exception for a stream's in-band ``crt6d.v1.Error``."""
    cls = error_class_for_grpc(code, None, reason or None)
    return cls(
        message or code,
        status=http_status or (cls.http_status if cls in (PayloadTooLarge, Overloaded)
                               else _HTTP_FOR_GRPC.get(code, 500)),
        code=code,
        field=field or None,
        retry_after=retry_after_s if retry_after_s > 0 else None,
        reason=reason or None,
    )


def _message_from_body(body: Any) -> tuple[str, str | None, str | None]:
    """(message, field, code) from the service's error body or FastAPI's validation body."""
    if isinstance(body, str):
        return body.strip()[:500], None, None
    if not isinstance(body, Mapping):
        return "", None, None
    err = body.get("error")
    if isinstance(err, Mapping):
        field = err.get("field")
        return str(err.get("message", "")), (str(field) if field else None), err.get("code")
    if isinstance(err, str):
        return err, body.get("field"), body.get("code")
    detail = body.get("detail")
    if isinstance(detail, str):
        return detail, body.get("field"), None
    if isinstance(detail, list) and detail and isinstance(detail[0], Mapping):
        # FastAPI / pydantic validation error: [{"loc": ["body", "detections", 0, "bbox"], "msg": ...}]
        first = detail[0]
        loc = [str(p) for p in first.get("loc", []) if p != "body"]
        field = ".".join(loc).replace(".[", "[") if loc else None
        return str(first.get("msg", "invalid request")), field, None
    if isinstance(body.get("message"), str):
        return body["message"], body.get("field"), body.get("code")
    return "", None, None
