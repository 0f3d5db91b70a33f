"""End-to-end tests of the pose service: real servers on loopback (free ports), real clients (httpx, grpc).

The model is a random-weight ``cpu``-preset checkpoint over the procedural object set; the servers run
in-process in a background event-loop thread (``Runner``), except the SIGTERM test, which starts a real
``crt6d serve`` subprocess.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
httpx = pytest.importorskip("httpx")
grpc = pytest.importorskip("grpc")

from grpc_health.v1 import health_pb2, health_pb2_grpc  # noqa: E402
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc  # noqa: E402

from crt6d.proto.crt6d.v1 import pose_pb2, pose_service_pb2_grpc  # noqa: E402
from crt6d.service.config import ServiceConfig  # noqa: E402
from crt6d.service.engine import load_engine  # noqa: E402
from crt6d.service.main import Runner  # noqa: E402

CAM = {"fx": 572.4, "fy": 573.6, "cx": 325.3, "cy": 242.0}
R_TOL, T_TOL = 2e-2, 2e-2  # bf16: rotation entries absolute, translation relative


# ------------------------------------------------------------------------------------------------ fixtures
def _image() -> np.ndarray:
    h, w = 480, 640
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x * 255 // w, y * 255 // h, np.full_like(x, 90)], -1).astype(np.uint8)
    for i, (cx, cy, r) in enumerate([(200, 200, 60), (420, 260, 80), (320, 380, 40)]):
        cv2.circle(img, (cx, cy), r, (40 + 70 * i, 200 - 50 * i, 30 + 60 * i), -1)
    return img


IMAGE = _image()
PNG = cv2.imencode(".png", cv2.cvtColor(IMAGE, cv2.COLOR_RGB2BGR))[1].tobytes()
DETS = [
    {"obj_id": 1, "bbox": [140, 140, 120, 120], "score": 0.9},
    {"obj_id": 2, "bbox": [340, 180, 160, 160]},
    {"obj_id": 3, "bbox": [280, 340, 80, 80]},
]


def body(dets=None, options=None, camera=None, image=PNG) -> dict:
    return {
        "image": base64.b64encode(image).decode(),
        "camera": dict(CAM) if camera is None else camera,
        "detections": DETS if dets is None else dets,
        "options": options or {},
    }


def to_proto(b: dict) -> pose_pb2.EstimateRequest:
    cam = b["camera"]
    msg = pose_pb2.EstimateRequest(encoded=base64.b64decode(b["image"]))
    msg.camera.CopyFrom(pose_pb2.Camera(fx=cam.get("fx", 0), fy=cam.get("fy", 0), cx=cam.get("cx", 0),
                                        cy=cam.get("cy", 0), k=cam.get("K", [])))
    for d in b["detections"]:
        det = msg.detections.add(obj_id=d["obj_id"], bbox=d["bbox"])
        if "score" in d:
            det.score = d["score"]
        if "initial_pose" in d:
            det.initial_pose.r.extend(d["initial_pose"]["R"])
            det.initial_pose.t.extend(d["initial_pose"]["t"])
    o = b.get("options", {})
    if "iterations" in o:
        msg.options.iterations = o["iterations"]
    msg.options.trace = o.get("trace", False)
    msg.options.trace_keypoints = o.get("trace_keypoints", False)
    if "deadline_ms" in o:
        msg.options.deadline_ms = o["deadline_ms"]
    return msg


class ServerThread:
    """A Runner (REST + gRPC over one PoseService) in its own event-loop thread."""

    def __init__(self, config: ServiceConfig, engine) -> None:
        self.runner = Runner(config, engine=engine)
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def __enter__(self) -> "ServerThread":
        self.thread.start()
        asyncio.run_coroutine_threadsafe(self.runner.start(), self.loop).result(120)
        self.url = f"http://127.0.0.1:{self.runner.http_port}"
        self.target = f"127.0.0.1:{self.runner.grpc_port}"
        return self

    def shutdown(self) -> None:
        asyncio.run_coroutine_threadsafe(self.runner.shutdown(), self.loop).result(60)

    def __exit__(self, *exc) -> None:
        if self.runner.service is not None and not self.runner.service.draining:
            self.shutdown()
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)

    @property
    def service(self):
        return self.runner.service


def _config(**kw) -> ServiceConfig:
    base = dict(host="127.0.0.1", http_port=0, grpc_port=0, device="cpu", max_batch_size=16, max_delay_ms=30,
                max_queue=256, max_image_bytes=300_000, max_image_pixels=800 * 800, max_detections=8, grace_s=5)
    base.update(kw)
    return ServiceConfig(**base)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    from crt6d.model.checkpoint import make_random_checkpoint

    torch.set_num_threads(1)
    return make_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random-cpu.safetensors", preset="cpu")


@pytest.fixture(scope="module")
def engine(checkpoint):
    return load_engine(checkpoint, device="cpu")


@pytest.fixture(scope="module")
def server(engine):
    with ServerThread(_config(), engine) as s:
        yield s


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        yield c


@pytest.fixture(scope="module")
def stub(server):
    with grpc.insecure_channel(server.target) as ch:
        yield pose_service_pb2_grpc.PoseEstimatorStub(ch)


def poses_of(resp_json) -> tuple[np.ndarray, np.ndarray]:
    R = np.array([p["R"] for p in resp_json["poses"]])
    t = np.array([p["t"] for p in resp_json["poses"]])
    return R, t


def assert_close(Ra, ta, Rb, tb) -> None:
    assert np.abs(np.asarray(Ra) - np.asarray(Rb)).max() < R_TOL
    assert np.all(np.abs(np.asarray(ta) - np.asarray(tb)) <= T_TOL * np.abs(np.asarray(tb)) + 1e-3)


def metric(text: str, name: str, **labels) -> float:
    total = 0.0
    for line in text.splitlines():
        if not line.startswith(name):
            continue
        m = re.match(rf"^{re.escape(name)}(\{{(.*)\}})? (\S+)$", line)
        if not m:
            continue
        got = dict(re.findall(r'(\w+)="([^"]*)"', m.group(2) or ""))
        if all(got.get(k) == v for k, v in labels.items()):
            total += float(m.group(3))
    return total


# ----------------------------------------------------------------------------------------------- responses
def test_health_objects_docs(http, stub, server, engine):
    assert http.get("/healthz").status_code == 200
    assert http.get("/readyz").json() == {"status": "ready"}
    objs = http.get("/v1/objects").json()
    assert [o["obj_id"] for o in objs["objects"]] == list(engine.objects.obj_ids)
    assert objs["model"]["preset"] == "cpu" and objs["model"]["random_weights"] is True
    listed = stub.ListObjects(pose_pb2.ListObjectsRequest())
    assert [o.obj_id for o in listed.objects] == list(engine.objects.obj_ids)
    assert http.get("/docs").status_code == 200
    spec = http.get("/openapi.json").json()
    content = spec["paths"]["/v1/estimate"]["post"]["requestBody"]["content"]
    assert {"application/json", "multipart/form-data"} <= set(content)
    assert "EstimateBody" in spec["components"]["schemas"]
    metrics = http.get("/metrics").text
    assert "crt6d_model_info{" in metrics and 'preset="cpu"' in metrics


def test_rest_json_multipart_and_grpc_agree(http, stub):
    b = body(options={"trace": True, "trace_keypoints": True})
    r = http.post("/v1/estimate", json=b)
    assert r.status_code == 200, r.text
    js = r.json()
    assert len(js["poses"]) == 3 and set(js["timing"]) == {"decode_ms", "queue_ms", "compute_ms", "total_ms"}
    p0 = js["poses"][0]
    assert p0["obj_id"] == 1 and p0["bbox"] == DETS[0]["bbox"] and p0["score"] == pytest.approx(0.9)
    assert js["poses"][1]["score"] == 1.0
    assert p0["iterations_run"] == 3 and len(p0["trace"]) == 4 and len(p0["R"]) == 9 and len(p0["t"]) == 3
    assert np.array(p0["trace"][2]["keypoints"]).shape == (32, 2)
    assert p0["trace"][-1]["R"] == p0["R"] and js["model"]["input_size"] == 128
    R = np.array(p0["R"]).reshape(3, 3)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-4)

    meta = {k: v for k, v in b.items() if k != "image"}
    m = http.post("/v1/estimate", files={"image": ("x.png", PNG, "image/png")}, data={"request": json.dumps(meta)})
    assert m.status_code == 200, m.text
    g = stub.Estimate(to_proto(b), timeout=30)
    Rj, tj = poses_of(js)
    assert_close(*poses_of(m.json()), Rj, tj)
    assert_close([list(p.r) for p in g.poses], [list(p.t) for p in g.poses], Rj, tj)
    assert len(g.poses[0].trace) == 4 and len(g.poses[0].trace[1].keypoints) == 64
    assert g.model.preset == "cpu" and g.timing.total_ms > 0


def test_iterations_and_refine_only(http):
    full = http.post("/v1/estimate", json=body(options={"trace": True})).json()
    one = http.post("/v1/estimate", json=body(options={"iterations": 1, "trace": True})).json()
    for pf, p1 in zip(full["poses"], one["poses"]):
        assert p1["iterations_run"] == 1 and len(p1["trace"]) == 2
        for k in (0, 1):  # iteration k of a longer run = a run stopped at k
            assert_close([pf["trace"][k]["R"]], [pf["trace"][k]["t"]], [p1["trace"][k]["R"]], [p1["trace"][k]["t"]])
    c, s = np.cos(0.4), np.sin(0.4)
    init = {"R": [c, 0, s, 0, 1, 0, -s, 0, c], "t": [-100.0, -30.0, 700.0]}
    dets = [dict(DETS[0], initial_pose=init), DETS[1]]
    r = http.post("/v1/estimate", json=body(dets=dets, options={"trace": True}))
    assert r.status_code == 200, r.text
    p = r.json()["poses"][0]
    assert np.allclose(p["trace"][0]["R"], init["R"], atol=1e-5)
    assert np.allclose(p["trace"][0]["t"], init["t"], rtol=1e-5)
    zero = http.post("/v1/estimate", json=body(dets=dets, options={"iterations": 0})).json()["poses"][0]
    assert zero["iterations_run"] == 0 and np.allclose(zero["t"], init["t"], rtol=1e-5)
    empty = http.post("/v1/estimate", json=body(dets=[]))
    assert empty.status_code == 200 and empty.json()["poses"] == []


def test_concurrent_clients_are_batched_and_right(http, server):
    n_clients = 16
    rng = np.random.default_rng(0)
    inputs = []
    for i in range(n_clients):
        x, y = rng.uniform(50, 450), rng.uniform(50, 300)
        side = rng.uniform(60, 150)
        inputs.append(body(dets=[{"obj_id": 1 + i % 6, "bbox": [x, y, side, side * 0.8]}]))
    reference = [poses_of(http.post("/v1/estimate", json=b).json()) for b in inputs]  # one at a time
    before = http.get("/metrics").text
    results: list = [None] * n_clients

    def client(i: int) -> None:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            results[i] = [c.post("/v1/estimate", json=inputs[i]) for _ in range(2)]

    threads = [threading.Thread(target=client, args=(i,)) for i in range(n_clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(120)
    for i, rs in enumerate(results):
        for r in rs:
            assert r.status_code == 200, r.text
            assert_close(*poses_of(r.json()), *reference[i])
    after = http.get("/metrics").text
    batches = metric(after, "crt6d_batch_size_count") - metric(before, "crt6d_batch_size_count")
    singles = metric(after, "crt6d_batch_size_bucket", le="1.0") - metric(before, "crt6d_batch_size_bucket", le="1.0")
    crops = metric(after, "crt6d_batch_size_sum") - metric(before, "crt6d_batch_size_sum")
    assert crops == 2 * n_clients
    assert batches < crops and singles < batches, "expected batches larger than one crop"
    assert metric(after, "crt6d_requests_total", transport="rest", code="OK") >= 3 * n_clients
    for stage in ("decode", "queue", "backbone", "refiners", "total"):
        assert metric(after, "crt6d_stage_duration_seconds_count", stage=stage) > 0


def test_two_model_workers_serve_the_same_poses(http, engine):
    """``model_workers=2``: concurrent requests computed on two model threads get the poses that the
    one-worker server gives for each alone."""
    rng = np.random.default_rng(1)
    inputs = [body(dets=[{"obj_id": 1 + i % 6, "bbox": [rng.uniform(50, 450), rng.uniform(50, 300), 90, 80]}
                         for _ in range(3)]) for i in range(6)]
    reference = [poses_of(http.post("/v1/estimate", json=b).json()) for b in inputs]
    with ServerThread(_config(model_workers=2, torch_threads=1, max_batch_size=4), engine) as s:
        assert s.service.batcher.workers == 2
        results: list = [None] * len(inputs)

        def client(i: int) -> None:
            with httpx.Client(base_url=s.url, timeout=60) as c:
                results[i] = c.post("/v1/estimate", json=inputs[i])

        threads = [threading.Thread(target=client, args=(i,)) for i in range(len(inputs))]
        for th in threads:
            th.start()
        for th in threads:
            th.join(120)
    for r, ref in zip(results, reference):
        assert r.status_code == 200, r.text
        assert_close(*poses_of(r.json()), *ref)


# ---------------------------------------------------------------------------------------------- bad input
def _big_png() -> bytes:
    return cv2.imencode(".png", np.zeros((1000, 1000, 3), np.uint8))[1].tobytes()


ROT_BAD = {"R": [1, 0, 0, 0, 1, 0, 0, 0.5, 1], "t": [0, 0, 500]}
BAD_CASES = {
    # name: (body, http status, grpc code, field)
    "undecodable": (body(image=b"this is not an image"), 400, "INVALID_ARGUMENT", "image"),
    "bytes_too_large": (body(image=b"\x89PNG" + os.urandom(310_000)), 413, "RESOURCE_EXHAUSTED", "image"),
    "pixels_too_large": (body(image=_big_png()), 413, "RESOURCE_EXHAUSTED", "image"),
    "nan_fx": (body(camera=dict(CAM, fx=float("nan"))), 400, "INVALID_ARGUMENT", "camera.fx"),
    "negative_fy": (body(camera=dict(CAM, fy=-5.0)), 400, "INVALID_ARGUMENT", "camera.fy"),
    "bad_K": (body(camera={"K": [500, 0, 320, 0, 500, 240, 0, 0]}), 400, "INVALID_ARGUMENT", "camera.K"),
    "empty_bbox": (body(dets=[{"obj_id": 1, "bbox": [10, 10, 0, 20]}]), 400, "INVALID_ARGUMENT", "detections[0].bbox"),
    "bbox_outside": (body(dets=[DETS[0], {"obj_id": 1, "bbox": [700, 10, 50, 50]}]), 400, "INVALID_ARGUMENT",
                     "detections[1].bbox"),
    "unknown_obj": (body(dets=[{"obj_id": 999, "bbox": [10, 10, 50, 50]}]), 404, "NOT_FOUND", "detections[0].obj_id"),
    "too_many": (body(dets=[DETS[0]] * 9), 413, "RESOURCE_EXHAUSTED", "detections"),
    "R_not_rotation": (body(dets=[dict(DETS[0], initial_pose=ROT_BAD)]), 400, "INVALID_ARGUMENT",
                       "detections[0].initial_pose.R"),
    "R_8_numbers": (body(dets=[dict(DETS[0], initial_pose={"R": [1] * 8, "t": [0, 0, 500]})]), 400,
                    "INVALID_ARGUMENT", "detections[0].initial_pose.R"),
    "t_2_numbers": (body(dets=[dict(DETS[0], initial_pose={"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 500]})]), 400,
                    "INVALID_ARGUMENT", "detections[0].initial_pose.t"),
    "tz_negative": (body(dets=[dict(DETS[0], initial_pose={"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, -5]})]),
                    400, "INVALID_ARGUMENT", "detections[0].initial_pose.t"),
    "iterations": (body(options={"iterations": 4}), 400, "INVALID_ARGUMENT", "options.iterations"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_rest(http, case):
    b, status, _, field = BAD_CASES[case]
    r = http.post("/v1/estimate", content=json.dumps(b), headers={"content-type": "application/json"})
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["field"] == field and field in err["message"]


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_grpc(stub, case):
    b, _, code, field = BAD_CASES[case]
    with pytest.raises(grpc.RpcError) as info:
        stub.Estimate(to_proto(b), timeout=30)
    assert info.value.code().name == code and field in info.value.details()
    assert dict(info.value.trailing_metadata()).get("crt6d-field") == field


def test_rest_only_bad_inputs_and_still_healthy(http, server):
    bad_b64 = dict(body(), image="%%% not base64 %%%")
    r = http.post("/v1/estimate", json=bad_b64)
    assert r.status_code == 400 and r.json()["error"]["field"] == "image"
    r = http.post("/v1/estimate", json={**body(), "detections": [{"obj_id": 1, "bbox": "x"}]})
    assert r.status_code == 400 and r.json()["error"]["field"].startswith("detections[0].bbox")
    r = http.post("/v1/estimate", json=body(options={"iterations": -1}))
    assert r.status_code == 400 and r.json()["error"]["field"] == "options.iterations"
    r = http.post("/v1/estimate", json=body(options={"deadline_ms": 0}))
    assert r.status_code == 400 and r.json()["error"]["field"] == "options.deadline_ms"
    r = http.post("/v1/estimate", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 400
    r = http.post("/v1/estimate", files={"image": ("x.png", PNG, "image/png")}, data={"request": "{}"})
    assert r.status_code == 400 and r.json()["error"]["field"] == "camera"
    # still healthy and correct after all the bad input
    assert http.get("/readyz").status_code == 200
    assert http.post("/v1/estimate", json=body()).status_code == 200
    with grpc.insecure_channel(server.target) as ch:
        status = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest()).status
    assert status == health_pb2.HealthCheckResponse.SERVING


def test_grpc_health_and_reflection(server):
    with grpc.insecure_channel(server.target) as ch:
        h = health_pb2_grpc.HealthStub(ch)
        for name in ("", "crt6d.v1.PoseEstimator"):
            assert h.Check(health_pb2.HealthCheckRequest(service=name)).status == health_pb2.HealthCheckResponse.SERVING
        refl = reflection_pb2_grpc.ServerReflectionStub(ch)
        out = list(refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")])))
        names = {s.name for s in out[0].list_services_response.service}
        assert {"crt6d.v1.PoseEstimator", "grpc.health.v1.Health"} <= names


def test_stream_in_order_and_survives_bad_frame(stub):
    good = to_proto(body(dets=DETS[:1]))
    bad = to_proto(body(dets=[{"obj_id": 999, "bbox": [10, 10, 50, 50]}]))
    broken = pose_pb2.EstimateRequest(encoded=b"garbage", camera=good.camera)
    frames = []
    for i, m in enumerate([good, bad, good, broken, good, good]):
        f = pose_pb2.EstimateRequest()
        f.CopyFrom(m)
        f.frame_id = 100 + i
        frames.append(f)
    out = list(stub.StreamEstimate(iter(frames), timeout=60))
    assert [o.frame_id for o in out] == [100 + i for i in range(6)]
    kinds = [o.WhichOneof("result") for o in out]
    assert kinds == ["response", "error", "response", "error", "response", "response"]
    assert out[1].error.code == "NOT_FOUND" and out[1].error.field == "detections[0].obj_id"
    assert out[3].error.code == "INVALID_ARGUMENT" and out[3].error.field == "image"
    assert out[4].response.frame_id == 104 and len(out[5].response.poses) == 1


# -------------------------------------------------------------------------------- queue full and deadlines
class GatedEngine:
    """The real engine behind a gate: tests hold the model thread to fill the queue deterministically."""

    def __init__(self, engine) -> None:
        self._engine = engine
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()
        self.crops_run = 0

    def __getattr__(self, name):
        return getattr(self._engine, name)

    def run_batch(self, jobs):
        self.entered.set()
        self.gate.wait(30)
        self.crops_run += len(jobs)
        return self._engine.run_batch(jobs)


@pytest.fixture()
def gated(engine):
    g = GatedEngine(engine)
    with ServerThread(_config(max_batch_size=1, max_delay_ms=0, max_queue=2), g) as s:
        s.gated = g
        yield s
        g.gate.set()


def _hold_model(gated) -> None:
    gated.gated.entered.clear()
    gated.gated.gate.clear()


def test_queue_full_429_and_resource_exhausted(gated):
    async def run():
        async with httpx.AsyncClient(base_url=gated.url, timeout=30) as c:
            _hold_model(gated)
            first = asyncio.ensure_future(c.post("/v1/estimate", json=body(dets=DETS[:1])))
            await asyncio.to_thread(gated.gated.entered.wait, 10)
            second = asyncio.ensure_future(c.post("/v1/estimate", json=body(dets=DETS[:2])))
            while gated.service.batcher.depth < 2:
                await asyncio.sleep(0.01)
            t0 = time.monotonic()
            full = await c.post("/v1/estimate", json=body(dets=DETS[:1]))
            assert time.monotonic() - t0 < 2.0  # answered at once
            async with grpc.aio.insecure_channel(gated.target) as ch:
                with pytest.raises(grpc.aio.AioRpcError) as info:
                    await pose_service_pb2_grpc.PoseEstimatorStub(ch).Estimate(to_proto(body(dets=DETS[:1])), timeout=10)
            gated.gated.gate.set()
            return full, info.value, await first, await second, (await c.get("/metrics")).text

    full, rpc_err, first, second, metrics = asyncio.run(run())
    assert full.status_code == 429 and int(full.headers["Retry-After"]) >= 1
    assert full.json()["error"]["reason"] == "queue_full"
    assert rpc_err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert dict(rpc_err.trailing_metadata())["crt6d-reason"] == "queue_full"
    assert first.status_code == 200 and second.status_code == 200
    assert metric(metrics, "crt6d_rejected_requests_total", reason="queue_full") == 2


def test_deadline_504_and_deadline_exceeded_dropped_before_compute(gated):
    async def run():
        async with httpx.AsyncClient(base_url=gated.url, timeout=30) as c:
            _hold_model(gated)
            first = asyncio.ensure_future(c.post("/v1/estimate", json=body(dets=DETS[:1])))
            await asyncio.to_thread(gated.gated.entered.wait, 10)
            t0 = time.monotonic()
            late = await c.post("/v1/estimate", json=body(dets=DETS[:1], options={"deadline_ms": 200}))
            waited = time.monotonic() - t0
            async with grpc.aio.insecure_channel(gated.target) as ch:
                with pytest.raises(grpc.aio.AioRpcError) as info:
                    await pose_service_pb2_grpc.PoseEstimatorStub(ch).Estimate(to_proto(body(dets=DETS[:1])), timeout=0.3)
            ran_before = gated.gated.crops_run
            gated.gated.gate.set()
            ok = await first
            await asyncio.sleep(0.3)
            return late, waited, info.value, ok, ran_before

    late, waited, rpc_err, ok, ran_before = asyncio.run(run())
    assert late.status_code == 504 and late.json()["error"]["code"] == "DEADLINE_EXCEEDED"
    assert 0.15 < waited < 2.0
    assert rpc_err.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert ok.status_code == 200
    assert gated.gated.crops_run == ran_before + 1  # only the first request's crop ran


# ------------------------------------------------------------------------------------------------ shutdown
def test_watch_turns_not_serving_on_shutdown(engine):
    with ServerThread(_config(), engine) as s:
        seen: list[int] = []
        started = threading.Event()

        def watch():
            with grpc.insecure_channel(s.target) as ch:
                try:
                    for resp in health_pb2_grpc.HealthStub(ch).Watch(health_pb2.HealthCheckRequest(service="")):
                        seen.append(resp.status)
                        started.set()
                except grpc.RpcError:
                    pass

        th = threading.Thread(target=watch, daemon=True)
        th.start()
        assert started.wait(10)
        s.shutdown()
        th.join(10)
    assert seen[0] == health_pb2.HealthCheckResponse.SERVING
    assert health_pb2.HealthCheckResponse.NOT_SERVING in seen


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_sigterm_drains_real_server(checkpoint):
    http_port, grpc_port = _free_port(), _free_port()
    cmd = [sys.executable, "-m", "crt6d.client.cli", "serve", "--checkpoint", str(checkpoint), "--host", "127.0.0.1",
           "--http-port", str(http_port), "--grpc-port", str(grpc_port), "--device", "cpu", "--torch-threads", "1",
           "--max-batch-size", "8", "--max-delay-ms", "1500", "--grace-s", "10"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{http_port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None, proc.stdout.read()
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "server did not become ready"
            time.sleep(0.2)
        result: dict = {}
        th = threading.Thread(target=lambda: result.setdefault("r", httpx.post(f"{url}/v1/estimate", json=body(dets=DETS[:1]), timeout=30)))
        th.start()
        time.sleep(0.4)  # the request now waits in the batcher (max delay 1.5 s)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.2)
        ready = httpx.get(f"{url}/readyz", timeout=5)
        refused = httpx.post(f"{url}/v1/estimate", json=body(dets=DETS[:1]), timeout=5)
        th.join(30)
        rc = proc.wait(15)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert ready.status_code == 503 and ready.json()["status"] == "draining"
    assert refused.status_code == 503 and refused.json()["error"]["reason"] == "draining"
    assert result["r"].status_code == 200 and len(result["r"].json()["poses"]) == 1  # in-flight work finished
    assert rc == 0 and elapsed < 10


def test_bundled_sample_request_is_served():
    """The bundled sample (8 LM-O objects) against the bundled default model, as `crt6d predict --sample` sends it."""
    from crt6d.model.checkpoint import default_checkpoint_path

    samples = Path(__file__).resolve().parents[1] / "client" / "samples"
    png = (samples / "sample.png").read_bytes()
    assert len(png) < 300_000
    req = json.loads((samples / "sample_request.json").read_text())
    with ServerThread(_config(max_image_pixels=640 * 480), load_engine(default_checkpoint_path(), device="cpu")) as s:
        with httpx.Client(base_url=s.url, timeout=60) as http:
            r = http.post("/v1/estimate", json={**req, "image": base64.b64encode(png).decode()})
            assert r.status_code == 200, r.text
            assert r.json()["model"]["random_weights"] is False
    assert [p["obj_id"] for p in r.json()["poses"]] == [d["obj_id"] for d in req["detections"]]
