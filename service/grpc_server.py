"""gRPC transport (grpc.aio): ``crt6d.v1.PoseEstimator`` + ``grpc.health.v1.Health`` + server reflection.

A thin converter: :func:`request_from_proto` / :func:`result_to_proto` and :class:`PoseService` do the
work. Unary errors abort with the status of the one error table; trailing metadata carries
``crt6d-field``, ``crt6d-reason`` and (queue full) ``retry-after`` seconds. ``StreamEstimate`` runs up
to ``stream_max_inflight`` frames of a stream at once (they batch with each other and with other
clients), answers strictly in frame order, and reports a bad frame in-band (``Error``) without ending
the stream.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from crt6d.proto.crt6d.v1 import pose_pb2, pose_service_pb2, pose_service_pb2_grpc
from crt6d.service.core import PoseService
from crt6d.service.errors import QueueFull, ServiceError, mapping_for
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
            obj_id=p.obj_id, bbox=p.bbox, r=p.R, t=p.t, score=p.score, iterations_run=p.iterations_run
        )
        for step in p.trace or ():
            kp = [v for xy in step.keypoints for v in xy] if step.keypoints is not None else []
            pose.trace.add(iteration=step.iteration, r=step.R, t=step.t, keypoints=kp)
    return out


def error_to_proto(exc: BaseException) -> pose_pb2.Error:
    m = mapping_for(exc)
    return pose_pb2.Error(
        code=m.code_name,
        http_status=m.http_status,
        message=getattr(exc, "message", None) or f"internal error: {type(exc).__name__}",
        field=getattr(exc, "field", ""),
        reason=m.reason,
        retry_after_s=exc.retry_after_s if isinstance(exc, QueueFull) else 0.0,
    )


def _trailing_metadata(exc: ServiceError) -> tuple[tuple[str, str], ...]:
    md = [("crt6d-reason", mapping_for(exc).reason)]
    if exc.field:
        md.append(("crt6d-field", exc.field))
    if isinstance(exc, QueueFull):
        md.append(("retry-after", str(max(1, math.ceil(exc.retry_after_s)))))
    return tuple(md)


# ---------------------------------------------------------------------------------------------- servicer
class PoseEstimatorServicer(pose_service_pb2_grpc.PoseEstimatorServicer):
    def __init__(self, service: PoseService) -> None:
        self.service = service

    async def Estimate(self, request, context):
        try:
            req = request_from_proto(request, context.time_remaining())
            result = await self.service.estimate(req, "grpc")
        except ServiceError as exc:
            await context.abort(mapping_for(exc).grpc_code, exc.message, trailing_metadata=_trailing_metadata(exc))
        return result_to_proto(result)

    async def _frame(self, msg: pose_pb2.EstimateRequest, context) -> pose_pb2.StreamEstimateResponse:
        try:
            result = await self.service.estimate(request_from_proto(msg, context.time_remaining()), "grpc_stream")
            return pose_pb2.StreamEstimateResponse(
                frame_id=msg.frame_id, request_id=msg.request_id, response=result_to_proto(result)
            )
        except Exception as exc:  # in-band: one bad frame must not end the stream
            if not isinstance(exc, ServiceError):
                log.exception("stream frame %d failed", msg.frame_id)
            return pose_pb2.StreamEstimateResponse(
                frame_id=msg.frame_id, request_id=msg.request_id, error=error_to_proto(exc)
            )

    async def StreamEstimate(self, request_iterator, context):
        pending: asyncio.Queue = asyncio.Queue(maxsize=self.service.config.stream_max_inflight)
        tasks: list[asyncio.Task] = []

        async def read() -> None:
            try:
                async for msg in request_iterator:
                    task = asyncio.ensure_future(self._frame(msg, context))
                    tasks.append(task)
                    await pending.put(task)
            finally:
                await pending.put(None)

        reader = asyncio.ensure_future(read())
        try:
            while True:
                task = await pending.get()
                if task is None:
                    break
                yield await task
            await reader  # surfaces a broken request stream
        finally:
            reader.cancel()
            for task in tasks:
                task.cancel()

    async def ListObjects(self, request, context):
        out = pose_pb2.ListObjectsResponse(model=model_info_to_proto(self.service.model_info))
        for o in self.service.list_objects():
            out.objects.add(**dataclasses.asdict(o))
        return out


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


def build_grpc_server(service: PoseService, *, host: str = "0.0.0.0", port: int = 50051) -> GrpcServer:
    """PoseEstimator + Health + reflection on ``host:port`` (0 = a free port). Call ``await start()``."""
    max_msg = service.config.grpc_max_message_bytes
    server = grpc.aio.server(
        options=[("grpc.max_receive_message_length", max_msg), ("grpc.max_send_message_length", max_msg)]
    )
    pose_service_pb2_grpc.add_PoseEstimatorServicer_to_server(PoseEstimatorServicer(service), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME), server
    )
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise OSError(f"could not bind gRPC to {host}:{port}")

    def on_readiness(serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            asyncio.ensure_future(health_servicer.set(name, status))

    service.add_readiness_listener(on_readiness)
    return GrpcServer(server=server, port=bound, health=health_servicer)
