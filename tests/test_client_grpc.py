"""gRPC client logic against a minimal grpc.aio server implementing the generated servicer: retries on
UNAVAILABLE and queue-full RESOURCE_EXHAUSTED (retry-after metadata), error mapping with the field, the
deadline, and StreamEstimate ordering with an in-band error."""

from __future__ import annotations

import asyncio
import threading
import time

import grpc
import numpy as np
import pytest

from crt6d.client import (
    AsyncGrpcClient,
    Camera,
    DeadlineExceeded,
    Detection,
    EstimateRequest,
    GrpcClient,
    InvalidArgument,
    NotFound,
    Options,
    Overloaded,
    RetryPolicy,
    RigidPose,
    Unavailable,
    connect,
)
from crt6d.client._grpc import parse_target, request_to_proto
from crt6d.proto.crt6d.v1 import pose_pb2 as pb
from crt6d.proto.crt6d.v1 import pose_service_pb2_grpc as pb_grpc

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def _req(obj_id: int = 1, **kw) -> EstimateRequest:
    return EstimateRequest(image=b"img", camera=Camera(K), detections=(Detection(obj_id, (1, 2, 30, 40)),), **kw)


def _response(msg: pb.EstimateRequest) -> pb.EstimateResponse:
    out = pb.EstimateResponse(request_id=msg.request_id, frame_id=msg.frame_id)
    for d in msg.detections:
        p = out.poses.add(obj_id=d.obj_id, bbox=d.bbox, r=np.eye(3).ravel().tolist(), t=[0, 0, 500 + d.obj_id],
                          score=d.score if d.HasField("score") else 1.0, iterations_run=3)  # fmt: skip
        if msg.options.trace:
            for i in range(4):
                p.trace.add(iteration=i, r=np.eye(3).ravel().tolist(), t=[0, 0, 500 + i], keypoints=[1, 2, 3, 4])
    out.timing.total_ms = 4.0
    out.model.name = "fake"
    return out


class FakeServicer(pb_grpc.PoseEstimatorServicer):
    def __init__(self) -> None:
        self.script: list[tuple[grpc.StatusCode, str, tuple]] = []
        self.calls: list[tuple[float, pb.EstimateRequest, float | None]] = []
        self.delay = 0.0

    async def Estimate(self, request, context):
        self.calls.append((time.monotonic(), request, context.time_remaining()))
        if self.delay:
            await asyncio.sleep(self.delay)
        if self.script:
            code, message, md = self.script.pop(0)
            await context.abort(code, message, trailing_metadata=md)
        return _response(request)

    async def StreamEstimate(self, request_iterator, context):
        if dict(context.invocation_metadata()).get("crt6d-stream-mode") == "latest":
            # like the server when it is behind: odd frames are skipped and reported with the next one
            async for msg in request_iterator:
                if msg.frame_id % 2 == 0:
                    yield pb.StreamEstimateResponse(frame_id=msg.frame_id, request_id=msg.request_id,
                                                    response=_response(msg), dropped_frame_ids=[msg.frame_id - 1])
            return
        async for msg in request_iterator:
            if any(d.obj_id == 99 for d in msg.detections):
                yield pb.StreamEstimateResponse(
                    frame_id=msg.frame_id, request_id=msg.request_id,
                    error=pb.Error(code="NOT_FOUND", http_status=404, message="unknown obj_id 99",
                                   field="detections[0].obj_id", reason="unknown_object"),
                )  # fmt: skip
                continue
            await asyncio.sleep(0.002 * (msg.frame_id % 3))  # uneven work; order must still hold
            yield pb.StreamEstimateResponse(frame_id=msg.frame_id, request_id=msg.request_id, response=_response(msg))

    async def ListObjects(self, request, context):
        return pb.ListObjectsResponse(objects=[pb.ObjectInfo(obj_id=1, name="ape", diameter=102.0,
                                                             bbox_min=[-1, -2, -3], bbox_size=[2, 4, 6])])  # fmt: skip


@pytest.fixture(scope="module")
def fake_server():
    """The fake server in its own thread and event loop (the sync client blocks the test's thread).
    Stopping polls a flag from inside the loop: grpc.aio's poller does not always wake the loop for
    call_soon_threadsafe callbacks when no RPC is in flight."""
    servicer = FakeServicer()
    started, stop = threading.Event(), threading.Event()
    state: dict = {}

    async def run() -> None:
        server = grpc.aio.server()
        pb_grpc.add_PoseEstimatorServicer_to_server(servicer, server)
        state["port"] = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        started.set()
        while not stop.is_set():
            await asyncio.sleep(0.05)
        await server.stop(0)

    th = threading.Thread(target=lambda: asyncio.run(run()), daemon=True)
    th.start()
    assert started.wait(10)
    yield servicer, f"127.0.0.1:{state['port']}"
    stop.set()
    th.join(10)


@pytest.fixture()
def fake(fake_server):
    servicer, target = fake_server
    servicer.script.clear()
    servicer.calls.clear()
    servicer.delay = 0.0
    return servicer, target


def test_unary_roundtrip_and_deadline_propagation(fake):
    servicer, target = fake
    init = RigidPose(np.eye(3), [1, 2, 300])
    req = EstimateRequest(image=b"img", camera=Camera(K),
                          detections=(Detection(5, (1, 2, 30, 40), score=0.5, initial_pose=init),),
                          options=Options(iterations=2, trace=True, trace_keypoints=True), request_id="abc")  # fmt: skip
    with GrpcClient(f"grpc://{target}") as c:
        resp = c.estimate(req, timeout=5.0)
    _, msg, remaining = servicer.calls[0]
    assert msg.WhichOneof("image") == "encoded" and msg.encoded == b"img"
    assert list(msg.camera.k) == K.ravel().tolist()
    assert msg.options.iterations == 2 and msg.options.trace and msg.options.trace_keypoints
    assert 0 < msg.options.deadline_ms <= 5000
    # the gRPC deadline is set too; gRPC core may round the grpc-timeout header up, so the server can see
    # a few ms more than the client asked for (5.0096 s has been seen)
    assert remaining is not None and 0 < remaining <= 5.1
    assert list(msg.detections[0].initial_pose.t) == [1, 2, 300] and msg.detections[0].score == 0.5
    p = resp.poses[0]
    assert p.obj_id == 5 and p.t[2] == 505 and p.score == 0.5 and p.R.shape == (3, 3)
    assert len(p.trace) == 4 and p.trace[0].keypoints.shape == (2, 2)
    assert resp.request_id == "abc" and resp.timing.total_ms == 4.0 and resp.model.name == "fake"


def test_raw_image_is_sent_as_rgb():
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    msg = request_to_proto(EstimateRequest(image=img, camera=Camera(K), detections=()))
    assert msg.WhichOneof("image") == "raw" and (msg.raw.width, msg.raw.height) == (3, 2)
    assert msg.raw.rgb == img.tobytes()
    assert not msg.options.HasField("deadline_ms") and not msg.options.HasField("iterations")


def test_retry_unavailable_then_ok(fake):
    servicer, target = fake
    servicer.script = [(grpc.StatusCode.UNAVAILABLE, "warming up", ())]
    with GrpcClient(target, retry=RetryPolicy(initial_backoff=0.05, jitter=0.0)) as c:
        resp = c.estimate(_req())
    assert len(resp.poses) == 1 and len(servicer.calls) == 2
    assert servicer.calls[1][0] - servicer.calls[0][0] >= 0.045


def test_retry_queue_full_honours_retry_after(fake):
    servicer, target = fake
    md = (("crt6d-reason", "queue_full"), ("retry-after", "1"))
    servicer.script = [(grpc.StatusCode.RESOURCE_EXHAUSTED, "queue full", md)]
    with GrpcClient(target, retry=RetryPolicy(initial_backoff=0.01)) as c:
        resp = c.estimate(_req(), timeout=10.0)
    assert len(resp.poses) == 1 and len(servicer.calls) == 2
    assert servicer.calls[1][0] - servicer.calls[0][0] >= 0.95


def test_too_large_is_not_retried_and_field_is_reported(fake):
    servicer, target = fake
    servicer.script = [(grpc.StatusCode.RESOURCE_EXHAUSTED, "image too large", (("crt6d-reason", "image_too_large"),)),
                       (grpc.StatusCode.INVALID_ARGUMENT, "detections[0].bbox: empty",
                        (("crt6d-reason", "invalid_bbox"), ("crt6d-field", "detections[0].bbox")))]  # fmt: skip
    with GrpcClient(target) as c:
        from crt6d.client import PayloadTooLarge

        with pytest.raises(PayloadTooLarge) as e1:
            c.estimate(_req())
        with pytest.raises(InvalidArgument) as e2:
            c.estimate(_req())
    assert e1.value.status == 413 and e1.value.code == "RESOURCE_EXHAUSTED"
    assert e2.value.field == "detections[0].bbox" and e2.value.reason == "invalid_bbox" and e2.value.status == 400
    assert len(servicer.calls) == 2


def test_gives_up_within_deadline(fake):
    servicer, target = fake
    md = (("retry-after", "30"),)
    servicer.script = [(grpc.StatusCode.RESOURCE_EXHAUSTED, "queue full", md)] * 3
    t0 = time.monotonic()
    with GrpcClient(target) as c, pytest.raises(Overloaded):
        c.estimate(_req(), timeout=2.0)
    assert time.monotonic() - t0 < 1.5 and len(servicer.calls) == 1
    servicer.script = []
    servicer.delay = 1.0
    with GrpcClient(target) as c, pytest.raises(DeadlineExceeded):
        c.estimate(_req(), timeout=0.2)


def test_unreachable_server_is_unavailable():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with GrpcClient(f"127.0.0.1:{port}", retry=RetryPolicy(max_attempts=2, initial_backoff=0.01)) as c:
        with pytest.raises(Unavailable):
            c.list_objects(timeout=5.0)


def test_sync_stream_in_order_with_inband_error(fake):
    _, target = fake
    reqs = [_req(99 if i == 3 else 1, request_id=f"f{i}") for i in range(1, 9)]
    with GrpcClient(target) as c:
        results = list(c.stream(reqs))
        objs = c.list_objects()
    assert [r.frame_id for r in results] == list(range(1, 9))
    assert [r.request_id for r in results] == [f"f{i}" for i in range(1, 9)]
    bad = results[2]
    assert not bad.ok and isinstance(bad.error, NotFound) and bad.error.field == "detections[0].obj_id"
    assert all(r.ok and len(r.response.poses) == 1 for i, r in enumerate(results) if i != 2)
    assert all(r.latency_ms > 0 for r in results)
    assert objs.objects[0].name == "ape" and np.allclose(objs.objects[0].bbox_size, [2, 4, 6])


def test_async_client_unary_retry_and_stream(fake):
    servicer, target = fake
    servicer.script = [(grpc.StatusCode.UNAVAILABLE, "draining", ())]

    async def frames():
        for i in range(5):
            yield _req(1, frame_id=100 + i)
            await asyncio.sleep(0)

    async def go():
        async with AsyncGrpcClient(f"grpc://{target}", retry=RetryPolicy(initial_backoff=0.01)) as c:
            r = await c.estimate(_req(options=Options(trace=True)))
            o = await c.list_objects()
            s = [x async for x in c.stream(frames())]
            s2 = [x async for x in c.stream([_req(1), _req(99), _req(1)])]
            return r, o, s, s2

    resp, objs, stream, stream2 = asyncio.run(go())
    assert len(resp.poses[0].trace) == 4 and len(servicer.calls) == 2
    assert objs.objects[0].obj_id == 1
    assert [x.frame_id for x in stream] == [100, 101, 102, 103, 104] and all(x.ok for x in stream)
    assert [x.ok for x in stream2] == [True, False, True] and [x.frame_id for x in stream2] == [1, 2, 3]


def test_targets_and_connect():
    assert parse_target("grpc://h:1") == ("h:1", False)
    assert parse_target("grpcs://h:1") == ("h:1", True)
    assert parse_target("h:1") == ("h:1", False)
    with pytest.raises(ValueError):
        parse_target("http://h:1")
    c = connect("grpc://localhost:1")
    assert isinstance(c, GrpcClient)
    c.close()


def test_stream_mode_latest_reports_dropped_frames(fake):
    _, target = fake
    reqs = [_req(1) for _ in range(6)]
    with GrpcClient(target) as c:
        out = list(c.stream(reqs, mode="latest"))
        assert [r.frame_id for r in out] == [2, 4, 6]
        assert [r.dropped_frame_ids for r in out] == [(1,), (3,), (5,)]
        assert all(r.ok and r.latency_ms >= 0 for r in out)
        in_order = list(c.stream(reqs[:3]))
        assert [r.frame_id for r in in_order] == [1, 2, 3] and all(r.dropped_frame_ids == () for r in in_order)
        with pytest.raises(ValueError, match="stream mode"):
            list(c.stream(reqs, mode="newest"))

    async def go():
        async with AsyncGrpcClient(target) as ac:
            return [x async for x in ac.stream(reqs, mode="latest")]

    out = asyncio.run(go())
    assert [r.frame_id for r in out] == [2, 4, 6] and [r.dropped_frame_ids for r in out] == [(1,), (3,), (5,)]
