"""gRPC StreamEstimate: the in-flight window is exactly ``stream_max_inflight``, memory does not grow with
the length of a stream, and the ``latest`` mode (live cameras) answers the newest frame and reports the
frames it skipped. The servicer runs directly over a stand-in service (no model, no sockets)."""

from __future__ import annotations

import asyncio
import gc

import pytest

pytest.importorskip("grpc")

from crt6d.proto.crt6d.v1 import pose_pb2  # noqa: E402
from crt6d.service.config import ServiceConfig  # noqa: E402
from crt6d.service.errors import InvalidArgument  # noqa: E402
from crt6d.service.grpc_server import PoseEstimatorServicer  # noqa: E402
from crt6d.service.schemas import EstimateResult, ModelInfo, Timing  # noqa: E402

INFO = ModelInfo(name="crt6d", preset="cpu", input_size=64, n_refiners=1, checkpoint="x", checkpoint_sha256="0",
                 device="cpu", precision="fp32", random_weights=True)


class FakeService:
    def __init__(self, **cfg) -> None:
        self.config = ServiceConfig(device="cpu", **cfg)
        self.gate = asyncio.Event()
        self.gate.set()
        self.running = 0
        self.max_running = 0
        self.started: list[int] = []

    async def estimate(self, req, transport):
        self.running += 1
        self.max_running = max(self.max_running, self.running)
        self.started.append(req.frame_id)
        try:
            await self.gate.wait()
            await asyncio.sleep(0)
        finally:
            self.running -= 1
        return EstimateResult(poses=[], timing=Timing(0, 0, 0, 0), model=INFO, frame_id=req.frame_id)


class FakeContext:
    def __init__(self, metadata=()) -> None:
        self.metadata = tuple(metadata)

    def invocation_metadata(self):
        return self.metadata

    def time_remaining(self):
        return None


def _frame(i: int) -> pose_pb2.EstimateRequest:
    msg = pose_pb2.EstimateRequest(encoded=b"x", frame_id=i)
    msg.camera.fx = 500
    return msg


async def _frames(ids, sent: asyncio.Event | None = None):
    for i in ids:
        yield _frame(i)
        await asyncio.sleep(0)
    if sent is not None:
        sent.set()


def test_window_is_exactly_stream_max_inflight():
    async def run():
        svc = FakeService(stream_max_inflight=3)
        svc.gate.clear()
        out = []

        async def consume():
            async for r in PoseEstimatorServicer(svc).StreamEstimate(_frames(range(10)), FakeContext()):
                out.append(r.frame_id)

        task = asyncio.ensure_future(consume())
        for _ in range(200):
            await asyncio.sleep(0)
        held = (svc.running, len(svc.started))
        svc.gate.set()
        await asyncio.wait_for(task, 10)
        return held, svc.max_running, out

    held, max_running, out = asyncio.run(run())
    assert held == (3, 3)  # 3 frames admitted while the model is behind, not 5
    assert max_running == 3
    assert out == list(range(10))


def _tasks() -> int:
    gc.collect()
    return sum(type(o) is asyncio.Task for o in gc.get_objects())


def test_no_growth_with_stream_length():
    async def run():
        svc = FakeService(stream_max_inflight=4)
        counts = {}
        n = 0
        async for r in PoseEstimatorServicer(svc).StreamEstimate(_frames(range(2000)), FakeContext()):
            assert r.frame_id == n
            n += 1
            if n in (100, 1990):
                counts[n] = _tasks()
        return n, counts

    n, counts = asyncio.run(run())
    assert n == 2000
    assert counts[1990] <= counts[100] + 2, counts  # no finished frame's task is kept


@pytest.mark.parametrize("how", ["config", "metadata"])
def test_latest_mode_answers_the_newest_frame_and_reports_the_dropped(how):
    async def run():
        if how == "config":
            svc, ctx = FakeService(stream_max_inflight=1, stream_mode="latest"), FakeContext()
        else:
            svc, ctx = FakeService(stream_max_inflight=1), FakeContext([("crt6d-stream-mode", "latest")])
        svc.gate.clear()
        sent = asyncio.Event()
        out = []

        async def consume():
            async for r in PoseEstimatorServicer(svc).StreamEstimate(_frames(range(1, 6), sent), ctx):
                out.append((r.frame_id, list(r.dropped_frame_ids)))

        task = asyncio.ensure_future(consume())
        await asyncio.wait_for(sent.wait(), 5)  # all 5 frames arrived while frame 1 holds the model
        for _ in range(20):
            await asyncio.sleep(0)
        svc.gate.set()
        await asyncio.wait_for(task, 10)
        return out, svc.started

    out, started = asyncio.run(run())
    assert out == [(1, []), (5, [2, 3, 4])]
    assert started == [1, 5]  # the skipped frames never reached the model


def test_in_order_mode_answers_every_frame_when_behind():
    async def run():
        svc = FakeService(stream_max_inflight=1)
        svc.gate.clear()
        sent = asyncio.Event()
        out = []

        async def consume():
            async for r in PoseEstimatorServicer(svc).StreamEstimate(_frames(range(1, 6), sent), FakeContext()):
                out.append((r.frame_id, list(r.dropped_frame_ids)))

        task = asyncio.ensure_future(consume())
        for _ in range(50):
            await asyncio.sleep(0)
        svc.gate.set()
        await asyncio.wait_for(task, 10)
        return out

    assert asyncio.run(run()) == [(i, []) for i in range(1, 6)]


def test_unknown_stream_mode_is_invalid_argument():
    async def run():
        svc = FakeService()
        gen = PoseEstimatorServicer(svc).StreamEstimate(_frames([1]), FakeContext([("crt6d-stream-mode", "fast")]))
        with pytest.raises(InvalidArgument) as info:
            await gen.__anext__()
        return info.value

    assert asyncio.run(run()).field == "crt6d-stream-mode"
