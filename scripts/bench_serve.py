"""Benchmark the served model: crops/s and p50/p99 latency against client concurrency, REST and gRPC,
with dynamic batching on and off (max batch 1), beside the offline model's crops/s at the same batch size.

    python scripts/bench_serve.py                       # random-weight cpu preset, 5 s per cell
    python scripts/bench_serve.py --checkpoint m.safetensors --duration 10 --concurrency 1 4 16 64

The server is a real ``crt6d serve`` subprocess (so client and server do not share a GIL); clients are
asyncio in this process (REST: a lean keep-alive HTTP/1.1 client, gRPC: grpc.aio), sending the bundled
sample image with ``--detections`` boxes per request (request bodies are built once); the "generator CPU"
column is what this process used (the generator shares the machine with the server). The offline figures time
``Engine.run_batch`` (crop tensors in, poses out; no image decoding or cropping) in a fresh process, the
server idle: its ceiling column is the best of both thread layouts (one model worker per core with one torch
thread each, and one worker with every core), measured before and after the served cells; "offline around"
is the served layout, measured right before and right after the cell (the machine's speed drifts), and
"served / around" the cell's crops/s over their mean. ``--repeat N`` runs every cell and the overload row N
times, interleaved, and prints medians (on a virtual machine whose speed swings, one run says little).
"errors" are failed requests; "rejected" are the admission's 429 / RESOURCE_EXHAUSTED answers. "model busy" is
the time inside the model per second, summed over the model workers (up to workers x 100 %). Prints a markdown
table, then the overload row (``--overload-clients`` REST clients that retry at once on 429: goodput) and
the stream row (one gRPC stream of ``--stream-frames`` frames: frames/s, latency, the server's RSS at the
start and end). With ``--overload-deadline-ms`` (default: the plain overload row's median latency; 0 = skip) the
overload row runs twice more with that per-request deadline, ``options.until`` = all and = deadline: how many
answers come back in time (200) and how many miss it (504), and the answered poses' mean iterations_run and
stop reasons (anytime refinement: a deadline request gets fewer refinement steps instead of a 504).
Throughput depends on the machine: say which one when you quote it.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import math
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "client" / "samples"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _payload(n_det: int) -> tuple[bytes, dict]:
    png = (SAMPLES / "sample.png").read_bytes()
    req = json.loads((SAMPLES / "sample_request.json").read_text())
    dets = [dict(req["detections"][i % len(req["detections"])]) for i in range(n_det)]
    for i, d in enumerate(dets):  # distinct crops
        d["bbox"] = [d["bbox"][0] + i, d["bbox"][1], d["bbox"][2], d["bbox"][3]]
    return png, {"camera": req["camera"], "detections": dets, "options": {}}


def _fit_objects(meta: dict, url: str) -> dict:
    """Detections whose obj_id the served model does not know get known ids (a random-weight checkpoint
    serves the procedural objects, the sample request names LM-O objects)."""
    import httpx

    known = [o["obj_id"] for o in httpx.get(f"{url}/v1/objects", timeout=30).json()["objects"]]
    dets = [dict(d, obj_id=d["obj_id"] if d["obj_id"] in known else known[i % len(known)])
            for i, d in enumerate(meta["detections"])]
    return {**meta, "detections": dets}


def _grpc_request(png: bytes, meta: dict):
    from crt6d.proto.crt6d.v1 import pose_pb2

    msg = pose_pb2.EstimateRequest(encoded=png, camera=pose_pb2.Camera(k=meta["camera"]["K"]))
    for d in meta["detections"]:
        msg.detections.add(obj_id=d["obj_id"], bbox=d["bbox"])
    return msg


class _RawHTTP:
    """A lean HTTP/1.1 keep-alive client for the load generator: one connection, a request built once,
    the response's status line and Content-Length read by hand. It shares the 2 cores with the server, and
    httpx spent about 7 ms of CPU per request of this size (0.6 cores in the overload row); this client
    spends a fraction of that, so the rows measure the server, not the generator."""

    def __init__(self, host: str, port: int, path: str, body: bytes, content_type: str = "application/json"):
        self.addr = (host, port)
        self.request = (f"POST {path} HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: {content_type}\r\n"
                        f"Content-Length: {len(body)}\r\n\r\n").encode() + body
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None
        self.body = b""  # the last response's body

    async def post(self) -> int:
        """Send the request, read the whole response; its status code (0: the connection failed)."""
        for attempt in range(2):
            try:
                if self.writer is None:
                    self.reader, self.writer = await asyncio.open_connection(*self.addr)
                self.writer.write(self.request)
                await self.writer.drain()
                head = await self.reader.readuntil(b"\r\n\r\n")
                lines = head.decode("latin-1").split("\r\n")
                status = int(lines[0].split(" ", 2)[1])
                fields = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:] if ln)}
                self.body = await self.reader.readexactly(int(fields.get("content-length", "0")))
                if fields.get("connection", "").lower() == "close":
                    await self.close()
                return status
            except (OSError, asyncio.IncompleteReadError, ValueError, IndexError):
                await self.close()
        return 0

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            try:
                await self.writer.wait_closed()
            except OSError:
                pass
        self.reader = self.writer = None


def _host_port(url: str) -> tuple[str, int]:
    host, port = url.split("//", 1)[1].rsplit(":", 1)
    return host, int(port)


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


async def _cell(transport: str, http_url: str, grpc_target: str, png: bytes, meta: dict, clients: int,
                duration: float) -> dict:
    import grpc
    import httpx

    from crt6d.proto.crt6d.v1 import pose_service_pb2_grpc

    body = json.dumps({**meta, "image": base64.b64encode(png).decode()}).encode()
    msg = _grpc_request(png, meta)
    lat: list[float] = []
    errors = rejected = 0
    async with httpx.AsyncClient(base_url=http_url, timeout=60,
                                 limits=httpx.Limits(max_connections=clients + 4)) as http, \
            grpc.aio.insecure_channel(grpc_target) as ch:
        stub = pose_service_pb2_grpc.PoseEstimatorStub(ch)

        raw = [_RawHTTP(*_host_port(http_url), "/v1/estimate", body) for _ in range(clients)]
        free = list(raw)

        async def once() -> str:
            """One request: "ok", "rejected" (429 / RESOURCE_EXHAUSTED: the admission refusing) or "error"."""
            if transport == "rest":
                conn = free.pop()
                try:
                    status = await conn.post()
                finally:
                    free.append(conn)
                return "ok" if status == 200 else "rejected" if status == 429 else "error"
            try:
                await stub.Estimate(msg, timeout=60)
                return "ok"
            except grpc.aio.AioRpcError as exc:
                return "rejected" if exc.code() == grpc.StatusCode.RESOURCE_EXHAUSTED else "error"

        async def worker(stop_at: float, record: bool) -> None:
            nonlocal errors, rejected
            while time.monotonic() < stop_at:
                t0 = time.perf_counter()
                outcome = await once()
                if record:
                    if outcome == "ok":
                        lat.append(time.perf_counter() - t0)
                    errors += outcome == "error"
                    rejected += outcome == "rejected"

        warm = time.monotonic() + min(1.0, duration / 3)
        await asyncio.gather(*[worker(warm, False) for _ in range(clients)])
        before = _model_stats((await http.get("/metrics")).text)
        t0, c0 = time.monotonic(), _cpu_s()
        await asyncio.gather(*[worker(t0 + duration, True) for _ in range(clients)])
        elapsed = time.monotonic() - t0
        client_cpu = (_cpu_s() - c0) / elapsed
        after = _model_stats((await http.get("/metrics")).text)
        for conn in raw:
            await conn.close()
    n = len(lat)
    return {
        "requests_per_s": n / elapsed,
        "crops_per_s": n * len(meta["detections"]) / elapsed,
        "p50_ms": float(np.percentile(lat, 50) * 1e3) if n else float("nan"),
        "p99_ms": float(np.percentile(lat, 99) * 1e3) if n else float("nan"),
        "errors": errors,
        "rejected": rejected,
        "model_busy": (after[0] - before[0]) / elapsed,  # share of wall time inside encode + decode
        "mean_batch": (after[2] - before[2]) / max(after[1] - before[1], 1),
        "client_cpu_cores": client_cpu,
    }


async def _overload(http_url: str, png: bytes, meta: dict, clients: int, duration: float,
                    options: dict | None = None) -> dict:
    """``clients`` REST clients that retry at once on 429: goodput (answered crops/s) and rejections;
    ``options`` (e.g. a deadline and ``until``) go into every request, and the answers' iterations_run and
    stop reasons are counted, their 504s (deadline exceeded) apart from the other failures."""
    import httpx

    opts = {**meta.get("options", {}), **(options or {})}
    body = json.dumps({**meta, "options": opts, "image": base64.b64encode(png).decode()}).encode()
    ok = rejected = failed = late = 0
    steps: list[int] = []
    reasons: dict[str, int] = {}
    lat: list[float] = []
    before = _model_stats(httpx.get(f"{http_url}/metrics", timeout=30).text)

    async def worker(stop_at: float) -> None:
        nonlocal ok, rejected, failed, late
        conn = _RawHTTP(*_host_port(http_url), "/v1/estimate", body)
        try:
            while time.monotonic() < stop_at:
                t0 = time.perf_counter()
                status = await conn.post()
                if status == 200:
                    ok += 1
                    lat.append(time.perf_counter() - t0)
                    if options:
                        for p in json.loads(conn.body).get("poses", ()):
                            steps.append(int(p["iterations_run"]))
                            reasons[p.get("stop_reason", "")] = reasons.get(p.get("stop_reason", ""), 0) + 1
                elif status == 429:
                    rejected += 1  # and retry at once
                elif status == 504:
                    late += 1
                else:
                    failed += 1
        finally:
            await conn.close()

    t0, c0 = time.monotonic(), _cpu_s()
    await asyncio.gather(*[worker(t0 + duration) for _ in range(clients)])
    elapsed = time.monotonic() - t0
    client_cpu = (_cpu_s() - c0) / elapsed
    after = _model_stats(httpx.get(f"{http_url}/metrics", timeout=30).text)
    return {"clients": clients, "goodput_crops_per_s": ok * len(meta["detections"]) / elapsed,
            "client_cpu_cores": client_cpu, "model_busy": (after[0] - before[0]) / elapsed,
            "mean_batch": (after[2] - before[2]) / max(after[1] - before[1], 1),
            "answered_per_s": ok / elapsed, "rejected_per_s": rejected / elapsed, "failed": failed,
            "deadline_exceeded_per_s": late / elapsed, "options": opts,
            "mean_iterations_run": float(np.mean(steps)) if steps else float("nan"), "stop_reasons": reasons,
            "p50_ms": float(np.percentile(lat, 50) * 1e3) if lat else float("nan"),
            "p99_ms": float(np.percentile(lat, 99) * 1e3) if lat else float("nan")}


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


async def _stream(grpc_target: str, png: bytes, meta: dict, frames: int, pid: int) -> dict:
    """One gRPC StreamEstimate of ``frames`` frames (in order): frames/s, per-frame latency, server RSS."""
    import grpc

    from crt6d.proto.crt6d.v1 import pose_pb2, pose_service_pb2_grpc

    base = _grpc_request(png, meta)
    sent: dict[int, float] = {}
    lat: list[float] = []
    errors = 0

    async def gen():
        for i in range(frames):
            msg = pose_pb2.EstimateRequest()
            msg.CopyFrom(base)
            msg.frame_id = i
            sent[i] = time.perf_counter()
            yield msg

    rss_start = _rss_mb(pid)
    rss: list[tuple[int, float]] = []  # (frames answered, server RSS MB) at every tenth of the stream
    step = max(1, frames // 10)
    async with grpc.aio.insecure_channel(grpc_target) as ch:
        stub = pose_service_pb2_grpc.PoseEstimatorStub(ch)
        t0 = time.monotonic()
        async for r in stub.StreamEstimate(gen(), timeout=3600):
            lat.append(time.perf_counter() - sent.pop(r.frame_id))
            errors += r.WhichOneof("result") == "error"
            if len(lat) % step == 0:
                rss.append((len(lat), _rss_mb(pid)))
        elapsed = time.monotonic() - t0
    return {"frames": frames, "frames_per_s": frames / elapsed, "errors": errors,
            "p50_ms": float(np.percentile(lat, 50) * 1e3) if lat else float("nan"),
            "p99_ms": float(np.percentile(lat, 99) * 1e3) if lat else float("nan"),
            "rss_start_mb": rss_start, "rss_end_mb": _rss_mb(pid), "rss_samples_mb": rss}


def _model_stats(text: str) -> tuple[float, float, float]:
    """(seconds in backbone + refiners, batches, crops) from the server's /metrics."""
    busy = batches = crops = 0.0
    for line in text.splitlines():
        if line.startswith("crt6d_stage_duration_seconds_sum") and ('"backbone"' in line or '"refiners"' in line):
            busy += float(line.rsplit(" ", 1)[1])
        elif line.startswith("crt6d_batch_size_count"):
            batches = float(line.rsplit(" ", 1)[1])
        elif line.startswith("crt6d_batch_size_sum"):
            crops = float(line.rsplit(" ", 1)[1])
    return busy, batches, crops


def _offline_here(checkpoint: Path, batch: int, workers: int, threads: int, seconds: float, device: str) -> float:
    """Model crops/s at ``batch`` through Engine.prepare + run_batch (what the batcher's threads call), with
    ``workers`` threads each running whole batches on ``threads`` torch threads. Call in a fresh process."""
    import torch

    from crt6d.model.bench import concurrent_time
    from crt6d.service.engine import load_engine
    from crt6d.service.schemas import CropJob

    torch.set_num_threads(threads)
    eng = load_engine(checkpoint, device=device)
    s = eng.input_size
    rng = np.random.default_rng(0)
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    jobs = [CropJob(crop=rng.integers(0, 255, (s, s, 3), dtype=np.uint8), obj_idx=i % len(eng.objects.obj_ids),
                    box=np.array([320.0, 240.0, 120.0]), K=K, n_iter=eng.n_refiners) for i in range(batch)]
    step = lambda: eng.run_batch(eng.prepare(jobs))  # noqa: E731
    concurrent_time(step, workers, 2)  # warm-up on every thread
    per_batch = concurrent_time(step, workers, 2)  # sizes the timed run
    iters = max(2, round(seconds / max(per_batch * workers, 1e-6)))
    return batch / concurrent_time(step, workers, iters)


def _offline(checkpoint: Path, batch: int, workers: int, threads: int, seconds: float, device: str = "cpu") -> float:
    """:func:`_offline_here` in a fresh process (so its torch threads start clean)."""
    out = subprocess.run([sys.executable, __file__, "--offline-only", str(checkpoint), str(batch), str(workers),
                          str(threads), str(seconds), device], check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def _layouts(workers: int | None, threads: int | None, device: str) -> tuple[tuple[int, int], list[tuple[int, int]]]:
    """The served (workers, threads) layout as ``crt6d serve`` resolves it, and the layouts of the ceiling."""
    from crt6d.service.model_thread import cpu_cores, resolve_workers

    cores = cpu_cores()
    dev = "cuda" if device.startswith("cuda") else "cpu"
    w, t = resolve_workers(dev, workers, threads)
    served = (w, t or (1 if dev == "cuda" else cores))
    ceiling = [served] + [lay for lay in ((cores, 1), (1, cores)) if lay != served and dev == "cpu"]
    return served, ceiling


def _start_server(checkpoint: Path, max_batch: int, delay_ms: float, layout_flags: list[str], device: str = "cpu",
                  max_queue: int = 4096) -> tuple[subprocess.Popen, str, str]:
    import httpx

    hp, gp = _free_port(), _free_port()
    cmd = [sys.executable, "-m", "crt6d.client.cli", "serve", "--checkpoint", str(checkpoint), "--host", "127.0.0.1",
           "--http-port", str(hp), "--grpc-port", str(gp), "--device", device, *layout_flags,
           "--max-batch-size", str(max_batch), "--max-delay-ms", str(delay_ms), "--max-queue", str(max_queue),
           "--log-level", "warning"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{hp}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited: {proc.stderr.read()}")
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                return proc, url, f"127.0.0.1:{gp}"
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("server did not become ready")


def _stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()


def _between_offline(run, checkpoint: Path, batch: int, layout: tuple[int, int], seconds: float,
                     device: str) -> tuple[float, dict, float]:
    """``run()`` between two offline runs of the served ``layout``: (crops/s before, its result, after)."""
    before = _offline(checkpoint, batch, *layout, seconds, device)
    result = run()
    return before, result, _offline(checkpoint, batch, *layout, seconds, device)


_SUMMED = ("errors", "rejected", "failed")


def _median_row(runs: list[dict]) -> dict:
    """One row from repeated runs of a cell: the median of every number (the sum of the counts)."""
    out = dict(runs[0])
    for k, v in runs[0].items():
        if isinstance(v, (int, float)) and not isinstance(v, bool) and k not in ("clients", "max_batch", "repeat"):
            vals = [r[k] for r in runs]
            out[k] = sum(vals) if k in _SUMMED else float(np.median(vals))
    return out


def _cells_table(rows: list[dict]) -> list[dict]:
    """Repeated runs of each (transport, batching, clients) cell -> one median row each, in first-run order,
    with ``served_over_around``: the median over runs of crops/s over the offline figure around that run."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["transport"], r["batching"], r["clients"]), []).append(r)
    table = []
    for runs in groups.values():
        row = _median_row(runs)
        row["served_over_around"] = float(np.median([r["crops_per_s"] / r["offline_around_cell"] for r in runs]))
        row["runs"] = len(runs)
        table.append(row)
    return table


def _overload_vs_16(o: dict, table: list[dict]) -> str:
    """The overload goodput against the 16-client REST cell (batching on), each over its own offline figure."""
    ref = [r for r in table if r["transport"] == "rest" and r["batching"] == "on" and r["clients"] == 16]
    if not ref or "runs" not in o:
        return ""
    mine = float(np.median([r["goodput_crops_per_s"] / r["offline_around"] for r in o["runs"]]))
    return (f"; goodput / offline around {100 * mine:.0f}% against {100 * ref[0]['served_over_around']:.0f}% for "
            f"16 REST clients: {mine / ref[0]['served_over_around']:.2f}x (raw {o['goodput_crops_per_s'] / ref[0]['crops_per_s']:.2f}x)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, help="default: a random-weight cpu-preset checkpoint")
    p.add_argument("--preset", default="cpu", help="preset of the random checkpoint")
    p.add_argument("--duration", type=float, default=5.0, help="seconds measured per cell")
    p.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 16, 64])
    p.add_argument("--transports", nargs="+", default=["rest", "grpc"], choices=["rest", "grpc"])
    p.add_argument("--detections", type=int, default=5, help="crops per request")
    p.add_argument("--max-batch-size", type=int, default=16)
    p.add_argument("--max-delay-ms", type=float, default=5.0)
    p.add_argument("--model-workers", type=int, help="server model workers (default: crt6d serve's)")
    p.add_argument("--threads", type=int, help="torch threads per model worker (default: crt6d serve's)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (server and offline)")
    p.add_argument("--modes", nargs="+", default=["on", "off"], choices=["on", "off"],
                   help="dynamic batching on (max batch --max-batch-size) and/or off (max batch 1)")
    p.add_argument("--overload-clients", type=int, default=64,
                   help="the overload row: clients retrying at once on 429 (0 = skip)")
    p.add_argument("--overload-queue", type=int, default=64, help="server --max-queue in the overload row")
    p.add_argument("--overload-deadline-ms", type=float, default=None,
                   help="the overload row again with this per-request deadline, until=all and until=deadline "
                        "(default: the plain overload row's median latency; 0 = skip)")
    p.add_argument("--stream-frames", type=int, default=500, help="frames of the stream row (0 = skip)")
    p.add_argument("--repeat", type=int, default=1,
                   help="measure every served cell (and the overload row) this many times, interleaved, each between "
                        "two offline runs of the served layout; the table shows medians")
    p.add_argument("--json", type=Path, help="also write the rows as JSON")
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--offline-only"]:
        ck, b, w, t, sec, dev = argv[1:7]
        print(_offline_here(Path(ck), int(b), int(w), int(t), float(sec), dev))
        return 0
    args = p.parse_args(argv)
    layout, ceiling_layouts = _layouts(args.model_workers, args.threads, args.device)
    layout_flags = ([] if args.model_workers is None else ["--model-workers", str(args.model_workers)]) + (
        [] if args.threads is None else ["--torch-threads", str(args.threads)])

    ckpt = args.checkpoint
    if ckpt is None:
        from crt6d.model.checkpoint import make_random_checkpoint

        ckpt = make_random_checkpoint(Path(tempfile.mkdtemp()) / f"random-{args.preset}.safetensors", preset=args.preset)
    png, meta = _payload(args.detections)
    modes = [m for m in [("on", args.max_batch_size, args.max_delay_ms), ("off", 1, 0.0)] if m[0] in args.modes]
    rows = []
    offline = {}
    offline_runs: dict[int, list[float]] = {}
    for mode, batch, delay in modes:
        # the ceiling: both thread layouts right before and right after the served cells of this batch size
        # (the machine's speed drifts); each cell also gets the served layout's figure just before it
        seconds = max(min(2.0, 4 * args.duration), args.duration)
        ceil = lambda: [_offline(ckpt, batch, w, t, seconds, args.device) for w, t in ceiling_layouts]  # noqa: E731
        offline_runs[batch] = ceil()
        first_row = len(rows)
        proc, url, target = _start_server(ckpt, batch, delay, layout_flags, args.device)
        try:
            meta = _fit_objects(meta, url)
            for rep in range(args.repeat):
                for transport in args.transports:
                    for c in args.concurrency:
                        before, r, after = _between_offline(
                            lambda: asyncio.run(_cell(transport, url, target, png, meta, c, args.duration)),
                            ckpt, batch, layout, min(seconds, 3.0), args.device)
                        offline_runs[batch] += [before, after]
                        rows.append({"transport": transport, "batching": mode, "max_batch": batch, "clients": c,
                                     "repeat": rep, **r, "offline_around_cell": (before + after) / 2})
                        print(f"  {transport} batching={mode} clients={c} run {rep + 1}/{args.repeat}: "
                              f"{r['crops_per_s']:.1f} crops/s (offline {before:.1f} before, {after:.1f} after)",
                              file=sys.stderr)
        finally:
            _stop(proc)
        offline_runs[batch] += ceil()
        offline[batch] = max(offline_runs[batch])
        for r in rows[first_row:]:
            r["offline_crops_per_s"] = offline[batch]
    extra = {}
    if args.overload_clients or args.stream_frames:
        proc, url, target = _start_server(ckpt, args.max_batch_size, args.max_delay_ms, layout_flags, args.device,
                                          max_queue=max(args.overload_queue, args.max_batch_size))
        try:
            meta = _fit_objects(meta, url)
            if args.overload_clients:
                runs = []
                for rep in range(args.repeat):
                    before, o, after = _between_offline(
                        lambda: asyncio.run(_overload(url, png, meta, args.overload_clients, args.duration)),
                        ckpt, args.max_batch_size, layout, 3.0, args.device)
                    runs.append({**o, "offline_around": (before + after) / 2})
                    print(f"  overload {args.overload_clients} clients run {rep + 1}/{args.repeat}: "
                          f"{o['goodput_crops_per_s']:.1f} crops/s goodput (offline {before:.1f} before, "
                          f"{after:.1f} after)", file=sys.stderr)
                extra["overload"] = _median_row(runs)
                extra["overload"]["runs"] = runs
                dl = args.overload_deadline_ms
                if dl is None:
                    dl = float(round(extra["overload"]["p50_ms"]))
                if dl and math.isfinite(dl):
                    for until in ("all", "deadline"):
                        o = asyncio.run(_overload(url, png, meta, args.overload_clients, args.duration,
                                                  {"deadline_ms": dl, "until": until}))
                        extra[f"overload_deadline_{until}"] = o
                        print(f"  overload {args.overload_clients} clients, deadline {dl:g} ms, until={until}: "
                              f"{o['answered_per_s']:.1f} answered/s, {o['deadline_exceeded_per_s']:.1f} 504/s",
                              file=sys.stderr)
            if args.stream_frames:
                extra["stream"] = asyncio.run(_stream(target, png, meta, args.stream_frames, proc.pid))
        finally:
            _stop(proc)

    print(f"\nmachine: {platform.machine()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, "
          f"server: {layout[0]} model worker(s) x {layout[1]} torch thread(s); offline ceiling layouts (workers x "
          f"threads): {', '.join(f'{w} x {t}' for w, t in ceiling_layouts)}; "
          f"{args.detections} crops/request; {args.duration:g} s per cell; checkpoint {Path(ckpt).name}; offline "
          "crops/s (the ceiling layouts before, the served layout before and after each cell, the ceiling layouts after): "
          + ", ".join(f"batch {b}: {' / '.join(f'{v:.1f}' for v in runs)}" for b, runs in offline_runs.items())
          + " (the ceiling column is the highest)\n")
    table = _cells_table(rows)
    if args.repeat > 1:
        print(f"Each cell ran {args.repeat} times, interleaved; the figures are medians over the runs (errors and "
              "rejected: totals), \"served / around\" the median of each run's crops/s over the mean of the served "
              "layout's offline figure right before and right after it.\n")
    print("| transport | batching | clients | req/s | crops/s | p50 ms | p99 ms | errors | rejected | mean batch | "
          "model busy | generator CPU | offline crops/s (batch) | served / offline | offline around | served / around |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in table:
        print(f"| {r['transport']} | {r['batching']} (max {r['max_batch']}) | {r['clients']} | {r['requests_per_s']:.1f} | "
              f"{r['crops_per_s']:.1f} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['errors']} | {r['rejected']} | "
              f"{r['mean_batch']:.1f} | {100 * r['model_busy']:.0f}% | {r['client_cpu_cores']:.2f} cores | "
              f"{r['offline_crops_per_s']:.1f} ({r['max_batch']}) | {100 * r['crops_per_s'] / r['offline_crops_per_s']:.0f}% | "
              f"{r['offline_around_cell']:.1f} | {100 * r['served_over_around']:.0f}% |")
    if "overload" in extra:
        o = extra["overload"]
        print(f"\noverload (REST, {o['clients']} clients retrying at once on 429, --max-queue {args.overload_queue}): "
              f"goodput {o['goodput_crops_per_s']:.1f} crops/s, {o['answered_per_s']:.1f} answered/s, "
              f"{o['rejected_per_s']:.1f} rejected/s, p50 {o['p50_ms']:.1f} ms, p99 {o['p99_ms']:.1f} ms, "
              f"{o['failed']} failed; mean batch {o['mean_batch']:.1f}, model busy {100 * o['model_busy']:.0f}%, "
              f"generator CPU {o['client_cpu_cores']:.2f} cores" + _overload_vs_16(o, table))
    for until in ("all", "deadline"):
        o = extra.get(f"overload_deadline_{until}")
        if o is None:
            continue
        print(f"\noverload with deadline_ms {o['options']['deadline_ms']:g}, until={until} (REST, {o['clients']} clients): "
              f"{o['answered_per_s']:.1f} answered/s (200), {o['deadline_exceeded_per_s']:.1f}/s past the deadline "
              f"(504), {o['rejected_per_s']:.1f} rejected/s (429), {o['failed']} other failures; goodput "
              f"{o['goodput_crops_per_s']:.1f} crops/s, p50 {o['p50_ms']:.1f} ms, p99 {o['p99_ms']:.1f} ms; answered "
              f"poses: mean iterations_run {o['mean_iterations_run']:.2f}, stop reasons "
              + ", ".join(f"{k} {v}" for k, v in sorted(o["stop_reasons"].items())))
    if "stream" in extra:
        st = extra["stream"]
        print(f"\nstream (gRPC, {st['frames']} frames in order): {st['frames_per_s']:.1f} frames/s, "
              f"p50 {st['p50_ms']:.1f} ms, p99 {st['p99_ms']:.1f} ms, {st['errors']} errors, server RSS "
              f"{st['rss_start_mb']:.0f} MB at the start, {st['rss_end_mb']:.0f} MB at the end; after every tenth: "
              + ", ".join(f"{mb:.0f}" for _, mb in st["rss_samples_mb"]) + " MB")
    if args.json:
        args.json.write_text(json.dumps({"rows": table, "runs": rows, "offline_crops_per_s": offline, **extra}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
