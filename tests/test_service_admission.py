"""Admission before work: a request holds its crops' queue slots before its image is decoded, a full queue
refuses without decoding anything, and crops nobody waits for any more (cancelled, disconnected, expired)
give their slots back at once instead of when they reach the head of the queue."""

from __future__ import annotations

import sys
from pathlib import Path as _Path

sys.path.insert(0, str(_Path(__file__).resolve().parent))

import asyncio
import json
import socket
import threading
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")
httpx = pytest.importorskip("httpx")
grpc = pytest.importorskip("grpc")

from test_service import DETS, PNG, GatedEngine, ServerThread, _config, body, metric, to_proto  # noqa: E402

from crt6d.proto.crt6d.v1 import pose_service_pb2_grpc  # noqa: E402
from crt6d.service import core as core_mod  # noqa: E402
from crt6d.service import errors as E  # noqa: E402
from crt6d.service.batcher import Batcher  # noqa: E402
from crt6d.service.schemas import CropJob, CropResult  # noqa: E402


def _job(deadline=None):
    return CropJob(crop=np.zeros((4, 4, 3), np.uint8), obj_idx=0, box=np.zeros(3), K=np.eye(3), n_iter=1,
                   deadline=deadline)


class _Gate:
    def __init__(self):
        self.gate = threading.Event()
        self.entered = threading.Event()
        self.seen: list[int] = []

    def __call__(self, jobs):
        self.entered.set()
        self.gate.wait(10)
        self.seen.extend(id(j) for j in jobs)
        return [CropResult(R=np.eye(3)[None], t=np.zeros((1, 3)), kp2d=None, queue_s=0, compute_s=0,
                           batch_size=len(jobs)) for _ in jobs]


def _wait_until(cond, timeout=10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


# ------------------------------------------------------------------------------------------- batcher level
def test_reservation_holds_and_releases_slots():
    async def run():
        b = Batcher(_Gate(), max_batch_size=1, max_delay_s=0.0, max_queue=4)
        r = b.reserve(3)
        assert b.depth == 3 and b.free == 1
        with pytest.raises(E.QueueFull):
            b.reserve(2)
        r.release()
        r.release()  # idempotent
        assert b.depth == 0
        with b.reserve(4) as r2:
            assert b.free == 0
        assert b.depth == 0 and r2.n == 0

    asyncio.run(run())


def test_cancelled_crops_free_their_slots_at_once_and_never_run():
    async def run():
        rec = _Gate()
        b = Batcher(rec, max_batch_size=1, max_delay_s=0.0, max_queue=3)
        b.start()
        first = b.submit([_job()])
        await asyncio.to_thread(rec.entered.wait, 5)  # the model is busy with `first`
        queued = [_job() for _ in range(3)]
        futs = b.submit(queued)
        assert b.depth == 3
        with pytest.raises(E.QueueFull):
            b.submit([_job()])
        futs[1].cancel()  # queued[0] may already be assembled into the next batch; 1 and 2 are queued
        futs[2].cancel()
        await asyncio.sleep(0)  # done callbacks run on the loop
        assert b.depth == 1 and queued[2].crop is None  # freed before reaching the head; pixels dropped
        more = b.submit([_job(), _job()])  # the freed slots are usable at once
        assert b.depth == 3
        rec.gate.set()
        await asyncio.gather(*first, futs[0], *more)
        b.stop(2)
        return rec.seen, queued

    seen, queued = asyncio.run(run())
    assert id(queued[0]) in seen and id(queued[1]) not in seen and id(queued[2]) not in seen
    assert len(seen) == 4


def test_many_abandoned_crops_compact_the_queue():
    async def run():
        rec = _Gate()
        b = Batcher(rec, max_batch_size=1, max_delay_s=0.0, max_queue=8)
        b.start()
        first = b.submit([_job()])
        await asyncio.to_thread(rec.entered.wait, 5)
        for _ in range(50):
            for f in b.submit([_job() for _ in range(8)]):
                f.cancel()
            await asyncio.sleep(0)
        physical = len(b._queue)
        rec.gate.set()
        await asyncio.gather(*first)
        b.stop(2)
        return physical, b.depth

    physical, depth = asyncio.run(run())
    assert physical <= 100 and depth == 0  # 400 abandoned crops did not pile up


# ------------------------------------------------------------------------------------------- service level
class _CountingDecode:
    def __init__(self):
        self.calls = 0
        self._real = core_mod.decode_image

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self._real(*args, **kwargs)


@pytest.fixture()
def gated3(engine, monkeypatch):
    counter = _CountingDecode()
    monkeypatch.setattr(core_mod, "decode_image", counter)
    g = GatedEngine(engine)
    with ServerThread(_config(max_batch_size=1, max_delay_ms=0, max_queue=3), g) as s:
        s.gated, s.decodes = g, counter
        yield s
        g.gate.set()


@pytest.fixture(scope="module")
def engine():
    from crt6d.model.checkpoint import make_random_checkpoint
    from crt6d.service.engine import load_engine
    import tempfile

    torch.set_num_threads(1)
    path = make_random_checkpoint(_Path(tempfile.mkdtemp()) / "random-cpu.safetensors", preset="cpu")
    return load_engine(path, device="cpu")


def _multipart(dets):
    meta = {k: v for k, v in body(dets=dets).items() if k != "image"}
    return {"files": {"image": ("a.png", PNG, "image/png"), "request": (None, json.dumps(meta), "application/json")}}


def _hold(s) -> threading.Thread:
    """Hold the model on a 1-crop request, then queue a 2-crop one: 2 of the 3 slots are taken."""
    s.gated.entered.clear()
    s.gated.gate.clear()
    held: dict = {}

    def post(key, dets):
        held[key] = httpx.post(f"{s.url}/v1/estimate", json=body(dets=dets), timeout=30)

    threading.Thread(target=post, args=("a", DETS[:1]), daemon=True).start()
    assert s.gated.entered.wait(10)
    th = threading.Thread(target=post, args=("b", DETS[:2]), daemon=True)
    th.start()
    assert _wait_until(lambda: s.service.batcher.depth == 2 and s.decodes.calls == 2)
    th.held = held
    return th


def test_full_queue_refuses_without_decoding(gated3):
    s = gated3
    th = _hold(s)
    before = s.decodes.calls
    assert before == 2
    # 1 slot free: a 2-detection request does not fit (REST JSON, REST multipart, gRPC), a 1-detection one does
    r = httpx.post(f"{s.url}/v1/estimate", json=body(dets=DETS[:2]), timeout=10)
    assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1
    assert r.json()["error"]["reason"] == "queue_full"
    r = httpx.post(f"{s.url}/v1/estimate", **_multipart(DETS[:2]), timeout=10)
    assert r.status_code == 429
    with grpc.insecure_channel(s.target) as ch:
        stub = pose_service_pb2_grpc.PoseEstimatorStub(ch)
        with pytest.raises(grpc.RpcError) as info:
            stub.Estimate(to_proto(body(dets=DETS[:2])), timeout=10)
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert int(dict(info.value.trailing_metadata())["retry-after"]) >= 1
        assert s.decodes.calls == before  # nothing was decoded for the refused requests
        third = stub.Estimate.future(to_proto(body(dets=DETS[:1])), timeout=30)
        assert _wait_until(lambda: s.service.batcher.depth == 3 and s.decodes.calls == before + 1)
        # full: refused before the body is even parsed
        r = httpx.post(f"{s.url}/v1/estimate", json=body(dets=DETS[:1]), timeout=10)
        assert r.status_code == 429
        with pytest.raises(grpc.RpcError) as info:
            stub.Estimate(to_proto(body(dets=DETS[:1])), timeout=10)
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert s.decodes.calls == before + 1
        s.gated.gate.set()
        assert len(third.result().poses) == 1
    th.join(30)
    assert th.held["a"].status_code == 200 and th.held["b"].status_code == 200


def _raw_post(port: int, payload: bytes) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(b"POST /v1/estimate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                 b"Content-Length: " + str(len(payload)).encode() + b"\r\n\r\n" + payload)
    return sock


def test_disconnect_and_cancel_free_slots_at_once(gated3):
    s = gated3
    th = _hold(s)
    b = s.service.batcher
    assert b.depth == 2
    # a REST client that goes away: its crop leaves the queue while the model is still held
    sock = _raw_post(s.runner.http_port, json.dumps(body(dets=DETS[:1])).encode())
    assert _wait_until(lambda: b.depth == 3)
    sock.close()
    assert _wait_until(lambda: b.depth == 2), b.depth
    # a gRPC call that is cancelled
    with grpc.insecure_channel(s.target) as ch:
        stub = pose_service_pb2_grpc.PoseEstimatorStub(ch)
        fut = stub.Estimate.future(to_proto(body(dets=DETS[:1])), timeout=30)
        assert _wait_until(lambda: b.depth == 3)
        fut.cancel()
        assert _wait_until(lambda: b.depth == 2), b.depth
        # a request past its deadline
        with pytest.raises(grpc.RpcError) as info:
            stub.Estimate(to_proto(body(dets=DETS[:1], options={"deadline_ms": 300})), timeout=10)
        assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert b.depth == 2
    ran = s.gated.crops_run
    s.gated.gate.set()
    th.join(30)
    assert th.held["b"].status_code == 200
    assert _wait_until(lambda: s.gated.crops_run == ran + 3)  # a's and b's crops only
    time.sleep(0.2)
    assert s.gated.crops_run == ran + 3 and b.depth == 0


# ---------------------------------------------------------------------------------------- assembled ahead
def test_prepared_batch_gives_the_cores_poses(engine):
    """Engine.prepare (assembly thread) + run_batch equals the inference core's own run, mixed batch."""
    crops = engine.warmup_inputs(3)
    jobs = [CropJob(crop=c.crop, obj_idx=c.obj_idx, box=c.box, K=c.K, n_iter=engine.n_refiners - i % 2,
                    init_R=c.init_R if i != 1 else np.eye(3), init_t=c.init_t if i != 1 else np.array([0, 0, 600.0]),
                    keypoints=i == 2)
            for i, c in enumerate(crops)]
    ref, _ = engine.core.run(jobs)
    prepared = engine.prepare(jobs)
    assert prepared.tensors is not None and len(prepared) == 3
    got, _ = engine.run_batch(prepared)
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
        assert (a.kp2d is None) == (b.kp2d is None)


def test_early_check_expects_the_recent_requests_crop_count(engine):
    """Before a REST body is read its detection count is unknown: the early check asks for as many free
    slots as recent requests brought, so a queue with fewer free slots refuses before reading the body."""
    from crt6d.service.config import ServiceConfig

    svc = core_mod.PoseService(engine, ServiceConfig(max_queue=8, max_batch_size=4, warmup=False))
    held = svc.batcher.reserve(5)  # 3 slots free
    try:
        svc.admit()  # no request seen yet: one crop expected
        for _ in range(40):  # what _run records for 5-detection requests
            svc._crops_per_request += 0.1 * (5 - svc._crops_per_request)
        with pytest.raises(E.QueueFull):
            svc.admit()
        svc.admit(1)
        svc.admit(3)
        with pytest.raises(E.QueueFull):
            svc.admit(4)
    finally:
        held.release()
    svc.admit()


def test_early_retry_on_the_same_connection_waits_for_its_retry_after(gated3):
    """A 429 is immediate; the same connection's next request, sent at once, is held (not answered, body
    unread) instead of being refused again, and is admitted once the queue has room."""
    s = gated3
    th = _hold(s)
    with grpc.insecure_channel(s.target) as ch:
        stub = pose_service_pb2_grpc.PoseEstimatorStub(ch)
        third = stub.Estimate.future(to_proto(body(dets=DETS[:1])), timeout=30)
        assert _wait_until(lambda: s.service.batcher.depth == 3)  # full
        with httpx.Client(base_url=s.url, timeout=30) as other:
            assert other.post("/v1/estimate", json=body(dets=DETS[:1])).status_code == 429
        with httpx.Client(base_url=s.url, timeout=30) as c:
            assert c.post("/v1/estimate", json=body(dets=DETS[:1])).status_code == 429  # at once
            decodes = s.decodes.calls
            out: dict = {}
            retry = threading.Thread(target=lambda: out.update(r=c.post("/v1/estimate", json=body(dets=DETS[:1]))))
            retry.start()
            retry.join(0.3)
            assert retry.is_alive() and s.decodes.calls == decodes  # held, nothing read or decoded
            s.gated.gate.set()  # the queue drains while the retry waits
            retry.join(30)
            assert out["r"].status_code == 200, out["r"].text
        assert len(third.result().poses) == 1
    th.join(30)


# ------------------------------------------------------------------------------ gRPC's own retry policy
SERVICE_CONFIG = _Path(__file__).resolve().parents[1] / "deploy" / "grpc-service-config.json"


def _rejected(s, reason: str) -> float:
    return metric(s.service.metrics.render().decode(), "crt6d_rejected_requests_total", reason=reason)


def _retrying_channel(target: str):
    """A plain grpcio channel with the shipped service config: grpc itself retries, not our client."""
    return grpc.insecure_channel(target, options=[
        ("grpc.service_config", SERVICE_CONFIG.read_text()), ("grpc.enable_retries", 1),
        ("grpc.per_rpc_retry_buffer_size", 4 * 1024 * 1024),
    ])


def test_grpc_retry_policy_waits_for_the_pushback_then_succeeds(gated3):
    """A full queue answers RESOURCE_EXHAUSTED with ``grpc-retry-pushback-ms`` (= ``retry-after``); a channel
    with the shipped retryPolicy retries the call by itself no sooner than that, and the retry is served."""
    s = gated3
    th = _hold(s)  # 2 of 3 slots taken, the model held: a 2-crop request does not fit
    with grpc.insecure_channel(s.target) as ch:  # without retries: read the pushback the server sends
        with pytest.raises(grpc.RpcError) as info:
            pose_service_pb2_grpc.PoseEstimatorStub(ch).Estimate(to_proto(body(dets=DETS[:2])), timeout=10)
    md = dict(info.value.trailing_metadata())
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    pushback_ms = int(md["grpc-retry-pushback-ms"])
    assert pushback_ms == 1000 * int(md["retry-after"]) and pushback_ms >= 1000
    before = _rejected(s, "queue_full")
    with _retrying_channel(s.target) as ch:
        stub = pose_service_pb2_grpc.PoseEstimatorStub(ch)
        t0 = time.monotonic()
        call = stub.Estimate.future(to_proto(body(dets=DETS[:2])), timeout=30)
        assert _wait_until(lambda: _rejected(s, "queue_full") == before + 1)  # the first attempt was refused
        s.gated.gate.set()  # the queue drains while grpc waits out the pushback
        resp = call.result()
        elapsed = time.monotonic() - t0
    print(f"\n[retry] pushback {pushback_ms} ms, refused then served after {elapsed * 1000:.0f} ms")
    assert len(resp.poses) == 2
    assert _rejected(s, "queue_full") == before + 1  # one refusal, then the retry was served
    assert elapsed >= pushback_ms / 1000
    th.join(30)


def test_grpc_retry_policy_does_not_retry_a_request_too_large(gated3):
    """Other RESOURCE_EXHAUSTED answers (too large) carry pushback -1: the retry policy gives up at once."""
    s = gated3
    before = _rejected(s, "too_many_detections")
    with _retrying_channel(s.target) as ch:
        with pytest.raises(grpc.RpcError) as info:
            pose_service_pb2_grpc.PoseEstimatorStub(ch).Estimate(to_proto(body(dets=DETS[:1] * 9)), timeout=10)
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert dict(info.value.trailing_metadata())["grpc-retry-pushback-ms"] == "-1"
    time.sleep(1.0)  # initialBackoff is 0.2 s: a retry would have arrived by now
    assert _rejected(s, "too_many_detections") == before + 1
