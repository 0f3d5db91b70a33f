"""Hostile input, floods and strangers: regression tests against a real ``crt6d serve``.

Every case that was found answering 5xx / UNKNOWN, NaN in a 200, or growing the server by hundreds of
MB is here on both transports where it applies; memory growth is the server's peak RSS during the call
(``scripts/fuzz_service.py`` RssSampler), printed with ``-s``. TLS, mutual TLS and tokens run the
project's clients and ``crt6d predict`` against the real server with certificates made here.
"""

from __future__ import annotations

import sys
from pathlib import Path as _Path

sys.path.insert(0, str(_Path(__file__).resolve().parent))

import importlib.util
import io
import json
import logging
import select
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
httpx = pytest.importorskip("httpx")
grpc = pytest.importorskip("grpc")

from test_client_tls import pki  # noqa: E402,F401  (fixture: CA, server and client certificates)
from test_service import CAM, DETS, PNG, GatedEngine, ServerThread, _config, body, to_proto  # noqa: E402

from crt6d.proto.crt6d.v1 import pose_pb2, pose_service_pb2_grpc  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("fuzz_service", REPO / "scripts" / "fuzz_service.py")
fuzz = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz)

MAX_GROWTH_MB = 100.0
LIMIT_ARGS = ["--max-image-bytes", "2000000", "--max-image-pixels", "4000000", "--max-detections", "8"]
GROWTH: dict[str, float] = {}


def _report(name: str, sampler) -> None:
    GROWTH[name] = sampler.growth
    print(f"\n[rss] {name}: before {sampler.before:.1f} MiB, peak {sampler.peak:.1f} (+{sampler.growth:.1f}), "
          f"after {sampler.after:.1f}")  # fmt: skip


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    from crt6d.model.checkpoint import make_random_checkpoint

    torch.set_num_threads(1)
    return make_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random-cpu.safetensors", preset="cpu")


@pytest.fixture(scope="module")
def srv(checkpoint):
    with fuzz.ServerProcess(checkpoint, extra=LIMIT_ARGS) as s:
        yield s
        assert s.healthy(), "server unhealthy after the hostile cases"


@pytest.fixture(scope="module")
def http(srv):
    with httpx.Client(base_url=srv.url, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def stub(srv):
    with grpc.insecure_channel(srv.target) as ch:
        yield pose_service_pb2_grpc.PoseEstimatorStub(ch)


def _rest(http, b: dict):
    return http.post("/v1/estimate", content=json.dumps(b), headers={"content-type": "application/json"})


def _grpc_error(stub, msg) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        stub.Estimate(msg, timeout=60)
    return info.value


def _assert_error_body(r, status: int, reason: str | None = None, field: str | None = None) -> dict:
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["http_status"] == status and err["request_id"] == r.headers["x-request-id"]
    if reason:
        assert err["reason"] == reason, err
    if field is not None:
        assert err["field"] == field, err
    return err


# ------------------------------------------------------------------------------------------- images
def test_png_bomb_refused_before_decoding(srv, http, stub):
    bomb = fuzz.png_bomb(14000, 14000)
    assert len(bomb) < 400_000
    with fuzz.RssSampler(srv.pid) as s:
        r = _rest(http, body(image=bomb))
    _report("png bomb 14000x14000 (REST)", s)
    _assert_error_body(r, 413, "image_too_large", "image")
    assert s.growth < MAX_GROWTH_MB
    with fuzz.RssSampler(srv.pid) as s:
        e = _grpc_error(stub, to_proto(body(image=bomb)))
    _report("png bomb 14000x14000 (gRPC)", s)
    assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and dict(e.trailing_metadata())["crt6d-reason"] == "image_too_large"
    assert s.growth < MAX_GROWTH_MB


def test_png_header_claiming_60000_squared(http, stub):
    png = fuzz.png_header_only(60000, 60000)
    _assert_error_body(_rest(http, body(image=png)), 413, "image_too_large", "image")
    assert _grpc_error(stub, to_proto(body(image=png))).code() == grpc.StatusCode.RESOURCE_EXHAUSTED


@pytest.mark.parametrize("name", ["hdr", "gif", "pnm"])
def test_formats_outside_the_allow_list_are_415(http, stub, name):
    data = {"hdr": fuzz.radiance_hdr(), "gif": b"GIF89a" + bytes(64), "pnm": b"P6\n4 4\n255\n" + bytes(48)}[name]
    _assert_error_body(_rest(http, body(image=data)), 415, "unsupported_image_format", "image")
    e = _grpc_error(stub, to_proto(body(image=data)))
    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and dict(e.trailing_metadata())["crt6d-reason"] == "unsupported_image_format"


def test_truncated_headers_are_400(http, stub):
    for data in (PNG[:20], b"\xff\xd8\xff\xe0\x00\x10JFIF", b"RIFF\x00\x00\x00\x00WEBPVP8 ", b"BM\x00\x00"):
        _assert_error_body(_rest(http, body(image=data)), 400, "invalid_image", "image")
        assert _grpc_error(stub, to_proto(body(image=data))).code() == grpc.StatusCode.INVALID_ARGUMENT


def test_raw_image_of_any_claimed_size(stub):
    msg = to_proto(body())
    msg.raw.width, msg.raw.height, msg.raw.rgb = 2**32 - 1, 2**32 - 1, b"\x00" * 12
    assert _grpc_error(stub, msg).code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    msg.raw.width, msg.raw.height = 0, 5
    assert _grpc_error(stub, msg).code() == grpc.StatusCode.INVALID_ARGUMENT


# ------------------------------------------------------------------------------------------- numbers
ROT = [1, 0, 0, 0, 1, 0, 0, 0, 1]
NUMERIC_CASES = {
    # name: (body, field); every one answered 400 / INVALID_ARGUMENT
    "bbox_1.6e308": (body(dets=[{"obj_id": 1, "bbox": [0, 0, 1.6e308, 1.6e308]}]), "detections[0].bbox"),
    "bbox_1e-300": (body(dets=[{"obj_id": 1, "bbox": [10, 10, 1e-300, 1e-300]}]), "detections[0].bbox"),
    "bbox_x_1e300": (body(dets=[{"obj_id": 1, "bbox": [-1e300, 10, 50, 50]}]), "detections[0].bbox"),
    "fx_1e308": (body(camera=dict(CAM, fx=1e308)), "camera.fx"),
    "fy_1e-300": (body(camera=dict(CAM, fy=1e-300)), "camera.fy"),
    "cx_1e300": (body(camera=dict(CAM, cx=1e300)), "camera.cx"),
    "K_huge": (body(camera={"K": [1e30, 0, 320, 0, 1e30, 240, 0, 0, 1]}), "camera.K"),
    "K_skew": (body(camera={"K": [500, 1e300, 320, 0, 500, 240, 0, 0, 1]}), "camera.K"),
    "t_1e300": (body(dets=[dict(DETS[0], initial_pose={"R": ROT, "t": [1e300, 0, 500]})]), "detections[0].initial_pose.t"),
    "tz_1e-300": (body(dets=[dict(DETS[0], initial_pose={"R": ROT, "t": [0, 0, 1e-300]})]), "detections[0].initial_pose.t"),
    "score_inf": (body(dets=[dict(DETS[0], score=float("inf"))]), "detections[0].score"),
    "request_id_long": ({**body(), "request_id": "x" * 1000}, "request_id"),
}


@pytest.mark.parametrize("case", sorted(NUMERIC_CASES))
def test_numbers_out_of_range_rest(http, case):
    b, field = NUMERIC_CASES[case]
    text = json.dumps(b).replace("Infinity", "1e999")  # JSON has no inf: a number that overflows
    r = http.post("/v1/estimate", content=text, headers={"content-type": "application/json"})
    _assert_error_body(r, 400, field=field)


@pytest.mark.parametrize("case", sorted(NUMERIC_CASES))
def test_numbers_out_of_range_grpc(stub, case):
    b, field = NUMERIC_CASES[case]
    msg = to_proto(b)
    msg.request_id = b.get("request_id", "")
    e = _grpc_error(stub, msg)
    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, e.details()
    assert dict(e.trailing_metadata())["crt6d-field"] == field


def test_rest_only_numbers(http):
    for extra, field in (({"frame_id": -1}, "frame_id"), ({"frame_id": 2**70}, "frame_id"),
                         ({"options": {"deadline_ms": 1e308}}, "options.deadline_ms")):  # fmt: skip
        _assert_error_body(_rest(http, {**body(), **extra}), 400, field=field)


# ---------------------------------------------------------------------------------------- body size
def _raw_post(port: int, head: bytes, chunks, prefix: bytes = b"") -> tuple[int, bytes, int]:
    """Send a chunked POST until the server answers; -> (status, body, body bytes sent)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=60)
    sent = 0
    try:
        sock.sendall(head)
        for chunk in ([prefix] if prefix else []) + [None]:
            if chunk:
                sock.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                sent += len(chunk)
        for chunk in chunks:
            if select.select([sock], [], [], 0)[0]:
                break
            try:
                sock.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
            except (BrokenPipeError, ConnectionResetError):
                break
            sent += len(chunk)
        else:
            sock.sendall(b"0\r\n\r\n")
        data = b""
        while b"\r\n\r\n" not in data:
            part = sock.recv(65536)
            if not part:
                break
            data += part
        head_, _, rest = data.partition(b"\r\n\r\n")
        length = int(next((ln.split(b":")[1] for ln in head_.split(b"\r\n") if ln.lower().startswith(b"content-length")), b"0"))
        while len(rest) < length:
            part = sock.recv(65536)
            if not part:
                break
            rest += part
        return int(head_.split(b" ")[1]), rest, sent
    finally:
        sock.close()


def _zeros(total: int, size: int = 1 << 16):
    block = b"\x00" * size
    for _ in range(total // size):
        yield block


def test_chunked_json_over_the_limit(srv):
    head = (b"POST /v1/estimate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Transfer-Encoding: chunked\r\n\r\n")  # fmt: skip
    with fuzz.RssSampler(srv.pid) as s:
        status, data, sent = _raw_post(srv.http_port, head, (b"1" * (1 << 16) for _ in range(300 * 16)),
                                       prefix=b'{"image": "')  # fmt: skip
    _report("chunked JSON 300 MB", s)
    assert status == 413 and json.loads(data)["error"]["reason"] == "too_large"
    assert sent < 50_000_000 and s.growth < MAX_GROWTH_MB


def test_chunked_multipart_file_part_over_the_limit(srv):
    boundary = b"fuzzboundary"
    head = (b"POST /v1/estimate HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=" + boundary
            + b"\r\nTransfer-Encoding: chunked\r\n\r\n")  # fmt: skip
    prefix = (b"--" + boundary + b'\r\nContent-Disposition: form-data; name="image"; filename="x.png"\r\n'
              b"Content-Type: image/png\r\n\r\n")  # fmt: skip
    with fuzz.RssSampler(srv.pid) as s:
        status, data, sent = _raw_post(srv.http_port, head, _zeros(300_000_000), prefix=prefix)
    _report("chunked multipart file part 300 MB", s)
    assert status == 413 and json.loads(data)["error"]["reason"] == "too_large"
    assert sent < 50_000_000 and s.growth < MAX_GROWTH_MB


def test_content_length_over_the_limit_is_refused_unread(srv):
    head = (b"POST /v1/estimate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: 300000000\r\n\r\n")  # fmt: skip
    sock = socket.create_connection(("127.0.0.1", srv.http_port), timeout=30)
    sock.sendall(head + b"{")
    data = b""
    while b'"too_large"' not in data:
        part = sock.recv(65536)
        if not part:
            break
        data += part
    sock.close()
    assert data.startswith(b"HTTP/1.1 413") and b'"too_large"' in data


def test_multipart_errors_answer_the_error_body(http):
    bad = [
        ("multipart/form-data", b"no boundary"),
        ("multipart/form-data; boundary=zz", b"--zz\r\nContent-Disposition: form-data\r\n\r\nx"),
        ("multipart/form-data; boundary=zz", b"garbage that never opens a part"),
        ("multipart/form-data; boundary=zz", b"--zz\r\nContent-Disposition: form-data; name=\"image\"\r\n\r\n\x89PNG\r\n--zz--\r\n"),
    ]
    for ctype, data in bad:
        r = http.post("/v1/estimate", content=data, headers={"content-type": ctype})
        assert r.status_code == 400, r.text
        assert "error" in r.json() and "detail" not in r.json()
    meta = {"camera": CAM, "detections": DETS[:1]}
    r = http.post("/v1/estimate", files={"image": ("x.png", PNG, "image/png")}, data={"request": json.dumps(meta)})
    assert r.status_code == 200, r.text


def test_unknown_paths_methods_and_media_types(http):
    _assert_error_body(http.get("/nope"), 404, "no_route")
    _assert_error_body(http.get("/v1/estimate"), 405, "method_not_allowed")
    _assert_error_body(http.post("/v1/estimate", content=b"x", headers={"content-type": "text/plain"}), 415,
                       "unsupported_media_type")  # fmt: skip


def test_grpc_bytes_that_are_no_message(srv):
    with grpc.insecure_channel(srv.target) as ch:
        call = ch.unary_unary("/crt6d.v1.PoseEstimator/Estimate")
        with pytest.raises(grpc.RpcError) as info:
            call(b"\xff\xff\xff\xff\x0f", timeout=10)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT


def test_grpc_message_over_the_limit(srv, stub):
    msg = to_proto(body())
    msg.encoded = b"\x89PNG" + bytes(20_000_000)
    with fuzz.RssSampler(srv.pid) as s:
        e = _grpc_error(stub, msg)
    _report("gRPC 20 MB message", s)
    assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_still_healthy_and_correct(srv, http, stub):
    assert http.get("/readyz").status_code == 200
    r = _rest(http, body())
    assert r.status_code == 200 and len(r.json()["poses"]) == 3
    assert len(stub.Estimate(to_proto(body()), timeout=60).poses) == 3


# ------------------------------------------------------------------------- in-process: injected failures
class _Broken:
    """The real engine with one method replaced (unexpected exceptions, non-finite poses)."""

    def __init__(self, engine, mode: str) -> None:
        self._engine, self.mode = engine, mode

    def __getattr__(self, name):
        return getattr(self._engine, name)

    def make_crops(self, image, bboxes):
        if self.mode == "raise":
            raise RuntimeError("secret internal detail /etc/passwd")
        return self._engine.make_crops(image, bboxes)

    def run_batch(self, jobs):
        results, timing = self._engine.run_batch(jobs)
        if self.mode == "nan":
            for r in results:
                r.R = r.R * np.nan
        return results, timing


@pytest.fixture(scope="module")
def engine(checkpoint):
    from crt6d.service.engine import load_engine

    return load_engine(checkpoint, device="cpu")


def test_unexpected_error_is_500_with_request_id_and_no_detail(engine, caplog):
    with ServerThread(_config(), _Broken(engine, "raise")) as s, caplog.at_level(logging.ERROR):
        r = httpx.post(f"{s.url}/v1/estimate", json=body(), timeout=30)
        err = _assert_error_body(r, 500, "internal")
        assert "secret" not in r.text and "RuntimeError" not in r.text and err["request_id"] in err["message"]
        with grpc.insecure_channel(s.target) as ch:
            stub = pose_service_pb2_grpc.PoseEstimatorStub(ch)
            e = _grpc_error(stub, to_proto(body()))
            out = list(stub.StreamEstimate(iter([to_proto(body())]), timeout=30))
    assert e.code() == grpc.StatusCode.INTERNAL and "secret" not in e.details()
    rid = dict(e.trailing_metadata())["crt6d-request-id"]
    assert rid in e.details()
    assert out[0].error.code == "INTERNAL" and "secret" not in out[0].error.message
    logged = "\n".join(rec.getMessage() + (str(rec.exc_info[1]) if rec.exc_info else "") for rec in caplog.records)
    assert err["request_id"] in logged and rid in logged and "secret internal detail" in logged


def test_unexpected_error_outside_the_core(engine, monkeypatch):
    from crt6d.service import rest

    def boom(*a, **k):
        raise ValueError("secret")

    monkeypatch.setattr(rest, "to_request", boom)
    with ServerThread(_config(), engine) as s:
        r = httpx.post(f"{s.url}/v1/estimate", json=body(), timeout=30)
    _assert_error_body(r, 500, "internal")
    assert "secret" not in r.text and r.headers["content-type"] == "application/json"


def test_non_finite_pose_is_an_error_not_null(engine):
    with ServerThread(_config(), _Broken(engine, "nan")) as s:
        r = httpx.post(f"{s.url}/v1/estimate", json=body(), timeout=30)
        with grpc.insecure_channel(s.target) as ch:
            e = _grpc_error(pose_service_pb2_grpc.PoseEstimatorStub(ch), to_proto(body()))
    _assert_error_body(r, 422, "non_finite_pose", "detections[0]")
    assert "null" not in r.text.replace('"field":"detections[0]"', "")
    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and dict(e.trailing_metadata())["crt6d-reason"] == "non_finite_pose"


# ------------------------------------------------------------------------------------- concurrency limits
def test_concurrency_limits_on_both_transports(engine):
    g = GatedEngine(engine)
    cfg = _config(max_batch_size=1, max_delay_ms=0, max_queue=4, grpc_max_concurrent_rpcs=1,
                  http_max_concurrent_requests=1)  # fmt: skip
    with ServerThread(cfg, g) as s:
        g.entered.clear()
        g.gate.clear()
        try:
            held: dict = {}
            th = threading.Thread(target=lambda: held.setdefault("r", httpx.post(f"{s.url}/v1/estimate", json=body(dets=DETS[:1]), timeout=30)))
            th.start()
            assert g.entered.wait(10)
            r = httpx.post(f"{s.url}/v1/estimate", json=body(dets=DETS[:1]), timeout=10)
            _assert_error_body(r, 429, "queue_full")
            assert int(r.headers["Retry-After"]) >= 1
            with grpc.insecure_channel(s.target) as ch:
                stub = pose_service_pb2_grpc.PoseEstimatorStub(ch)
                fut = stub.Estimate.future(to_proto(body(dets=DETS[:1])), timeout=30)
                time.sleep(0.5)
                e = _grpc_error(stub, to_proto(body(dets=DETS[:1])))
                assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
                g.gate.set()
                assert len(fut.result().poses) == 1
            th.join(30)
            assert held["r"].status_code == 200
        finally:
            g.gate.set()


class _SlowDecode:
    def __init__(self, engine) -> None:
        self._engine = engine
        self.gate = threading.Event()

    def __getattr__(self, name):
        return getattr(self._engine, name)

    def make_crops(self, image, bboxes):
        self.gate.wait(30)
        return self._engine.make_crops(image, bboxes)


def test_decode_queue_is_bounded(engine):
    slow = _SlowDecode(engine)
    with ServerThread(_config(max_decode_queue=1, decode_workers=1), slow) as s:
        try:
            held: dict = {}
            th = threading.Thread(target=lambda: held.setdefault("r", httpx.post(f"{s.url}/v1/estimate", json=body(dets=DETS[:1]), timeout=30)))
            th.start()
            while s.service._decoding < 1:
                time.sleep(0.01)
            _assert_error_body(httpx.post(f"{s.url}/v1/estimate", json=body(dets=DETS[:1]), timeout=10), 429, "queue_full")
            with grpc.insecure_channel(s.target) as ch:
                e = _grpc_error(pose_service_pb2_grpc.PoseEstimatorStub(ch), to_proto(body(dets=DETS[:1])))
            assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            slow.gate.set()
            th.join(30)
            assert held["r"].status_code == 200
        finally:
            slow.gate.set()


def test_metrics_auth_closes_metrics(engine, tmp_path):
    tokens = tmp_path / "tokens"
    tokens.write_text("# comment\n\nsecret-one\nsecret-two\n")
    with ServerThread(_config(auth_token_file=tokens, metrics_auth=True), engine) as s:
        assert httpx.get(f"{s.url}/metrics").status_code == 401
        assert httpx.get(f"{s.url}/metrics", headers={"authorization": "Bearer secret-two"}).status_code == 200
        assert httpx.get(f"{s.url}/healthz").status_code == 200 and httpx.get(f"{s.url}/readyz").status_code == 200
        r = httpx.get(f"{s.url}/v1/objects")
        _assert_error_body(r, 401, "unauthenticated")
        assert r.headers["www-authenticate"].startswith("Bearer")


# ------------------------------------------------------------------------------------------ TLS + tokens
TOKEN = "s3cret-token-for-tests"


@pytest.fixture(scope="module")
def tls_srv(checkpoint, pki):
    d = pki["dir"]
    (d / "tokens").write_text(f"other-token\n{TOKEN}\n")
    extra = ["--tls-cert", str(d / "server.pem"), "--tls-key", str(d / "server.key"), "--tls-client-ca",
             str(d / "ca.pem"), "--auth-token-file", str(d / "tokens")]  # fmt: skip
    with fuzz.ServerProcess(checkpoint, extra=extra, tls=True) as s:
        yield s


def _tls(pki, client_cert: bool = True):
    from crt6d.client import TLSConfig

    d = pki["dir"]
    if not client_cert:
        return TLSConfig(root_certs=d / "ca.pem")
    return TLSConfig(root_certs=d / "ca.pem", client_cert=d / "client.pem", client_key=d / "client.key")


def _request():
    from crt6d.client import Camera, Detection, EstimateRequest

    return EstimateRequest(image=PNG, camera=Camera.from_intrinsics(**CAM), detections=[Detection(obj_id=1, bbox=(140, 140, 120, 120))])


def test_tls_token_clients_both_transports(tls_srv, pki):
    from crt6d.client import NO_RETRY, ConnectError, GrpcClient, RestClient, Unauthenticated, Unavailable

    urls = (f"https://127.0.0.1:{tls_srv.http_port}", f"grpcs://localhost:{tls_srv.grpc_port}")
    for url in urls:
        cls = RestClient if url.startswith("https") else GrpcClient
        with cls(url, tls=_tls(pki), token=TOKEN, retry=NO_RETRY, timeout=60) as c:
            assert len(c.estimate(_request()).poses) == 1
            assert c.list_objects().objects
        for token in (None, "wrong"):
            with cls(url, tls=_tls(pki), token=token, retry=NO_RETRY, timeout=30) as c:
                with pytest.raises(Unauthenticated):
                    c.estimate(_request())
        with cls(url, tls=_tls(pki, client_cert=False), token=TOKEN, retry=NO_RETRY, timeout=10) as c:
            with pytest.raises((ConnectError, Unavailable)):
                c.estimate(_request())


def test_tls_probes_stay_open(tls_srv, pki):
    import ssl

    from grpc_health.v1 import health_pb2, health_pb2_grpc

    d = pki["dir"]
    ctx = ssl.create_default_context(cafile=str(d / "ca.pem"))
    ctx.load_cert_chain(str(d / "client.pem"), str(d / "client.key"))
    with httpx.Client(base_url=f"https://127.0.0.1:{tls_srv.http_port}", verify=ctx) as c:
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        assert c.get("/metrics").status_code == 200
        assert c.get("/openapi.json").status_code == 401
    creds = grpc.ssl_channel_credentials(pki["ca"], pki["client_key"], pki["client_cert"])
    with grpc.secure_channel(f"localhost:{tls_srv.grpc_port}", creds) as ch:
        st = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=10).status
        assert st == health_pb2.HealthCheckResponse.SERVING
        with pytest.raises(grpc.RpcError) as info:
            pose_service_pb2_grpc.PoseEstimatorStub(ch).ListObjects(pose_pb2.ListObjectsRequest(), timeout=10)
        assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED


def test_predict_cli_token_flag_and_env(tls_srv, pki, tmp_path, monkeypatch):
    from crt6d.client import predict

    d = pki["dir"]
    img = tmp_path / "img.png"
    img.write_bytes(PNG)
    (tmp_path / "K.json").write_text(json.dumps(CAM))
    (tmp_path / "d.json").write_text(json.dumps(DETS[:1]))
    common = ["--image", str(img), "--camera", str(tmp_path / "K.json"), "--detections", str(tmp_path / "d.json"),
              "--json", "--ca", str(d / "ca.pem"), "--cert", str(d / "client.pem"), "--key", str(d / "client.key"),
              "--retries", "1"]  # fmt: skip
    for server in (f"https://127.0.0.1:{tls_srv.http_port}", f"grpcs://localhost:{tls_srv.grpc_port}"):
        monkeypatch.delenv("CRT6D_TOKEN", raising=False)
        out = io.StringIO()
        assert predict.main(["--server", server, *common, "--token", TOKEN], stdout=out) == 0, out.getvalue()
        assert len(json.loads(out.getvalue())["poses"]) == 1
        monkeypatch.setenv("CRT6D_TOKEN", TOKEN)
        out = io.StringIO()
        assert predict.main(["--server", server, *common], stdout=out) == 0, out.getvalue()
        monkeypatch.delenv("CRT6D_TOKEN")
        assert predict.main(["--server", server, *common], stdout=io.StringIO()) != 0


# ------------------------------------------------------------------------------------------------ SIGTERM
def test_sigterm_with_a_grpc_stream_in_flight_finishes_its_frames(checkpoint):
    with fuzz.ServerProcess(checkpoint, extra=["--max-delay-ms", "1500", "--max-batch-size", "8"]) as s:
        frames = []
        for i in range(4):
            f = to_proto(body(dets=DETS[:1]))
            f.frame_id = 10 + i
            frames.append(f)
        sent_all = threading.Event()

        def gen():
            yield from frames
            sent_all.set()
            time.sleep(1.0)  # keep the stream open while the server drains

        with grpc.insecure_channel(s.target) as ch:
            stub = pose_service_pb2_grpc.PoseEstimatorStub(ch)
            result: dict = {}
            th = threading.Thread(target=lambda: result.setdefault("out", list(stub.StreamEstimate(gen(), timeout=60))))
            th.start()
            assert sent_all.wait(10)
            time.sleep(0.3)  # frames accepted, waiting in the batcher (max delay 1.5 s)
            t0 = time.monotonic()
            s.proc.send_signal(15)
            th.join(30)
            rc = s.proc.wait(20)
            elapsed = time.monotonic() - t0
    out = result["out"]
    assert [o.frame_id for o in out] == [10, 11, 12, 13]
    assert all(o.WhichOneof("result") == "response" and len(o.response.poses) == 1 for o in out)
    assert rc == 0 and elapsed < 12


def test_zz_report_growth():
    """Prints the measured growth table (run with -s)."""
    for name, mb in GROWTH.items():
        print(f"[rss] {name:<40} +{mb:.1f} MiB")
    assert all(mb < MAX_GROWTH_MB for mb in GROWTH.values())


