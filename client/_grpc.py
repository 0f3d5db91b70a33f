"""gRPC transport (grpcio; grpc.aio for asyncio): :class:`GrpcClient` and :class:`AsyncGrpcClient`.

The converters ``request_to_proto`` / ``response_from_proto`` map the shared typed objects onto the
``crt6d.v1`` messages of ``proto/crt6d/v1/pose.proto``; unary calls go through the same retry loop as
REST. Streams (``StreamEstimate``) are not retried: frames go out in order, results come back in order,
a bad frame yields a :class:`StreamResult` carrying its error and the stream goes on.
"""

from __future__ import annotations

import asyncio
import threading
import time
from dataclasses import dataclass
from typing import AsyncIterable, AsyncIterator, Iterable, Iterator, Mapping, Sequence

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from crt6d.proto.crt6d.v1 import pose_pb2 as pb
from crt6d.proto.crt6d.v1 import pose_service_pb2_grpc as pb_grpc

from ._config import RetryPolicy, Timeout, TLSConfig
from ._exceptions import CRT6DError, ProtocolError, StatusError, error_for_grpc, error_for_stream
from ._retry import acall_with_retry, call_with_retry
from .types import (
    STREAM_MODES,
    EstimateRequest,
    EstimateResponse,
    LostTrack,
    ModelInfo,
    ObjectInfo,
    ObjectList,
    PoseResult,
    RejectedPose,
    Timing,
    TraceStep,
)

__all__ = ["GrpcClient", "AsyncGrpcClient", "StreamResult", "request_to_proto", "response_from_proto"]

MAX_MESSAGE_BYTES = 64 * 1024 * 1024


@dataclass(frozen=True, eq=False)
class StreamResult:
    """One stream result, in the order frames were sent: ``response`` or ``error`` is set.
    ``latency_ms`` is the client-measured time from sending the frame to receiving its result."""

    frame_id: int
    request_id: str
    response: EstimateResponse | None
    error: StatusError | None
    latency_ms: float
    # stream mode "latest": earlier frames the server skipped (unanswered) because this one was newer
    dropped_frame_ids: tuple[int, ...] = ()

    @property
    def ok(self) -> bool:
        return self.error is None


# ------------------------------------------------------------------------------------------ converters
def request_to_proto(req: EstimateRequest, deadline_ms: int | None = None) -> pb.EstimateRequest:
    msg = pb.EstimateRequest(request_id=req.request_id, frame_id=req.frame_id)
    if isinstance(req.image, bytes):
        msg.encoded = req.image
    else:
        h, w, _ = req.image.shape
        msg.raw.CopyFrom(pb.RawImage(width=w, height=h, rgb=req.image.tobytes()))
    msg.camera.k.extend(req.camera.K.ravel().tolist())
    for d in req.detections:
        det = msg.detections.add(obj_id=d.obj_id, bbox=list(d.bbox))
        if d.score is not None:
            det.score = d.score
        if d.initial_pose is not None:
            det.initial_pose.r.extend(d.initial_pose.R.ravel().tolist())
            det.initial_pose.t.extend(d.initial_pose.t.tolist())
    o = req.options
    msg.options.trace = o.trace
    msg.options.trace_keypoints = o.trace_keypoints
    if o.iterations is not None:
        msg.options.iterations = o.iterations
    dl = o.deadline_ms if o.deadline_ms is not None else deadline_ms
    if dl is not None:
        msg.options.deadline_ms = int(dl)
    if o.until is not None:
        msg.options.until = o.until
    for name in ("min_update_deg", "min_update_mm", "min_confidence", "track_min_confidence"):
        if getattr(o, name) is not None:
            setattr(msg.options, name, float(getattr(o, name)))
    msg.options.track = o.track
    return msg


def _model_from_proto(m: pb.ModelInfo) -> ModelInfo:
    return ModelInfo(
        name=m.name, preset=m.preset, input_size=m.input_size, n_refiners=m.n_refiners,
        checkpoint=m.checkpoint, checkpoint_sha256=m.checkpoint_sha256, device=m.device,
        precision=m.precision, random_weights=m.random_weights, confidence=m.confidence,
    )  # fmt: skip


def response_from_proto(msg: pb.EstimateResponse, latency_ms: float = 0.0) -> EstimateResponse:
    try:
        poses = tuple(
            PoseResult(
                obj_id=p.obj_id,
                bbox=tuple(p.bbox),
                R=np.array(p.r),
                t=np.array(p.t),
                score=p.score,
                iterations_run=p.iterations_run,
                trace=tuple(
                    TraceStep(
                        iteration=s.iteration,
                        R=np.array(s.r),
                        t=np.array(s.t),
                        keypoints=np.array(s.keypoints).reshape(-1, 2) if len(s.keypoints) else None,
                        confidence=s.confidence if s.HasField("confidence") else None,
                    )
                    for s in p.trace
                ),
                warnings=tuple(p.warnings),
                confidence=p.confidence if p.HasField("confidence") else None,
                stop_reason=p.stop_reason or "max_iterations",
                detection=p.detection,
                track_id=p.track_id,
            )
            for p in msg.poses
        )
        rejected = tuple(RejectedPose(detection=r.detection, obj_id=r.obj_id, bbox=tuple(r.bbox),
                                      confidence=r.confidence, reason=r.reason) for r in msg.rejected)
    except ValueError as e:
        raise ProtocolError(f"malformed estimate response: {e}") from e
    tm = msg.timing
    return EstimateResponse(
        poses=poses,
        timing=Timing(decode_ms=tm.decode_ms, queue_ms=tm.queue_ms, compute_ms=tm.compute_ms, total_ms=tm.total_ms),
        model=_model_from_proto(msg.model),
        request_id=msg.request_id,
        frame_id=msg.frame_id,
        rejected=rejected,
        lost_tracks=tuple(LostTrack(track_id=x.track_id, obj_id=x.obj_id, reason=x.reason) for x in msg.lost_tracks),
        latency_ms=latency_ms,
    )


def objects_from_proto(msg: pb.ListObjectsResponse) -> ObjectList:
    try:
        objects = tuple(
            ObjectInfo(
                obj_id=o.obj_id, name=o.name, diameter=o.diameter, bbox_min=np.array(o.bbox_min),
                bbox_size=np.array(o.bbox_size), n_keypoints=o.n_keypoints, n_symmetries=o.n_symmetries,
            )  # fmt: skip
            for o in msg.objects
        )
    except ValueError as e:
        raise ProtocolError(f"malformed object list: {e}") from e
    return ObjectList(objects=objects, model=_model_from_proto(msg.model))


def stream_result_from_proto(msg: pb.StreamEstimateResponse, latency_ms: float) -> StreamResult:
    if msg.WhichOneof("result") == "error":
        e = msg.error
        err = error_for_stream(
            e.code or "UNKNOWN", e.message, http_status=e.http_status, field=e.field, reason=e.reason,
            retry_after_s=e.retry_after_s,
        )  # fmt: skip
        return StreamResult(msg.frame_id, msg.request_id, None, err, latency_ms, tuple(msg.dropped_frame_ids))
    return StreamResult(
        msg.frame_id, msg.request_id, response_from_proto(msg.response, latency_ms), None, latency_ms,
        tuple(msg.dropped_frame_ids),
    )


STREAM_MODE_KEY = "crt6d-stream-mode"  # call metadata read by the server


class _SendTimes:
    """Send time per frame id (thread-safe); a result (and the frames it reports dropped) takes theirs out,
    so nothing accumulates over a long stream and latency is per frame whatever the mode."""

    def __init__(self) -> None:
        self._t: dict[int, float] = {}
        self._lock = threading.Lock()

    def sent(self, frame_id: int) -> None:
        with self._lock:
            self._t[frame_id] = time.perf_counter()

    def latency_ms(self, msg: pb.StreamEstimateResponse) -> float:
        now = time.perf_counter()
        with self._lock:
            for f in msg.dropped_frame_ids:
                self._t.pop(f, None)
            t0 = self._t.pop(msg.frame_id, now)
        return (now - t0) * 1000.0


def _stream_metadata(metadata: tuple, mode: str | None) -> tuple:
    if mode is None:
        return metadata
    if mode not in STREAM_MODES:
        raise ValueError(f"stream mode must be one of {STREAM_MODES}, not {mode!r}")
    return tuple(m for m in metadata if m[0] != STREAM_MODE_KEY) + ((STREAM_MODE_KEY, mode),)


# ------------------------------------------------------------------------------------------- plumbing
def _metadata_dict(md: Sequence[tuple[str, str | bytes]] | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in md or ():
        out[k] = v.decode(errors="replace") if isinstance(v, bytes) else str(v)
    return out


def convert_rpc_error(e: grpc.RpcError) -> CRT6DError:
    code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
    details = e.details() if hasattr(e, "details") else str(e)
    md = e.trailing_metadata() if hasattr(e, "trailing_metadata") else None
    return error_for_grpc(code.name if code is not None else "UNKNOWN", details or "", _metadata_dict(md))


def parse_target(server: str) -> tuple[str, bool]:
    """``grpc://host:port`` / ``grpcs://host:port`` / ``host:port`` -> (target, secure)."""
    if server.startswith("grpcs://"):
        return server[len("grpcs://") :].rstrip("/"), True
    if server.startswith("grpc://"):
        return server[len("grpc://") :].rstrip("/"), False
    if "://" in server:
        raise ValueError(f"gRPC server must be host:port, grpc://host:port or grpcs://host:port, got {server!r}")
    return server.rstrip("/"), False


def _channel_args(tls: TLSConfig | None, options: Sequence[tuple[str, object]]) -> list[tuple[str, object]]:
    args: list[tuple[str, object]] = [
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ("grpc.primary_user_agent", "crt6d-client"),
    ]
    if tls is not None:
        args += tls.grpc_options()
    return args + list(options)


# grpc.health.v1 through grpcio-health-checking (a base dependency: it needs only grpcio and protobuf)
HEALTH_SERVING = health_pb2.HealthCheckResponse.SERVING


def _health_check(channel, service: str, timeout: float | None):
    """``Health/Check`` of ``service`` on ``channel`` (sync: the status; asyncio: an awaitable of the response)."""
    return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout)


def _budget(call_timeout, default: Timeout) -> float | None:
    return default.request if call_timeout is _DEFAULT else call_timeout


_DEFAULT = object()


def _deadline_ms(remaining: float | None) -> int | None:
    return None if remaining is None else max(1, int(remaining * 1000))


class _GrpcBase:
    def __init__(self, server: str, timeout, retry: RetryPolicy, tls: TLSConfig | None, metadata, token=None) -> None:
        self.target, secure = parse_target(server)
        self.secure = secure or tls is not None
        self.timeout = Timeout.coerce(timeout)
        self.retry = retry
        self.tls = tls
        self.metadata = tuple((k.lower(), v) for k, v in (metadata or {}).items())
        if token:
            self.metadata = tuple(m for m in self.metadata if m[0] != "authorization") + (
                ("authorization", f"Bearer {token}"),
            )

    def _credentials(self) -> grpc.ChannelCredentials:
        return (self.tls or TLSConfig()).grpc_credentials()


class GrpcClient(_GrpcBase):
    """Synchronous gRPC client::

        with GrpcClient("localhost:50051") as c:
            resp = c.estimate(request)
            for r in c.stream(requests):   # StreamEstimate
                print(r.frame_id, r.latency_ms, r.response.poses if r.ok else r.error)

    ``server`` is ``host:port`` or ``grpc://host:port`` (plaintext) or ``grpcs://host:port`` (TLS; also
    implied by ``tls=``). ``token`` is sent as ``authorization: Bearer <token>`` metadata.
    """

    def __init__(
        self,
        server: str = "localhost:50051",
        *,
        timeout: Timeout | float | None = Timeout(),
        retry: RetryPolicy = RetryPolicy(),
        tls: TLSConfig | None = None,
        metadata: Mapping[str, str] | None = None,
        channel_options: Sequence[tuple[str, object]] = (),
        token: str | None = None,
        sleep=time.sleep,
    ) -> None:
        super().__init__(server, timeout, retry, tls, metadata, token)
        args = _channel_args(tls, channel_options)
        if self.secure:
            self._channel = grpc.secure_channel(self.target, self._credentials(), options=args)
        else:
            self._channel = grpc.insecure_channel(self.target, options=args)
        self._stub = pb_grpc.PoseEstimatorStub(self._channel)
        self._sleep = sleep

    def _call(self, fn, timeout):
        return call_with_retry(fn, self.retry, _budget(timeout, self.timeout), sleep=self._sleep)

    def estimate(self, request: EstimateRequest, *, timeout: float | None | object = _DEFAULT) -> EstimateResponse:
        """Unary ``Estimate``; ``timeout`` (s) bounds the whole call, retries included."""

        def attempt(remaining: float | None) -> EstimateResponse:
            msg = request_to_proto(request, _deadline_ms(remaining))
            t0 = time.perf_counter()
            try:
                out = self._stub.Estimate(msg, timeout=remaining, metadata=self.metadata)
            except grpc.RpcError as e:
                raise convert_rpc_error(e) from None
            return response_from_proto(out, (time.perf_counter() - t0) * 1000.0)

        return self._call(attempt, timeout)

    def list_objects(self, *, timeout: float | None | object = _DEFAULT) -> ObjectList:
        def attempt(remaining: float | None) -> ObjectList:
            try:
                out = self._stub.ListObjects(pb.ListObjectsRequest(), timeout=remaining, metadata=self.metadata)
            except grpc.RpcError as e:
                raise convert_rpc_error(e) from None
            return objects_from_proto(out)

        return self._call(attempt, timeout)

    def ready(self, *, timeout: float = 2.0, service: str = "") -> bool:
        """``grpc.health.v1.Health/Check`` says SERVING (no retries). ``service`` "" = the whole server."""
        try:
            return _health_check(self._channel, service, timeout).status == HEALTH_SERVING
        except grpc.RpcError:
            return False

    def stream(
        self, requests: Iterable[EstimateRequest], *, timeout: float | None = None, mode: str | None = None,
        track: bool = False,
    ) -> Iterator[StreamResult]:
        """``StreamEstimate``: send ``requests`` in order, yield results in order. ``timeout`` bounds
        the whole stream (default: none). Frames without a ``frame_id`` are numbered 1, 2, ... .
        ``mode``: "in_order" (every frame answered) or "latest" (live cameras: while the server is behind,
        only the newest frame is answered and each result lists the frames skipped before it in
        ``dropped_frame_ids``); None = the server's ``--stream-mode``. ``track``: every frame takes part in
        the stream's tracking (``Options.track``): give detections only where objects appear (or are
        re-detected), every frame gets a pose per live track with its ``track_id``, and
        ``response.lost_tracks`` lists the tracks that ended (docs/tracking.md)."""
        times = _SendTimes()
        metadata = _stream_metadata(self.metadata, mode)

        def messages() -> Iterator[pb.EstimateRequest]:
            for i, req in enumerate(requests, start=1):
                msg = request_to_proto(req)
                msg.options.track = msg.options.track or track
                if not msg.frame_id:
                    msg.frame_id = i
                times.sent(msg.frame_id)
                yield msg

        call = self._stub.StreamEstimate(messages(), timeout=timeout, metadata=metadata)
        try:
            for out in call:
                yield stream_result_from_proto(out, times.latency_ms(out))
        except grpc.RpcError as e:
            raise convert_rpc_error(e) from None
        finally:
            call.cancel()

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "GrpcClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncGrpcClient(_GrpcBase):
    """asyncio gRPC client (grpc.aio); the same methods as :class:`GrpcClient`, awaitable, and
    ``stream()`` is an async iterator over an iterable or async iterable of requests."""

    def __init__(
        self,
        server: str = "localhost:50051",
        *,
        timeout: Timeout | float | None = Timeout(),
        retry: RetryPolicy = RetryPolicy(),
        tls: TLSConfig | None = None,
        metadata: Mapping[str, str] | None = None,
        channel_options: Sequence[tuple[str, object]] = (),
        token: str | None = None,
        sleep=None,
    ) -> None:
        super().__init__(server, timeout, retry, tls, metadata, token)
        args = _channel_args(tls, channel_options)
        if self.secure:
            self._channel = grpc.aio.secure_channel(self.target, self._credentials(), options=args)
        else:
            self._channel = grpc.aio.insecure_channel(self.target, options=args)
        self._stub = pb_grpc.PoseEstimatorStub(self._channel)
        self._sleep = sleep

    async def _call(self, fn, timeout):
        kw = {"sleep": self._sleep} if self._sleep is not None else {}
        return await acall_with_retry(fn, self.retry, _budget(timeout, self.timeout), **kw)

    async def estimate(
        self, request: EstimateRequest, *, timeout: float | None | object = _DEFAULT
    ) -> EstimateResponse:
        async def attempt(remaining: float | None) -> EstimateResponse:
            msg = request_to_proto(request, _deadline_ms(remaining))
            t0 = time.perf_counter()
            try:
                out = await self._stub.Estimate(msg, timeout=remaining, metadata=self.metadata)
            except grpc.RpcError as e:
                raise convert_rpc_error(e) from None
            return response_from_proto(out, (time.perf_counter() - t0) * 1000.0)

        return await self._call(attempt, timeout)

    async def list_objects(self, *, timeout: float | None | object = _DEFAULT) -> ObjectList:
        async def attempt(remaining: float | None) -> ObjectList:
            try:
                out = await self._stub.ListObjects(
                    pb.ListObjectsRequest(), timeout=remaining, metadata=self.metadata
                )
            except grpc.RpcError as e:
                raise convert_rpc_error(e) from None
            return objects_from_proto(out)

        return await self._call(attempt, timeout)

    async def ready(self, *, timeout: float = 2.0, service: str = "") -> bool:
        try:
            return (await _health_check(self._channel, service, timeout)).status == HEALTH_SERVING
        except grpc.RpcError:
            return False

    async def stream(
        self,
        requests: Iterable[EstimateRequest] | AsyncIterable[EstimateRequest],
        *,
        timeout: float | None = None,
        mode: str | None = None,
        track: bool = False,
    ) -> AsyncIterator[StreamResult]:
        """``StreamEstimate`` over grpc.aio: a writer task sends frames in order while results are
        read in order. Frames without a ``frame_id`` are numbered 1, 2, ... . ``mode`` and ``track`` as in
        :meth:`GrpcClient.stream`."""
        call = self._stub.StreamEstimate(timeout=timeout, metadata=_stream_metadata(self.metadata, mode))
        times = _SendTimes()

        async def writer() -> None:
            i = 0
            if isinstance(requests, AsyncIterable):
                source = requests
            else:
                async def _gen():
                    for r in requests:
                        yield r

                source = _gen()
            async for req in source:
                i += 1
                msg = request_to_proto(req)
                msg.options.track = msg.options.track or track
                if not msg.frame_id:
                    msg.frame_id = i
                times.sent(msg.frame_id)
                await call.write(msg)
            await call.done_writing()

        task = asyncio.ensure_future(writer())
        try:
            while True:
                try:
                    out = await call.read()
                except grpc.RpcError as e:
                    raise convert_rpc_error(e) from None
                if out is grpc.aio.EOF:
                    break
                yield stream_result_from_proto(out, times.latency_ms(out))
            try:
                await task  # surface errors of the request iterator
            except grpc.RpcError as e:
                raise convert_rpc_error(e) from None
        finally:
            if not task.done():
                task.cancel()
            call.cancel()

    async def close(self) -> None:
        await self._channel.close()

    aclose = close

    async def __aenter__(self) -> "AsyncGrpcClient":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
