"""REST client logic without the service: httpx.MockTransport handlers and a tiny threaded HTTP server."""

from __future__ import annotations

import asyncio
import base64
import http.server
import json
import threading
import time

import httpx
import numpy as np
import pytest

from crt6d.client import (
    AsyncRestClient,
    Camera,
    ConnectError,
    DeadlineExceeded,
    Detection,
    EstimateRequest,
    InvalidArgument,
    NotFound,
    Options,
    Overloaded,
    ProtocolError,
    ReadTimeout,
    RestClient,
    RetryPolicy,
    RigidPose,
    Timeout,
    Unavailable,
    connect,
)

K = [572.4, 0.0, 325.3, 0.0, 573.6, 242.0, 0.0, 0.0, 1.0]
R0 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _request(**kw) -> EstimateRequest:
    return EstimateRequest(
        image=b"\x89PNG fake",
        camera=Camera(np.array(K).reshape(3, 3)),
        detections=(
            Detection(obj_id=1, bbox=(10, 20, 30, 40), score=0.8),
            Detection(obj_id=5, bbox=(50, 60, 70, 80), initial_pose=RigidPose(R0, [1.0, 2.0, 600.0])),
        ),
        **kw,
    )


def _ok_body(req_json: dict) -> dict:
    poses = []
    for d in req_json["detections"]:
        poses.append({
            "obj_id": d["obj_id"], "bbox": d["bbox"], "R": R0.ravel().tolist(), "t": [1.0, 2.0, 600.0],
            "score": d.get("score", 1.0), "iterations_run": 3,
            "trace": [{"iteration": i, "R": np.eye(3).ravel().tolist(), "t": [0, 0, 500 + i],
                       "keypoints": [[1.0, 2.0], [3.0, 4.0]]} for i in range(4)],
        })  # fmt: skip
    return {
        "poses": poses,
        "timing": {"decode_ms": 1.0, "queue_ms": 2.0, "compute_ms": 3.0, "total_ms": 6.5},
        "model": {"name": "crt6d", "preset": "cpu", "input_size": 128, "n_refiners": 3, "checkpoint": "x",
                  "checkpoint_sha256": "ab", "device": "cpu", "precision": "bf16", "random_weights": True},
        "request_id": req_json.get("request_id", ""),
    }  # fmt: skip


class Recorder:
    """A MockTransport handler answering from a script of (status, headers, body) then 200."""

    def __init__(self, script=()):
        self.script = list(script)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        if self.script:
            item = self.script.pop(0)
            if isinstance(item, Exception):
                raise item
            status, headers, body = item
            return httpx.Response(status, headers=headers, json=body)
        if request.url.path == "/v1/objects":
            return httpx.Response(200, json={"objects": [
                {"obj_id": 1, "name": "ape", "diameter": 102.1, "bbox_min": [-37.9, -38.8, -45.9],
                 "bbox_size": [75.9, 77.6, 91.8], "n_keypoints": 64, "n_symmetries": 1}],
                "model": {"name": "crt6d"}})  # fmt: skip
        if request.url.path == "/readyz":
            return httpx.Response(200, json={"status": "ready"})
        try:
            req_json = json.loads(request.content)
        except ValueError:  # multipart
            req_json = {"detections": [{"obj_id": 1, "bbox": [0, 0, 1, 1]}, {"obj_id": 5, "bbox": [0, 0, 1, 1]}]}
        return httpx.Response(200, json=_ok_body(req_json))


def _client(handler, **kw) -> RestClient:
    sleeps: list[float] = []
    c = RestClient("http://pose.test", transport=httpx.MockTransport(handler), sleep=sleeps.append, **kw)
    c.sleeps = sleeps  # type: ignore[attr-defined]
    return c


def test_request_json_and_typed_response():
    rec = Recorder()
    with _client(rec) as c:
        resp = c.estimate(_request(options=Options(iterations=2, trace=True), request_id="r1"), timeout=5.0)
    body = json.loads(rec.requests[0].content)
    assert rec.requests[0].url.path == "/v1/estimate"
    assert base64.b64decode(body["image"]) == b"\x89PNG fake"
    assert body["camera"] == {"K": K}
    assert body["detections"][0] == {"obj_id": 1, "bbox": [10.0, 20.0, 30.0, 40.0], "score": 0.8}
    assert body["detections"][1]["initial_pose"] == {"R": R0.ravel().tolist(), "t": [1.0, 2.0, 600.0]}
    assert body["options"]["iterations"] == 2 and body["options"]["trace"] is True
    assert 0 < body["options"]["deadline_ms"] <= 5000  # the remaining budget is propagated
    assert body["request_id"] == "r1"
    p = resp.poses[1]
    assert p.R.shape == (3, 3) and p.t.shape == (3,) and np.allclose(p.R, R0)
    assert not p.R.flags.writeable
    assert len(p.trace) == 4 and p.trace[3].t[2] == 503 and p.trace[0].keypoints.shape == (2, 2)
    assert resp.timing.total_ms == 6.5 and resp.model.precision == "bf16" and resp.model.random_weights
    assert resp.request_id == "r1" and resp.latency_ms > 0


def test_explicit_deadline_wins_and_array_image_is_png():
    rec = Recorder()
    img = np.zeros((8, 9, 3), np.uint8)
    img[..., 0] = 255  # red in RGB
    req = EstimateRequest(image=img, camera=Camera(np.array(K).reshape(3, 3)),
                          detections=[{"obj_id": 1, "bbox": [0, 0, 4, 4]}], options=Options(deadline_ms=123))  # fmt: skip
    with _client(rec) as c:
        c.estimate(req, timeout=None)
    body = json.loads(rec.requests[0].content)
    assert body["options"]["deadline_ms"] == 123
    import cv2

    dec = cv2.imdecode(np.frombuffer(base64.b64decode(body["image"]), np.uint8), cv2.IMREAD_COLOR)
    assert dec.shape == (8, 9, 3) and dec[0, 0].tolist() == [0, 0, 255]  # BGR after decode


def test_multipart_upload():
    rec = Recorder()
    with _client(rec, multipart=True) as c:
        c.estimate(_request())
    req = rec.requests[0]
    assert req.headers["content-type"].startswith("multipart/form-data")
    assert b"\x89PNG fake" in req.content and b'"detections"' in req.content


def test_error_mapping_names_the_field():
    body = {"error": {"code": "INVALID_ARGUMENT", "http_status": 400, "reason": "invalid_bbox",
                      "message": "detections[0].bbox: must overlap the image", "field": "detections[0].bbox"}}  # fmt: skip
    rec = Recorder([(400, {}, body)])
    with _client(rec) as c, pytest.raises(InvalidArgument) as ei:
        c.estimate(_request())
    assert ei.value.field == "detections[0].bbox" and ei.value.status == 400
    assert len(rec.requests) == 1  # not retried
    rec = Recorder([(404, {}, {"error": {"message": "unknown obj_id 99", "field": "detections[0].obj_id"}})])
    with _client(rec) as c, pytest.raises(NotFound):
        c.estimate(_request())


def test_retry_429_honours_retry_after_then_succeeds():
    rec = Recorder([(429, {"Retry-After": "2"}, {"error": {"message": "queue full"}}),
                    (503, {}, {"error": {"message": "draining"}})])  # fmt: skip
    with _client(rec, retry=RetryPolicy(initial_backoff=0.1, jitter=0.0)) as c:
        resp = c.estimate(_request(), timeout=None)
    assert len(rec.requests) == 3 and len(resp.poses) == 2
    assert c.sleeps == [2.0, pytest.approx(0.2)]  # Retry-After is a floor; then exponential back-off


def test_retry_gives_up_after_max_attempts():
    rec = Recorder([(503, {}, None)] * 10)
    with _client(rec, retry=RetryPolicy(max_attempts=3, jitter=0.0)) as c, pytest.raises(Unavailable):
        c.estimate(_request(), timeout=None)
    assert len(rec.requests) == 3 and len(c.sleeps) == 2


def test_no_retry_past_the_deadline():
    rec = Recorder([(429, {"Retry-After": "10"}, {"error": {"message": "queue full"}})])
    with _client(rec) as c, pytest.raises(Overloaded) as ei:
        c.estimate(_request(), timeout=1.0)
    assert ei.value.retry_after == 10.0 and len(rec.requests) == 1 and c.sleeps == []


def test_connection_errors_are_retried_and_timeouts_are_deadlines():
    rec = Recorder([httpx.ConnectError("refused")])
    with _client(rec, retry=RetryPolicy(jitter=0.0)) as c:
        assert len(c.estimate(_request()).poses) == 2
    assert len(rec.requests) == 2
    rec = Recorder([httpx.ReadTimeout("slow")])
    with _client(rec) as c, pytest.raises(DeadlineExceeded) as ei:
        c.estimate(_request())
    assert isinstance(ei.value, ReadTimeout)
    rec = Recorder([httpx.ConnectError("refused")] * 5)
    with _client(rec, retry=RetryPolicy(max_attempts=2)) as c, pytest.raises(ConnectError):
        c.estimate(_request())


def test_malformed_response_is_protocol_error():
    rec = Recorder([(200, {}, {"poses": [{"obj_id": 1}]})])
    with _client(rec) as c, pytest.raises(ProtocolError):
        c.estimate(_request())


def test_list_objects_and_ready():
    with _client(Recorder()) as c:
        objs = c.list_objects()
        assert c.ready()
    o = objs.by_id()[1]
    assert o.name == "ape" and o.bbox_size.shape == (3,) and o.box_corners().shape == (8, 3)
    assert np.allclose(o.box_corners()[7], o.bbox_min + o.bbox_size)


def test_async_client_shares_the_logic():
    rec = Recorder([(503, {}, None)])
    sleeps: list[float] = []

    async def fake_sleep(s):
        sleeps.append(s)

    async def go():
        async with AsyncRestClient("http://pose.test", transport=httpx.MockTransport(rec), sleep=fake_sleep) as c:
            r = await c.estimate(_request(options=Options(trace=True)))
            o = await c.list_objects()
            return r, o, await c.ready()

    resp, objs, ready = asyncio.run(go())
    assert len(resp.poses) == 2 and len(resp.poses[0].trace) == 4 and objs.objects[0].obj_id == 1 and ready
    assert len(sleeps) == 1 and len(rec.requests) == 4


def test_connect_picks_transport():
    c = connect("http://localhost:1")
    assert isinstance(c, RestClient)
    c.close()
    with pytest.raises(ValueError):
        RestClient("localhost:8080")
    assert Timeout.coerce(3).request == 3.0


# ----------------------------------------------------------------------------- a real (tiny) HTTP server
class _FlakyHandler(http.server.BaseHTTPRequestHandler):
    calls: list[float] = []

    def log_message(self, *a):  # quiet
        pass

    def do_POST(self):
        n = int(self.headers.get("content-length", 0))
        body = json.loads(self.rfile.read(n))
        type(self).calls.append(time.monotonic())
        if len(type(self).calls) == 1:
            payload, status, extra = {"error": {"code": "RESOURCE_EXHAUSTED", "message": "queue full",
                                                "reason": "queue_full", "retry_after_s": 1.0}}, 429, {"Retry-After": "1"}  # fmt: skip
        else:
            payload, status, extra = _ok_body(body), 200, {}
        data = json.dumps(payload).encode()
        self.send_response(status)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(data)))
        for k, v in extra.items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(data)


def test_retry_after_against_a_real_http_server():
    _FlakyHandler.calls = []
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _FlakyHandler)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        with RestClient(f"http://127.0.0.1:{srv.server_address[1]}", retry=RetryPolicy(jitter=0.0)) as c:
            resp = c.estimate(_request(), timeout=10.0)
    finally:
        srv.shutdown()
        srv.server_close()
    assert len(resp.poses) == 2
    assert len(_FlakyHandler.calls) == 2
    assert _FlakyHandler.calls[1] - _FlakyHandler.calls[0] >= 0.95  # waited the Retry-After second


def test_connection_refused_is_connect_error():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with RestClient(f"http://127.0.0.1:{port}", retry=RetryPolicy(max_attempts=2, initial_backoff=0.01)) as c:
        with pytest.raises(ConnectError):
            c.list_objects(timeout=5.0)
        assert not c.ready()
