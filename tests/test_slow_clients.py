"""Slow and idle clients cannot hold connections: REST head timeout and body minimum rate (408, closed),
a connection cap on both ports, gRPC handshake and idle timeouts. Raw sockets against a real Runner with
short limits; the measured close times are printed with ``-s``."""

from __future__ import annotations

import sys
from pathlib import Path as _Path

sys.path.insert(0, str(_Path(__file__).resolve().parent))

import json
import logging
import socket
import statistics
import threading
import time

import pytest

torch = pytest.importorskip("torch")
httpx = pytest.importorskip("httpx")
grpc = pytest.importorskip("grpc")

from test_service import DETS, ServerThread, _config, body  # noqa: E402

from crt6d.service.config import ServiceConfig  # noqa: E402
from crt6d.service.grpc_server import server_options  # noqa: E402

HEAD_S, GRACE_S, MIN_RATE, IDLE_S = 1.0, 1.0, 1024.0, 1.5
MARGIN_S = 3.0  # a loaded 2-core machine: server, clients and probes share one process
HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes.fromhex("000000040000000000")  # + empty SETTINGS


@pytest.fixture(scope="module")
def engine():
    from crt6d.model.checkpoint import make_random_checkpoint
    from crt6d.service.engine import load_engine
    import tempfile

    torch.set_num_threads(1)
    path = make_random_checkpoint(_Path(tempfile.mkdtemp()) / "random-cpu.safetensors", preset="cpu")
    return load_engine(path, device="cpu")


@pytest.fixture(scope="module")
def slow(engine):
    cfg = _config(http_header_timeout_s=HEAD_S, http_body_grace_s=GRACE_S, http_body_min_rate=MIN_RATE,
                  grpc_handshake_timeout_s=HEAD_S, grpc_max_connection_idle_s=IDLE_S)
    with ServerThread(cfg, engine) as s:
        yield s


@pytest.fixture(scope="module")
def capped(engine):
    cfg = _config(http_max_connections=8, grpc_max_connections=4, warmup=False)
    with ServerThread(cfg, engine) as s:
        yield s


def _connect(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.setblocking(False)
    return sock


class _Trickler:
    """Raw clients that each send their opening bytes and then one byte every ``every_s``; records when the
    server closed each one (seconds after its connect) and what it answered."""

    def __init__(self, port: int, openings: list[bytes], every_s: float = 0.5) -> None:
        self.port, self.openings, self.every_s = port, openings, every_s
        self.closed_after: list[float | None] = [None] * len(openings)
        self.answers = [b""] * len(openings)
        self.bytes_sent = [0] * len(openings)

    def run(self, limit_s: float) -> None:
        socks, t0 = [], []
        for opening in self.openings:
            socks.append(_connect(self.port))
            t0.append(time.monotonic())
            socks[-1].send(opening)
        next_byte = time.monotonic() + self.every_s
        end = time.monotonic() + limit_s
        while time.monotonic() < end and any(c is None for c in self.closed_after):
            now = time.monotonic()
            for i, sock in enumerate(socks):
                if self.closed_after[i] is not None:
                    continue
                try:
                    data = sock.recv(65536)
                    if not data:
                        self.closed_after[i] = now - t0[i]
                    self.answers[i] += data
                except BlockingIOError:
                    if now >= next_byte:
                        try:
                            self.bytes_sent[i] += sock.send(b"a")
                        except OSError:
                            self.closed_after[i] = now - t0[i]
                except OSError:  # reset
                    self.closed_after[i] = now - t0[i]
            if now >= next_byte:
                next_byte += self.every_s
            time.sleep(0.02)
        for sock in socks:
            sock.close()


def _probe(url: str, stop: threading.Event, latencies: list[float]) -> None:
    """GET /healthz on a fresh connection every 0.2 s."""
    with httpx.Client(timeout=10, limits=httpx.Limits(max_keepalive_connections=0)) as c:
        while not stop.is_set():
            t = time.monotonic()
            r = c.get(f"{url}/healthz")
            assert r.status_code == 200
            latencies.append(time.monotonic() - t)
            stop.wait(0.2)


def _legit_slow_upload(port: int, out: dict) -> None:
    """A valid estimate (140 kB) whose headers come in pieces and whose body comes at 64 KiB/s: it takes longer
    than the grace period but never falls below the minimum rate, so it must be served."""
    payload = json.dumps(body(dets=DETS[:1])).encode()
    head = (b"POST /v1/estimate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: " + str(len(payload)).encode() + b"\r\n\r\n")
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    t0 = time.monotonic()
    for piece in (head[:20], head[20:50], head[50:]):
        sock.sendall(piece)
        time.sleep(0.2)
    for k in range(0, len(payload), 16384):
        sock.sendall(payload[k:k + 16384])
        time.sleep(0.25)
    out["upload_s"] = time.monotonic() - t0
    answer = b""
    while b"\r\n\r\n" not in answer:
        data = sock.recv(65536)
        if not data:
            break
        answer += data
    out["answer"] = answer
    sock.close()


def test_slow_rest_clients_are_closed_and_health_stays_fast(slow, caplog):
    header_trickle = [b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: "] * 35
    # a body within the size limit (read, too slowly), and one announced too large (413 at once, then trickled)
    body_trickle = [b"POST /v1/estimate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                    b"Content-Length: %d\r\n\r\n{" % n for n in [1_000_000] * 10 + [10_000_000] * 5]
    clients = _Trickler(slow.runner.http_port, header_trickle + body_trickle)
    stop, latencies, legit = threading.Event(), [], {}
    probe = threading.Thread(target=_probe, args=(slow.url, stop, latencies), daemon=True)
    upload = threading.Thread(target=_legit_slow_upload, args=(slow.runner.http_port, legit), daemon=True)
    with caplog.at_level(logging.INFO, logger="crt6d.service"):
        probe.start()
        upload.start()
        clients.run(limit_s=HEAD_S + GRACE_S + 2 * MARGIN_S)
        upload.join(30)
        stop.set()
        probe.join(10)
    assert all(c is not None for c in clients.closed_after), clients.closed_after
    heads, bodies = clients.closed_after[:35], clients.closed_after[35:]
    print(f"\n[slow clients] head timeout {HEAD_S} s: 35 closed after {min(heads):.2f}..{max(heads):.2f} s "
          f"(median {statistics.median(heads):.2f}); body {MIN_RATE:g} B/s after {GRACE_S} s: 15 closed after "
          f"{min(bodies):.2f}..{max(bodies):.2f} s; /healthz x{len(latencies)}: max {max(latencies) * 1000:.0f} ms, "
          f"median {statistics.median(latencies) * 1000:.0f} ms; legit upload {legit.get('upload_s', 0):.1f} s")
    # the head timeout counts from the connection, however busy the client keeps it
    assert all(HEAD_S - 0.1 <= c <= HEAD_S + MARGIN_S for c in heads), heads
    assert min(clients.bytes_sent[:35]) >= 1  # they were sending
    # the body must average MIN_RATE after the grace period: closed at the grace period, not at the 10 MB
    assert all(GRACE_S - 0.1 <= c <= GRACE_S + MARGIN_S for c in bodies), bodies
    answers = [a.split(b"\r\n")[0] for a in clients.answers]
    assert set(answers[:45]) == {b"HTTP/1.1 408 Request Timeout"}, set(answers[:45])
    assert set(answers[45:]) == {b"HTTP/1.1 413 Request Entity Too Large"}, set(answers[45:])
    assert len(latencies) >= 5 and max(latencies) < 1.0, latencies
    assert legit["upload_s"] > GRACE_S + 0.5 and legit["answer"].startswith(b"HTTP/1.1 200 "), legit["answer"][:300]
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], [r.getMessage() for r in caplog.records]
    assert httpx.get(f"{slow.url}/healthz", timeout=10).status_code == 200


def _raw_grpc(port: int, preface: bool) -> tuple[socket.socket, float]:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    if preface:
        sock.sendall(HTTP2_PREFACE)
    return sock, time.monotonic()


def _closed_after(sock: socket.socket, t0: float, limit_s: float, received: bytearray | None = None) -> float | None:
    """Seconds from ``t0`` until the server closed ``sock`` (what it sent goes to ``received``); None = still open."""
    end = t0 + limit_s
    while (left := end - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            data = sock.recv(65536)
            if received is not None:
                received += data
            if not data:
                return time.monotonic() - t0
        except TimeoutError:
            return None
        except OSError:
            return time.monotonic() - t0
    return None


def test_grpc_closes_silent_and_idle_connections(slow):
    port = slow.runner.grpc_port
    silent = [_raw_grpc(port, preface=False) for _ in range(10)]  # never send the HTTP/2 preface
    idle = [_raw_grpc(port, preface=True) for _ in range(5)]  # preface, then no call
    silent_s = [_closed_after(s, t0, HEAD_S + MARGIN_S) for s, t0 in silent]
    idle_s = [_closed_after(s, t0, IDLE_S + MARGIN_S) for s, t0 in idle]
    for s, _ in silent + idle:
        s.close()
    print(f"\n[grpc] handshake timeout {HEAD_S} s: 10 silent closed after {min(silent_s):.2f}..{max(silent_s):.2f} s; "
          f"idle {IDLE_S} s: 5 idle closed after {min(idle_s):.2f}..{max(idle_s):.2f} s")
    assert all(c is not None and HEAD_S - 0.1 <= c for c in silent_s), silent_s
    assert all(c is not None and 0.8 * IDLE_S <= c for c in idle_s), idle_s  # grpc core's idle timer is coarse
    with grpc.insecure_channel(slow.target) as ch:  # real clients are still served
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        assert health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=10).status == 1


def _partial_request(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # the head never ends
    return sock


def test_connection_caps_refuse_beyond_them(capped):
    held = [_partial_request(capped.runner.http_port) for _ in range(8)]
    time.sleep(0.2)
    r = httpx.get(f"{capped.url}/healthz", timeout=10)  # the 9th connection
    assert r.status_code == 503 and r.headers["connection"] == "close", (r.status_code, r.headers)
    for sock in held[:3]:
        sock.close()
    deadline = time.monotonic() + 5
    while (r := httpx.get(f"{capped.url}/healthz", timeout=10)).status_code != 200 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert r.status_code == 200
    for sock in held[3:]:
        sock.close()
    # gRPC: a connection beyond the cap is closed as soon as it is accepted; those within it stay open
    port = capped.runner.grpc_port
    within = [_raw_grpc(port, preface=True) for _ in range(4)]
    time.sleep(0.2)
    beyond, t0 = _raw_grpc(port, preface=True)
    closed = _closed_after(beyond, t0, 5.0)
    still_open = [_closed_after(s, time.monotonic(), 0.3) is None for s, _ in within]
    print(f"\n[caps] REST 9th connection: 503; gRPC 5th connection closed after {closed:.2f} s")
    assert closed is not None and closed < 2.0 and all(still_open), (closed, still_open)
    for s, _ in within + [(beyond, t0)]:
        s.close()


def test_settings_reach_grpc_core():
    opts = dict(server_options(ServiceConfig(grpc_max_connection_age_grace_s=None, grpc_max_connection_idle_s=300)))
    assert opts["grpc.server_handshake_timeout_ms"] == 10_000 and opts["grpc.max_connection_idle_ms"] == 300_000
    assert opts["grpc.max_connection_age_ms"] == 1_800_000 and opts["grpc.max_connection_age_grace_ms"] == 2**31 - 1
    assert opts["grpc.max_allowed_incoming_connections"] == 1024 and opts["grpc.keepalive_time_ms"] == 7_200_000


@pytest.mark.parametrize("base", ["httptools", "h11"])
def test_both_uvicorn_protocols_are_guarded(base):
    """The guard over uvicorn's h11 protocol too (the fallback without httptools), on a bare ASGI app."""
    import asyncio

    import uvicorn
    from uvicorn.protocols.http.h11_impl import H11Protocol

    from crt6d.service.http_protocol import guarded_protocol

    if base == "httptools":
        pytest.importorskip("httptools")
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol as cls
    else:
        cls = H11Protocol

    async def app(scope, receive, send):
        size, more = 0, True
        while more:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            size, more = size + len(msg.get("body", b"")), msg.get("more_body", False)
        await send({"type": "http.response.start", "status": 200, "headers": [(b"content-length", b"2")]})
        await send({"type": "http.response.body", "body": b"ok"})

    server = uvicorn.Server(uvicorn.Config(
        app, host="127.0.0.1", port=0, lifespan="off", log_level="warning",
        http=guarded_protocol(header_timeout_s=HEAD_S, body_min_rate=MIN_RATE, body_grace_s=GRACE_S, base=cls),
    ))
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_until_complete, args=(server.serve(),), daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 10
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.02)
        port = server.servers[0].sockets[0].getsockname()[1]
        # a keep-alive connection: one quick request, then a second one whose head never ends
        two = socket.create_connection(("127.0.0.1", port), timeout=10)
        two.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        first = b""
        while not first.endswith(b"ok") and (data := two.recv(4096)):
            first += data
        assert first.startswith(b"HTTP/1.1 200 ")
        time.sleep(0.5)  # idle between requests is the keep-alive timer's (5 s), not the head timeout's
        two.sendall(b"GET / HTTP/1.1\r\nHo")
        t_two = time.monotonic()
        clients = _Trickler(port, [b"GET / HTTP/1.1\r\nHost: x\r\nX-Slow: "] * 3 + [
            b"POST / HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n\r\n"] * 3)
        clients.run(limit_s=HEAD_S + GRACE_S + 2 * MARGIN_S)
        answer = bytearray()
        second = _closed_after(two, t_two, MARGIN_S, answer)
        two.close()
    finally:
        server.should_exit = True
        thread.join(10)
    assert all(c is not None and HEAD_S - 0.1 <= c <= HEAD_S + MARGIN_S for c in clients.closed_after), clients.closed_after
    assert {a.split(b"\r\n")[0] for a in clients.answers} == {b"HTTP/1.1 408 Request Timeout"}
    # the second request's head timed out too (the keep-alive timer would have waited 5 s)
    assert second is not None and HEAD_S - 0.1 <= second <= HEAD_S + MARGIN_S, second
    assert answer.startswith(b"HTTP/1.1 408 "), bytes(answer[:40])
