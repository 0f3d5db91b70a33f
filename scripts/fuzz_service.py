"""Fuzz a real ``crt6d serve`` over both transports and print a summary table.

REST: ``schemathesis run URL/openapi.json --checks all`` (with ``schemathesis.toml`` at the repository root:
its hooks give generated estimate requests a decodable image, bboxes that overlap it and rotations as
initial R, rules no schema can state), so every operation, both request content types of
``POST /v1/estimate`` (JSON and multipart) and both generation modes (schema-valid and schema-violating)
are checked: no 5xx, schema-valid bodies accepted, schema-violating ones refused, every status, content
type, header and body as documented, undeclared methods answered 405 with ``Allow``. gRPC: hypothesis
builds ``crt6d.v1`` protobuf messages (wild and near-valid numbers, images that are garbage, valid,
header bombs or raw RGB of any claimed size) for ``Estimate``, ``StreamEstimate`` and ``ListObjects``,
plus bytes that are no protobuf message at all.

The run fails (exit 1) on any schemathesis failure, any REST 5xx or gRPC INTERNAL / UNKNOWN / DATA_LOSS,
when the server is not healthy afterwards, or when its RSS grew by more than ``--max-rss-growth-mb``. ::

    python scripts/fuzz_service.py                      # full run: 1000 cases per REST operation, 1000 gRPC calls
    python scripts/fuzz_service.py --rest-cases 200 --grpc-cases 200 --seed 1
    python scripts/fuzz_service.py --server http://127.0.0.1:8080 --grpc 127.0.0.1:50051 [--token T]

Without ``--server`` it starts ``crt6d serve`` on a random-weight ``cpu``-preset checkpoint (free ports) and
also checks that it exits cleanly on SIGTERM; with ``--server URL`` it fuzzes the server running there (REST,
and gRPC when ``--grpc HOST:PORT`` is given), whose memory it does not watch.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from pathlib import Path

SERVER_ERRORS_GRPC = {"INTERNAL", "UNKNOWN", "DATA_LOSS"}
SERVER_LIMITS = ["--max-image-bytes", "2000000", "--max-image-pixels", "4000000"]  # of the server it starts


# ------------------------------------------------------------------------------------------- payloads
def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bomb(width: int, height: int) -> bytes:
    """A valid all-black 8-bit grey PNG of ``width`` x ``height`` (14000 x 14000: 190 KB, 588 MB once
    decoded to RGB), compressed row by row so that building it stays small in memory."""
    comp = zlib.compressobj(9)
    row = b"\x00" * (1 + width)
    parts = [comp.compress(row) for _ in range(height)]
    idat = b"".join(parts) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` and whose pixel data is a few bytes."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 64)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


def radiance_hdr(width: int = 64, height: int = 64) -> bytes:
    """A Radiance HDR (RGBE) image, a format OpenCV reads but the service does not accept."""
    head = f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {height} +X {width}\n".encode()
    return head + b"\x80\x80\x80\x81" * (width * height)


def small_png(width: int = 96, height: int = 80) -> bytes:
    import numpy as np

    y, x = np.mgrid[0:height, 0:width]
    img = np.stack([x * 255 // width, y * 255 // height, np.full_like(x, 90)], -1).astype(np.uint8)
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(height))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(raw)) + _png_chunk(b"IEND", b"")


# --------------------------------------------------------------------------------------------- server
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    """Resident set size of ``pid`` in MiB (Linux)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class RssSampler:
    """Peak RSS of a process while a block runs (sampled every ``period`` s)."""

    def __init__(self, pid: int, period: float = 0.005) -> None:
        self.pid, self.period = pid, period
        self.before = self.peak = self.after = 0.0
        self._stop = threading.Event()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.peak = max(self.peak, rss_mb(self.pid))
            except OSError:
                return
            time.sleep(self.period)

    def __enter__(self) -> "RssSampler":
        self.before = self.peak = rss_mb(self.pid)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        time.sleep(0.05)
        self._stop.set()
        self._thread.join(5)
        self.after = rss_mb(self.pid)
        self.peak = max(self.peak, self.after)

    @property
    def growth(self) -> float:
        """Peak minus before, MiB."""
        return self.peak - self.before


class ServerProcess:
    """``crt6d serve`` in a subprocess on free ports (REST + gRPC), ready when entered."""

    def __init__(self, checkpoint: Path | None = None, extra: list[str] = (), env: dict | None = None,
                 tls: bool = False) -> None:  # fmt: skip
        self.checkpoint = checkpoint
        self.extra = list(extra)
        self.env = env
        self.tls = tls
        self.http_port, self.grpc_port = free_port(), free_port()
        self.proc: subprocess.Popen | None = None
        self._tmp: tempfile.TemporaryDirectory | None = None
        self.log_path: Path | None = None

    @property
    def url(self) -> str:
        return f"{'https' if self.tls else 'http'}://127.0.0.1:{self.http_port}"

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def __enter__(self) -> "ServerProcess":
        self._tmp = tempfile.TemporaryDirectory(prefix="crt6d-fuzz-")
        if self.checkpoint is None:
            from crt6d.model.checkpoint import make_random_checkpoint

            self.checkpoint = make_random_checkpoint(Path(self._tmp.name) / "random-cpu.safetensors", preset="cpu")
        cmd = [sys.executable, "-m", "crt6d.client.cli", "serve", "--checkpoint", str(self.checkpoint),
               "--host", "127.0.0.1", "--http-port", str(self.http_port), "--grpc-port", str(self.grpc_port),
               "--device", "cpu", "--torch-threads", "1", "--max-delay-ms", "2", "--grace-s", "10", *self.extra]  # fmt: skip
        self.log_path = Path(self._tmp.name) / "server.log"
        self._log = open(self.log_path, "w")
        env = {**os.environ, **(self.env or {})}
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env)
        self.wait_ready()
        return self

    def log_text(self) -> str:
        return self.log_path.read_text() if self.log_path else ""

    def wait_ready(self, timeout: float = 120.0) -> None:
        import grpc
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        deadline = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log_text()}")
            try:
                if self.tls:  # probe the gRPC port (health is open without a token)
                    with socket.create_connection(("127.0.0.1", self.grpc_port), timeout=1):
                        pass
                    if "ready: preset" in self.log_text():
                        return
                else:
                    with grpc.insecure_channel(self.target) as ch:
                        st = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=1).status
                    if st == health_pb2.HealthCheckResponse.SERVING:
                        return
            except (OSError, grpc.RpcError):
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"server not ready after {timeout} s:\n{self.log_text()}")
            time.sleep(0.2)

    def healthy(self) -> bool:
        import httpx

        try:
            return httpx.get(f"{self.url}/readyz", timeout=5, verify=False).status_code == 200
        except httpx.HTTPError:
            return False

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(10)

    def __exit__(self, *exc) -> None:
        self.stop()
        self._log.close()
        if self._tmp is not None:
            self._tmp.cleanup()


# ----------------------------------------------------------------------------------------- REST fuzzing
REPO = Path(__file__).resolve().parents[1]


def fuzz_rest(url: str, cases: int, seed: int, headers: dict | None = None, timeout: float = 1800.0,
              tls_verify: bool = True) -> dict:  # fmt: skip
    """``schemathesis run URL/openapi.json -c all --seed SEED --max-examples CASES`` (every check; the hooks and
    settings of ``schemathesis.toml``; ``cases`` per operation) -> {"cases", "status": Counter, "errors": [...],
    "by_op", "returncode", "output"}. ``errors``: schemathesis's failures and every 5xx; the status counts come
    from its HAR report."""
    headers = dict(headers or {})
    with tempfile.TemporaryDirectory(prefix="crt6d-st-") as tmp:
        har, report = Path(tmp) / "run.har", Path(tmp) / "run.json"
        cmd = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(REPO / "schemathesis.toml"), "--no-color",
               "run", f"{url}/openapi.json", "--checks", "all", "--seed", str(seed), "--max-examples", str(cases),
               "--workers", "1", "--request-timeout", "60", "--generation-database", "none", "--report", "har,json",
               "--report-har-path", str(har), "--report-json-path", str(report)]  # fmt: skip
        if not tls_verify:
            cmd += ["--tls-verify", "false"]
        for name, value in headers.items():
            cmd += ["--header", f"{name}: {value}"]
        # cwd: the hooks' path in schemathesis.toml is relative to the repository root
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
        output = proc.stdout + proc.stderr
        status: collections.Counter = collections.Counter()
        by_op: collections.Counter = collections.Counter()
        errors: list[str] = []
        entries = json.loads(har.read_text())["log"]["entries"] if har.exists() else []
        for entry in entries:
            req, code = entry["request"], entry["response"]["status"]
            path = "/" + req["url"].split("://", 1)[-1].partition("/")[2]
            media = next((h["value"] for h in req["headers"] if h["name"].lower() == "content-type"), "")
            status[code] += 1
            by_op[f"{req['method']} {path} {media.split(';')[0]}".strip()] += 1
            if code >= 500:
                text = (entry["response"].get("content") or {}).get("text") or ""
                errors.append(f"{req['method']} {path} {media.split(';')[0]} -> {code}: {text[:300]}")
        summary = json.loads(report.read_text()) if report.exists() else {}
    for f in summary.get("failures", []):
        errors.append(f"{f.get('code')} {f.get('title')}: {f.get('count')} ({', '.join(f.get('operations', []))})")
    for e in summary.get("errors", []):
        errors.append(f"schemathesis error: {str(e)[:300]}")
    if proc.returncode != 0 and not errors:
        errors.append(f"schemathesis exited with {proc.returncode}:\n{output[-2000:]}")
    return {"cases": sum(status.values()), "status": status, "errors": errors, "by_op": by_op,
            "returncode": proc.returncode, "output": output}  # fmt: skip


# ----------------------------------------------------------------------------------------- gRPC fuzzing
def _grpc_strategies(obj_ids: list[int]):
    from hypothesis import strategies as st

    from crt6d.proto.crt6d.v1 import pose_pb2

    png = small_png()
    wild = st.floats(allow_nan=True, allow_infinity=True, width=32)
    sane = st.floats(min_value=-2000, max_value=2000, allow_nan=False, width=32)
    number = st.one_of(wild, sane, st.sampled_from([0.0, 1e-30, 1.6e38, -1.6e38, 1e-45]))
    positive = st.one_of(st.floats(min_value=50, max_value=1500, width=32), number)
    obj_id = st.one_of(st.sampled_from(obj_ids), st.integers(-(2**31), 2**31 - 1))
    bbox = st.one_of(
        st.tuples(st.floats(0, 80), st.floats(0, 60), st.floats(1, 60), st.floats(1, 60)).map(list),
        st.lists(number, max_size=6),
    )
    rot = st.one_of(st.just([1.0, 0, 0, 0, 1, 0, 0, 0, 1]), st.lists(number, max_size=12))
    trans = st.one_of(st.tuples(sane, sane, st.floats(100, 3000)).map(list), st.lists(number, max_size=4))

    @st.composite
    def image(draw, msg):
        kind = draw(st.sampled_from(["png", "png", "png", "garbage", "bomb_header", "hdr", "raw", "raw_wild", "none"]))
        if kind == "png":
            msg.encoded = png
        elif kind == "garbage":
            msg.encoded = draw(st.binary(max_size=512))
        elif kind == "bomb_header":
            msg.encoded = png_header_only(draw(st.integers(1, 2**31 - 1)), draw(st.integers(1, 2**31 - 1)))
        elif kind == "hdr":
            msg.encoded = radiance_hdr(8, 8)
        elif kind == "raw":
            w, h = draw(st.integers(1, 64)), draw(st.integers(1, 64))
            msg.raw.width, msg.raw.height = w, h
            msg.raw.rgb = bytes(w * h * 3) if draw(st.booleans()) else draw(st.binary(max_size=64))
        elif kind == "raw_wild":
            msg.raw.width, msg.raw.height = draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 2**32 - 1))
            msg.raw.rgb = draw(st.binary(max_size=64))

    @st.composite
    def request(draw):
        msg = pose_pb2.EstimateRequest()
        draw(image(msg))
        if draw(st.integers(0, 9)) > 0:
            msg.camera.fx, msg.camera.fy = draw(positive), draw(positive)
            msg.camera.cx, msg.camera.cy = draw(number), draw(number)
            if draw(st.integers(0, 4)) == 0:
                msg.camera.k.extend(draw(st.lists(number, max_size=12)))
        for _ in range(draw(st.integers(0, 5))):
            d = msg.detections.add(obj_id=draw(obj_id), bbox=draw(bbox))
            if draw(st.booleans()):
                d.score = draw(number)
            if draw(st.integers(0, 3)) == 0:
                d.initial_pose.r.extend(draw(rot))
                d.initial_pose.t.extend(draw(trans))
        if draw(st.booleans()):
            msg.options.iterations = draw(st.integers(0, 2**32 - 1) | st.integers(0, 4))
        msg.options.trace = draw(st.booleans())
        msg.options.trace_keypoints = draw(st.booleans())
        if draw(st.integers(0, 3)) == 0:
            msg.options.deadline_ms = draw(st.integers(0, 2**32 - 1))
        msg.request_id = draw(st.text(max_size=300))
        msg.frame_id = draw(st.integers(0, 2**64 - 1))
        return msg

    return request()


def fuzz_grpc(target: str, cases: int, seed: int, metadata: tuple = (), credentials=None) -> dict:
    import grpc
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed
    from hypothesis import strategies as st

    from crt6d.proto.crt6d.v1 import pose_pb2, pose_service_pb2_grpc

    channel = grpc.secure_channel(target, credentials) if credentials else grpc.insecure_channel(target)
    stub = pose_service_pb2_grpc.PoseEstimatorStub(channel)
    raw_estimate = channel.unary_unary("/crt6d.v1.PoseEstimator/Estimate")  # bytes in, bytes out
    obj_ids = [o.obj_id for o in stub.ListObjects(pose_pb2.ListObjectsRequest(), metadata=metadata, timeout=30).objects]
    status: collections.Counter = collections.Counter()
    calls: collections.Counter = collections.Counter()
    errors: list[str] = []

    def note(code: str, what: str, detail: str = "") -> None:
        status[code] += 1
        if code in SERVER_ERRORS_GRPC:
            errors.append(f"{what} -> {code}: {detail[:300]}")

    @hseed(seed)
    @settings(max_examples=cases, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(kind=st.sampled_from(["unary"] * 6 + ["stream", "list", "bytes"]), msgs=st.lists(_grpc_strategies(obj_ids), min_size=1, max_size=3),
           junk=st.binary(max_size=256))  # fmt: skip
    def run(kind, msgs, junk) -> None:
        calls[kind] += 1
        try:
            if kind == "unary":
                stub.Estimate(msgs[0], metadata=metadata, timeout=60)
                note("OK", "Estimate")
            elif kind == "list":
                stub.ListObjects(pose_pb2.ListObjectsRequest(), metadata=metadata, timeout=30)
                note("OK", "ListObjects")
            elif kind == "bytes":
                raw_estimate(junk, metadata=metadata, timeout=30)
                note("OK", "Estimate(bytes)")
            else:
                out = list(stub.StreamEstimate(iter(msgs), metadata=metadata, timeout=60))
                if len(out) != len(msgs):
                    errors.append(f"StreamEstimate: {len(msgs)} frames in, {len(out)} results out")
                for o in out:
                    code = o.error.code if o.WhichOneof("result") == "error" else "OK"
                    note(f"stream:{code}", "StreamEstimate frame", o.error.message)
                    if code in SERVER_ERRORS_GRPC:
                        status[code] += 1
        except grpc.RpcError as exc:
            note(exc.code().name, kind, exc.details() or "")

    run()
    channel.close()
    return {"cases": sum(calls.values()), "status": status, "errors": errors, "by_op": calls}


# -------------------------------------------------------------------------------------------- reporting
def server_error_count(rest: dict | None, grpc_: dict | None) -> tuple[int, int]:
    r = sum(n for k, n in (rest or {"status": {}})["status"].items() if isinstance(k, int) and k >= 500)
    r += (rest or {"status": {}})["status"].get("transport-error", 0)
    g = sum(n for k, n in (grpc_ or {"status": {}})["status"].items() if k.split(":")[-1] in SERVER_ERRORS_GRPC)
    return r, g


def print_table(rows: list[tuple[str, dict, int, tuple[float, float, float]]]) -> None:
    print(f"{'transport':<10} {'cases':>6} {'server errors':>14} {'RSS before MiB':>15} {'peak':>8} {'after':>8}  statuses")
    for name, res, errs, (before, peak, after) in rows:
        st = ", ".join(f"{k}: {v}" for k, v in sorted(res["status"].items(), key=lambda kv: str(kv[0])))
        print(f"{name:<10} {res['cases']:>6} {errs:>14} {before:>15.1f} {peak:>8.1f} {after:>8.1f}  {st}")


class RemoteServer:
    """A server already running at ``url`` (REST) and ``target`` (gRPC, or None): fuzzed, not started or
    stopped; its memory is not watched (it may run on another machine)."""

    def __init__(self, url: str, target: str | None, tls_verify: bool = True) -> None:
        self.url, self.target, self.tls_verify, self.pid = url.rstrip("/"), target, tls_verify, None

    def healthy(self) -> bool:
        import httpx

        try:
            return httpx.get(f"{self.url}/readyz", timeout=5, verify=self.tls_verify).status_code == 200
        except httpx.HTTPError:
            return False

    def stop(self) -> int:
        return 0


def _rss(pid: int | None) -> float:
    return float("nan") if pid is None else rss_mb(pid)


def run_fuzz(srv, rest_cases: int, grpc_cases: int, seed: int, token: str | None = None,
             max_rss_growth_mb: float = 200.0, show_errors: int = 10) -> tuple[bool, dict]:  # fmt: skip
    """Fuzz ``srv`` (a :class:`ServerProcess` or :class:`RemoteServer`) over both transports and print the table
    -> (ok, {"rest": fuzz_rest's result, "grpc": fuzz_grpc's}); ok: no failure, no server error, the server
    healthy afterwards and its RSS grown by at most ``max_rss_growth_mb``."""
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    metadata = (("authorization", f"Bearer {token}"),) if token else ()
    start_rss = _rss(srv.pid)
    t0 = time.monotonic()
    rows, results = [], {}
    if rest_cases:
        with RssSampler(srv.pid) if srv.pid else contextlib.nullcontext() as s:
            results["rest"] = fuzz_rest(srv.url, rest_cases, seed, headers, tls_verify=getattr(srv, "tls_verify", True))
        rss = (s.before, s.peak, s.after) if s else (float("nan"),) * 3
        rows.append(("REST", results["rest"], server_error_count(results["rest"], None)[0], rss))
    if grpc_cases and srv.target:
        with RssSampler(srv.pid) if srv.pid else contextlib.nullcontext() as s:
            results["grpc"] = fuzz_grpc(srv.target, grpc_cases, seed, metadata)
        rss = (s.before, s.peak, s.after) if s else (float("nan"),) * 3
        rows.append(("gRPC", results["grpc"], server_error_count(None, results["grpc"])[1], rss))
    elif grpc_cases:
        print("gRPC: not fuzzed (no --grpc HOST:PORT given)")
    healthy = srv.healthy()
    end_rss = _rss(srv.pid)
    print_table(rows)
    for name, res in results.items():
        print(f"{name} calls:", ", ".join(f"{k}: {v}" for k, v in sorted(res["by_op"].items())))
    print(f"server healthy afterwards: {healthy}; RSS {start_rss:.1f} -> {end_rss:.1f} MiB "
          f"(+{end_rss - start_rss:.1f}); {time.monotonic() - t0:.0f} s")  # fmt: skip
    errors = [e for r in results.values() for e in r["errors"]]
    for e in errors[:show_errors]:
        print("  ", e)
    if errors and "rest" in results and results["rest"]["returncode"] != 0:
        print(results["rest"]["output"][-6000:])
    bad = sum(r[2] for r in rows) + len(errors)
    grew = end_rss - start_rss
    return bad == 0 and healthy and not grew > max_rss_growth_mb, results  # nan (not watched) passes


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rest-cases", type=int, default=1000, help="schemathesis --max-examples: cases per REST "
                   "operation (0: no REST)")  # fmt: skip
    p.add_argument("--grpc-cases", type=int, default=1000, help="gRPC calls (0: no gRPC)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--server", metavar="URL", help="fuzz the server running at URL (http://HOST:8080) instead of "
                   "starting one")  # fmt: skip
    p.add_argument("--grpc", metavar="HOST:PORT", help="with --server: its gRPC address (plaintext); without it "
                   "only REST is fuzzed")  # fmt: skip
    p.add_argument("--token", default=None, help="bearer token for both transports (a server with --auth-token-file)")
    p.add_argument("--no-tls-verify", action="store_true", help="with an https --server: do not verify its certificate")
    p.add_argument("--checkpoint", type=Path, default=None, help="default: a random-weight cpu-preset checkpoint")
    p.add_argument("--max-rss-growth-mb", type=float, default=200.0)
    p.add_argument("--show-errors", type=int, default=10)
    args = p.parse_args(argv)
    if args.grpc and not args.server:
        p.error("--grpc needs --server (without it the script starts its own server, both ports)")
    if args.server:
        srv = RemoteServer(args.server, args.grpc, tls_verify=not args.no_tls_verify)
        ok, _ = run_fuzz(srv, args.rest_cases, args.grpc_cases, args.seed, args.token, args.max_rss_growth_mb,
                         args.show_errors)  # fmt: skip
    else:
        with ServerProcess(args.checkpoint, extra=SERVER_LIMITS) as srv:
            ok, _ = run_fuzz(srv, args.rest_cases, args.grpc_cases, args.seed, args.token, args.max_rss_growth_mb,
                             args.show_errors)  # fmt: skip
            if srv.stop() != 0:
                ok = False
                print("server did not exit cleanly on SIGTERM")
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
