"""gRPC transport (grpc.aio): ``crt6d.v1.PoseEstimator`` + ``grpc.health.v1.Health`` + server reflection.

A thin converter: :func:`request_from_proto` / :func:`result_to_proto` and :class:`PoseService` do the
work. Unary errors abort with the status of the one error table; trailing metadata carries
``crt6d-field``, ``crt6d-reason`` and (queue full) ``retry-after`` seconds with the same wait as
``grpc-retry-pushback-ms``, which a channel with a ``retryPolicy`` (``deploy/grpc-service-config.json``)
honours by itself (the other RESOURCE_EXHAUSTED rows, a request too large, send ``-1``: do not retry). ``StreamEstimate`` runs up
to ``stream_max_inflight`` frames of a stream at once (they batch with each other and with other
clients), answers strictly in frame order, and reports a bad frame in-band (``Error``) without ending
the stream.

One interceptor (:class:`GuardInterceptor`) wraps every method: bearer token (``authorization``
metadata; ``grpc.health.v1.Health`` stays open for probes), a call id (trailing metadata
``crt6d-request-id``), and the error mapping: a :class:`ServiceError` aborts with its table row,
anything else with INTERNAL and the call id only (the stack goes to the log). The server bounds the
calls it serves at once (``maximum_concurrent_rpcs``; more get RESOURCE_EXHAUSTED) and the message size.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import logging
import math

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from crt6d.proto.crt6d.v1 import pose_pb2, pose_service_pb2, pose_service_pb2_grpc
from crt6d.service.core import PoseService
from crt6d.service.errors import InvalidArgument, QueueFull, ServiceError, Unauthenticated, as_service_error, mapping_for, new_request_id
from crt6d.service.security import TokenAuth, grpc_method_is_open, read_pem
from crt6d.service.tracking import TrackSet
from crt6d.service.schemas import (
    CameraInput,
    DetectionInput,
    EstimateOptions,
    EstimateRequest,
    EstimateResult,
    ImageInput,
    ModelInfo,
    PoseInput,
)

log = logging.getLogger(__name__)

STREAM_MODE_KEY = "crt6d-stream-mode"  # call metadata: a stream's mode (default: the server's stream_mode)
STREAM_MODES = ("in_order", "latest")
RETRY_PUSHBACK_KEY = "grpc-retry-pushback-ms"  # trailing metadata: wait this long before retrying (gRFC A6)
SERVICE_NAME = pose_service_pb2.DESCRIPTOR.services_by_name["PoseEstimator"].full_name  # crt6d.v1.PoseEstimator


# ------------------------------------------------------------------------------------------- converters
def request_from_proto(msg: pose_pb2.EstimateRequest, time_remaining: float | None = None) -> EstimateRequest:
    which = msg.WhichOneof("image")
    if which == "raw":
        image = ImageInput(raw_rgb=bytes(msg.raw.rgb), raw_width=msg.raw.width, raw_height=msg.raw.height)
    else:
        image = ImageInput(encoded=bytes(msg.encoded))
    cam = msg.camera
    camera = None
    if msg.HasField("camera"):
        camera = CameraInput(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, K=list(cam.k) or None)
    detections = [
        DetectionInput(
            obj_id=d.obj_id,
            bbox=list(d.bbox),
            score=d.score if d.HasField("score") else None,
            initial_pose=PoseInput(R=list(d.initial_pose.r), t=list(d.initial_pose.t))
            if d.HasField("initial_pose") else None,
        )
        for d in msg.detections
    ]
    o = msg.options
    options = EstimateOptions(
        iterations=o.iterations if o.HasField("iterations") else None,
        trace=o.trace,
        trace_keypoints=o.trace_keypoints,
        deadline_ms=float(o.deadline_ms) if o.HasField("deadline_ms") else None,
        until=o.until or None,
        min_update_deg=o.min_update_deg if o.HasField("min_update_deg") else None,
        min_update_mm=o.min_update_mm if o.HasField("min_update_mm") else None,
        min_confidence=o.min_confidence if o.HasField("min_confidence") else None,
        track=o.track,
        track_min_confidence=o.track_min_confidence if o.HasField("track_min_confidence") else None,
    )
    return EstimateRequest(
        image=image, camera=camera, detections=detections, options=options,
        request_id=msg.request_id, frame_id=msg.frame_id, transport_deadline_s=time_remaining,
    )


def model_info_to_proto(info: ModelInfo) -> pose_pb2.ModelInfo:
    return pose_pb2.ModelInfo(**dataclasses.asdict(info))


def result_to_proto(result: EstimateResult) -> pose_pb2.EstimateResponse:
    out = pose_pb2.EstimateResponse(
        timing=pose_pb2.Timing(**dataclasses.asdict(result.timing)),
        model=model_info_to_proto(result.model),
        request_id=result.request_id,
        frame_id=result.frame_id,
    )
    for p in result.poses:
        pose = out.poses.add(
            obj_id=p.obj_id, bbox=p.bbox, r=p.R, t=p.t, score=p.score, iterations_run=p.iterations_run,
            warnings=p.warnings or (), stop_reason=p.stop_reason, detection=p.detection,
        )
        if p.confidence is not None:
            pose.confidence = p.confidence
        if p.track_id is not None:
            pose.track_id = p.track_id
        for step in p.trace or ():
            kp = [v for xy in step.keypoints for v in xy] if step.keypoints is not None else []
            ts = pose.trace.add(iteration=step.iteration, r=step.R, t=step.t, keypoints=kp)
            if step.confidence is not None:
                ts.confidence = step.confidence
    for rj in result.rejected:
        out.rejected.add(detection=rj.detection, obj_id=rj.obj_id, bbox=rj.bbox, confidence=rj.confidence,
                         reason=rj.reason)
    for lt in result.lost_tracks or ():
        out.lost_tracks.add(track_id=lt.track_id, obj_id=lt.obj_id, reason=lt.reason)
    return out


def error_to_proto(exc: BaseException, request_id: str = "") -> pose_pb2.Error:
    exc = as_service_error(exc, request_id or new_request_id())
    m = mapping_for(exc)
    return pose_pb2.Error(
        code=m.code_name,
        http_status=m.http_status,
        message=exc.message,
        field=exc.field,
        reason=m.reason,
        retry_after_s=exc.retry_after_s if isinstance(exc, QueueFull) else 0.0,
    )


def _trailing_metadata(exc: ServiceError, request_id: str = "") -> tuple[tuple[str, str], ...]:
    md = [("crt6d-reason", mapping_for(exc).reason)]
    if request_id:
        md.append(("crt6d-request-id", request_id))
    if exc.field:
        md.append(("crt6d-field", exc.field))
    if isinstance(exc, QueueFull):
        seconds = max(1, math.ceil(exc.retry_after_s))
        md.append(("retry-after", str(seconds)))
        md.append((RETRY_PUSHBACK_KEY, str(seconds * 1000)))  # read by grpc's own retry policy (gRFC A6)
    elif mapping_for(exc).grpc_code == grpc.StatusCode.RESOURCE_EXHAUSTED:
        md.append((RETRY_PUSHBACK_KEY, "-1"))  # too large: the same call fails again, a retry policy must not retry
    return tuple(md)


# ---------------------------------------------------------------------------------------------- servicer
class PoseEstimatorServicer(pose_service_pb2_grpc.PoseEstimatorServicer):
    def __init__(self, service: PoseService) -> None:
        self.service = service

    async def Estimate(self, request, context):
        req = request_from_proto(request, context.time_remaining())
        req.call_id = _call_id(context)
        result = await self.service.estimate(req, "grpc")  # errors: GuardInterceptor
        return result_to_proto(result)

    async def _frame(self, msg: pose_pb2.EstimateRequest, context, track=None) -> pose_pb2.StreamEstimateResponse:
        """One frame; ``track``: (TrackSet, FrameTurn) of a tracking frame (the turn passes on however the
        frame ends)."""
        rid = f"{_call_id(context)}-{msg.frame_id}"
        try:
            req = request_from_proto(msg, context.time_remaining())
            req.call_id = rid
            if track is None:
                result = await self.service.estimate(req, "grpc_stream")
            else:
                result = await self.service.estimate(req, "grpc_stream", track=track)
            return pose_pb2.StreamEstimateResponse(
                frame_id=msg.frame_id, request_id=msg.request_id, response=result_to_proto(result)
            )
        except Exception as exc:  # in-band: one bad frame must not end the stream
            if not isinstance(exc, ServiceError):
                log.error("stream frame %d failed (request id %s)", msg.frame_id, rid, exc_info=exc)
            return pose_pb2.StreamEstimateResponse(
                frame_id=msg.frame_id, request_id=msg.request_id, error=error_to_proto(exc, rid)
            )
        finally:
            if track is not None:
                track[1].release()

    def _stream_mode(self, context) -> str:
        mode = self.service.config.stream_mode
        try:
            md = dict(context.invocation_metadata() or ())
        except Exception:  # noqa: BLE001 - a context without metadata
            md = {}
        want = md.get(STREAM_MODE_KEY, mode)
        if want not in STREAM_MODES:
            raise InvalidArgument(f"must be one of {', '.join(STREAM_MODES)}, got {want!r}", field=STREAM_MODE_KEY)
        return want

    async def StreamEstimate(self, request_iterator, context):
        """Exactly ``stream_max_inflight`` frames of the stream are in flight at most (admitted, running or
        answered but not yet written); only frames not yet written are referenced, so memory does not grow
        with the length of the stream. Mode ``in_order`` answers every frame in frame order; ``latest``
        (live cameras) keeps, while the window is full, only the newest waiting frame, answers it and
        reports the frames it replaced in ``dropped_frame_ids``. Frames with ``options.track`` share the
        stream's tracks (``service/tracking.py``), which end with the stream."""
        window = self.service.config.stream_max_inflight
        latest = self._stream_mode(context) == "latest"
        slots = asyncio.Semaphore(window)
        order: collections.deque = collections.deque()  # (task, dropped ids) in frame order
        ready = asyncio.Event()  # order has an entry, or the reader ended
        waiting: list = []  # latest mode: [msg, dropped ids] of the newest frame waiting for a slot
        wake = asyncio.Event()  # latest mode: a frame waits
        taken = asyncio.Event()  # latest mode: the waiting frame was started
        state = {"done": False}
        tracks: list[TrackSet] = []  # the stream's tracks, made by its first tracking frame

        def launch(msg, dropped) -> None:
            track = None
            if msg.options.track:  # turns are taken here, in frame order
                if not tracks:
                    tracks.append(TrackSet.for_service(self.service))
                track = (tracks[0], tracks[0].turn())
            order.append((asyncio.ensure_future(self._frame(msg, context, track)), dropped))
            ready.set()

        async def read_in_order() -> None:
            async for msg in request_iterator:
                await slots.acquire()
                launch(msg, ())

        async def read_latest() -> None:
            async def start_waiting() -> None:
                while True:
                    await wake.wait()
                    await slots.acquire()
                    wake.clear()
                    if not waiting:
                        slots.release()
                        continue
                    msg, dropped = waiting.pop()
                    launch(msg, dropped)
                    taken.set()

            starter = asyncio.ensure_future(start_waiting())
            try:
                async for msg in request_iterator:
                    if waiting:  # the model is behind: the newer frame replaces the waiting one
                        old, dropped = waiting.pop()
                        waiting.append((msg, [*dropped, old.frame_id]))
                    else:
                        waiting.append((msg, []))
                    wake.set()
                while waiting:  # the last frame is answered too
                    taken.clear()
                    await taken.wait()
            finally:
                starter.cancel()

        async def read() -> None:
            try:
                await (read_latest() if latest else read_in_order())
            finally:
                state["done"] = True
                ready.set()

        reader = asyncio.ensure_future(read())
        try:
            while True:
                if not order:
                    if state["done"]:
                        break
                    ready.clear()
                    await ready.wait()
                    continue
                task, dropped = order[0]
                result = await task
                order.popleft()
                if dropped:
                    result.dropped_frame_ids.extend(int(f) for f in dropped)
                del task
                yield result
                slots.release()
            await reader  # surfaces a broken request stream
        finally:
            reader.cancel()
            for task, _ in order:
                task.cancel()
            order.clear()
            for t in tracks:
                t.close()

    async def ListObjects(self, request, context):
        out = pose_pb2.ListObjectsResponse(model=model_info_to_proto(self.service.model_info))
        for o in self.service.list_objects():
            out.objects.add(**dataclasses.asdict(o))
        return out


# ------------------------------------------------------------------------------------------- interceptor
_CALL_IDS: dict[int, str] = {}


def _call_id(context) -> str:
    return _CALL_IDS.get(id(context)) or new_request_id()


class GuardInterceptor(grpc.aio.ServerInterceptor):
    """Token check, call id and the error mapping for every method (see the module docstring)."""

    def __init__(self, auth: TokenAuth | None) -> None:
        self.auth = auth

    async def intercept_service(self, continuation, details):
        handler = await continuation(details)
        if handler is None:
            return None
        method = details.method
        authorised = True
        if self.auth is not None and not grpc_method_is_open(method):
            md = dict(details.invocation_metadata or ())
            authorised = self.auth.check(md.get("authorization"))

        async def enter(context) -> str:
            rid = new_request_id()
            _CALL_IDS[id(context)] = rid
            if not authorised:
                await _abort(context, Unauthenticated(
                    "missing or invalid bearer token (metadata authorization: Bearer <token>)"
                ), rid)
            return rid

        async def fail(context, exc: BaseException, rid: str):
            if isinstance(exc, grpc.aio.AbortError) or isinstance(exc, asyncio.CancelledError):
                raise exc
            err = as_service_error(exc, rid)
            if err is not exc:
                log.error("unhandled error in %s (request id %s)", method, rid, exc_info=exc)
            await _abort(context, err, rid)

        deserialize = _safe_deserializer(handler.request_deserializer)
        if handler.unary_unary is not None:
            inner = handler.unary_unary

            async def unary_unary(request, context):
                rid = await enter(context)
                try:
                    return await inner(_check_message(request), context)
                except BaseException as exc:  # noqa: BLE001 - re-raised or mapped
                    await fail(context, exc, rid)
                finally:
                    _CALL_IDS.pop(id(context), None)

            return grpc.unary_unary_rpc_method_handler(
                unary_unary, request_deserializer=deserialize,
                response_serializer=handler.response_serializer,
            )

        def streaming(inner):
            async def call(request_or_iterator, context):
                rid = await enter(context)
                result = None
                try:
                    if hasattr(request_or_iterator, "__aiter__"):
                        request_or_iterator = _checked_stream(request_or_iterator)
                    else:
                        request_or_iterator = _check_message(request_or_iterator)
                    result = inner(request_or_iterator, context)
                    if hasattr(result, "__aiter__"):
                        async for item in result:
                            yield item
                    else:  # a coroutine (stream-unary)
                        yield await result
                except GeneratorExit:  # the call ended (a client cancel): nothing to send
                    raise
                except BaseException as exc:  # noqa: BLE001 - re-raised or mapped
                    await fail(context, exc, rid)
                finally:
                    _CALL_IDS.pop(id(context), None)
                    if hasattr(result, "aclose"):  # the handler's own cleanup runs now, not when collected
                        await result.aclose()

            return call

        if handler.unary_stream is not None:
            return grpc.unary_stream_rpc_method_handler(
                streaming(handler.unary_stream), request_deserializer=deserialize,
                response_serializer=handler.response_serializer,
            )
        if handler.stream_stream is not None:
            return grpc.stream_stream_rpc_method_handler(
                streaming(handler.stream_stream), request_deserializer=deserialize,
                response_serializer=handler.response_serializer,
            )
        if handler.stream_unary is not None:
            inner_su = handler.stream_unary

            async def stream_unary(request_iterator, context):
                rid = await enter(context)
                try:
                    return await inner_su(_checked_stream(request_iterator), context)
                except BaseException as exc:  # noqa: BLE001
                    await fail(context, exc, rid)
                finally:
                    _CALL_IDS.pop(id(context), None)

            return grpc.stream_unary_rpc_method_handler(
                stream_unary, request_deserializer=deserialize,
                response_serializer=handler.response_serializer,
            )
        return handler


class _BadMessage:
    """What the deserializer hands on for bytes that are not the method's protobuf message."""

    def __init__(self, error: Exception) -> None:
        self.error = error


def _safe_deserializer(deserialize):
    if deserialize is None:
        return None

    def safe(data: bytes):
        try:
            return deserialize(data)
        except Exception as exc:  # noqa: BLE001 - a malformed message is the client's error
            return _BadMessage(exc)

    return safe


def _check_message(message):
    if isinstance(message, _BadMessage):
        raise InvalidArgument("the request is not a valid protobuf message of this method", field="body")
    return message


async def _checked_stream(iterator):
    async for message in iterator:
        yield _check_message(message)


async def _abort(context, err: ServiceError, rid: str) -> None:
    await context.abort(mapping_for(err).grpc_code, err.message, trailing_metadata=_trailing_metadata(err, rid))


# ------------------------------------------------------------------------------------------------ server
@dataclasses.dataclass
class GrpcServer:
    server: grpc.aio.Server
    port: int
    health: health.aio.HealthServicer

    async def start(self) -> None:
        await self.server.start()

    async def stop(self, grace_s: float) -> None:
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace_s)


def server_credentials(config) -> grpc.ServerCredentials | None:
    """TLS (and with ``tls_client_ca`` mutual TLS) credentials from the config; None = plaintext."""
    if config.tls_cert is None:
        return None
    ca = read_pem(config.tls_client_ca)
    return grpc.ssl_server_credentials(
        [(read_pem(config.tls_key), read_pem(config.tls_cert))], root_certificates=ca, require_client_auth=ca is not None
    )


def _ms(seconds: float | None) -> int:
    """A duration setting as grpc core's milliseconds; None (no limit) = INT_MAX, grpc's own "infinite"."""
    return 2**31 - 1 if seconds is None else max(1, min(2**31 - 1, int(round(seconds * 1000))))


def server_options(cfg) -> list[tuple[str, int]]:
    """grpc core channel arguments of the server: message sizes, and the connection limits that keep slow
    or idle clients from holding connections (a connection that does not send the HTTP/2 preface within
    the handshake timeout is closed; one without calls is closed after the idle time; one past its age takes
    no new calls; keepalive pings drop dead peers; connections beyond the cap are closed when accepted)."""
    return [
        ("grpc.max_receive_message_length", cfg.grpc_max_receive_bytes),
        ("grpc.max_send_message_length", cfg.grpc_max_message_bytes),
        ("grpc.max_metadata_size", 16 * 1024),
        ("grpc.server_handshake_timeout_ms", _ms(cfg.grpc_handshake_timeout_s)),
        ("grpc.max_connection_idle_ms", _ms(cfg.grpc_max_connection_idle_s)),
        ("grpc.max_connection_age_ms", _ms(cfg.grpc_max_connection_age_s)),
        ("grpc.max_connection_age_grace_ms", _ms(cfg.grpc_max_connection_age_grace_s)),
        ("grpc.keepalive_time_ms", _ms(cfg.grpc_keepalive_time_s)),
        ("grpc.keepalive_timeout_ms", _ms(cfg.grpc_keepalive_timeout_s)),
        ("grpc.max_allowed_incoming_connections", cfg.grpc_max_connections),
        ("grpc.max_concurrent_streams", cfg.grpc_max_streams_per_connection),
    ]


def build_grpc_server(
    service: PoseService, *, host: str = "0.0.0.0", port: int = 50051, auth: TokenAuth | None = None
) -> GrpcServer:
    """PoseEstimator + Health + reflection on ``host:port`` (0 = a free port). Call ``await start()``.
    TLS and tokens come from ``service.config`` (``auth`` overrides the token file)."""
    cfg = service.config
    if auth is None:
        auth = TokenAuth.from_config(cfg)
    server = grpc.aio.server(
        interceptors=[GuardInterceptor(auth)], options=server_options(cfg),
        maximum_concurrent_rpcs=cfg.grpc_max_concurrent_rpcs,
    )
    pose_service_pb2_grpc.add_PoseEstimatorServicer_to_server(PoseEstimatorServicer(service), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME), server
    )
    creds = server_credentials(cfg)
    address = f"{host}:{port}"
    bound = server.add_insecure_port(address) if creds is None else server.add_secure_port(address, creds)
    if bound == 0:
        raise OSError(f"could not bind gRPC to {host}:{port}")

    def on_readiness(serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            asyncio.ensure_future(health_servicer.set(name, status))

    service.add_readiness_listener(on_readiness)
    return GrpcServer(server=server, port=bound, health=health_servicer)
