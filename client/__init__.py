"""Python client of the CRT-6D pose service: REST (httpx) and gRPC (grpcio), sync and asyncio.

All four clients take and return the same typed objects (:mod:`crt6d.client.types`), share the
timeout / retry / TLS configuration (:mod:`crt6d.client._config`) and raise the same exceptions
(:mod:`crt6d.client._exceptions`)::

    from crt6d.client import connect, EstimateRequest, Camera, Detection, load_image

    with connect("http://localhost:8080") as client:        # or "grpc://localhost:50051"
        resp = client.estimate(EstimateRequest(
            image=load_image("frame.png"),
            camera=Camera.from_intrinsics(572.4, 573.6, 325.3, 242.0),
            detections=[Detection(obj_id=1, bbox=(100, 120, 80, 90))],
        ))
        for pose in resp.poses:
            print(pose.obj_id, pose.R, pose.t)

This package imports without torch (base install only).
"""

from __future__ import annotations

from typing import Any

from ._config import NO_RETRY, RetryPolicy, Timeout, TLSConfig
from ._exceptions import (
    Cancelled,
    Conflict,
    ConnectError,
    CRT6DError,
    DeadlineExceeded,
    InternalError,
    InvalidArgument,
    NotFound,
    Overloaded,
    PayloadTooLarge,
    PermissionDenied,
    ProtocolError,
    ReadTimeout,
    RequestError,
    ResourceExhausted,
    StatusError,
    TransportError,
    Unauthenticated,
    Unavailable,
    Unimplemented,
)
from ._rest import AsyncRestClient, RestClient
from .types import (
    Camera,
    Detection,
    EstimateRequest,
    EstimateResponse,
    LostTrack,
    ModelInfo,
    ObjectInfo,
    ObjectList,
    Options,
    PoseResult,
    RejectedPose,
    RigidPose,
    Timing,
    TraceStep,
    image_from_bgr,
    load_image,
)

__all__ = [
    "connect", "connect_async", "RestClient", "AsyncRestClient", "GrpcClient", "AsyncGrpcClient",
    "StreamResult", "Timeout", "RetryPolicy", "TLSConfig", "NO_RETRY",
    "Camera", "Detection", "EstimateRequest", "EstimateResponse", "LostTrack", "ModelInfo", "ObjectInfo",
    "ObjectList", "Options", "PoseResult", "RejectedPose", "RigidPose", "Timing", "TraceStep", "image_from_bgr",
    "load_image",
    "CRT6DError", "TransportError", "ConnectError", "ReadTimeout", "ProtocolError", "StatusError",
    "InvalidArgument", "Unauthenticated", "PermissionDenied", "NotFound", "Conflict",
    "ResourceExhausted", "PayloadTooLarge", "Overloaded", "Cancelled", "DeadlineExceeded",
    "Unavailable", "Unimplemented", "RequestError", "InternalError",
]  # fmt: skip


def __getattr__(name: str) -> Any:
    # the gRPC clients import the generated stubs; load them on first use
    if name in ("GrpcClient", "AsyncGrpcClient", "StreamResult"):
        from . import _grpc

        return getattr(_grpc, name)
    raise AttributeError(f"module 'crt6d.client' has no attribute {name!r}")


def _is_grpc(url: str) -> bool:
    return url.startswith(("grpc://", "grpcs://")) or "://" not in url


def connect(url: str, **kwargs: Any):
    """A sync client for ``url``: ``http(s)://host:port`` -> :class:`RestClient`,
    ``grpc(s)://host:port`` or bare ``host:port`` -> :class:`GrpcClient`. ``kwargs`` go to the client."""
    if _is_grpc(url):
        from ._grpc import GrpcClient

        return GrpcClient(url, **kwargs)
    return RestClient(url, **kwargs)


def connect_async(url: str, **kwargs: Any):
    """The asyncio twin of :func:`connect` (:class:`AsyncRestClient` or :class:`AsyncGrpcClient`)."""
    if _is_grpc(url):
        from ._grpc import AsyncGrpcClient

        return AsyncGrpcClient(url, **kwargs)
    return AsyncRestClient(url, **kwargs)
