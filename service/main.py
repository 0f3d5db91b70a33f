"""``crt6d serve``: REST (uvicorn/FastAPI) and gRPC (grpc.aio) in ONE asyncio loop over ONE PoseService.

Start-up: bind both ports (``/healthz`` answers, ``/readyz`` is 503 and gRPC health NOT_SERVING), load the
checkpoint, warm the model up through the batcher, then turn ready.

SIGTERM / SIGINT: readiness goes first (``/readyz`` 503, health NOT_SERVING, new requests 503 /
UNAVAILABLE), in-flight requests finish, then both servers stop; the whole shutdown takes at most
``--grace-s`` seconds (work still running then is cancelled).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
import time
from pathlib import Path

from pydantic import ValidationError

from crt6d.service.config import ServiceConfig

log = logging.getLogger("crt6d.service")


def build_parser() -> argparse.ArgumentParser:
    d = ServiceConfig()
    p = argparse.ArgumentParser(prog="crt6d serve", description="Run the CRT-6D pose service (REST + gRPC).")
    p.add_argument("--checkpoint", type=Path, default=None, help="checkpoint (default: the bundled one)")
    p.add_argument("--host", default=d.host)
    p.add_argument("--http-port", type=int, default=d.http_port)
    p.add_argument("--grpc-port", type=int, default=d.grpc_port)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=d.device)
    p.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default=d.precision)
    p.add_argument("--max-batch-size", type=int, default=d.max_batch_size, help="crops per model call")
    p.add_argument("--max-delay-ms", type=float, default=d.max_delay_ms, help="max wait of the oldest crop")
    p.add_argument("--max-queue", type=int, default=d.max_queue, help="queued crops before 429")
    p.add_argument("--max-image-bytes", type=int, default=d.max_image_bytes)
    p.add_argument("--max-image-pixels", type=int, default=d.max_image_pixels)
    p.add_argument("--max-detections", type=int, default=d.max_detections)
    p.add_argument("--default-deadline-ms", type=float, default=d.default_deadline_ms)
    p.add_argument("--torch-threads", type=int, default=d.torch_threads)
    p.add_argument("--grace-s", type=float, default=d.grace_s, help="SIGTERM: seconds for in-flight work")
    p.add_argument("--no-warmup", action="store_true")
    p.add_argument("--log-level", default="info")
    return p


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    return ServiceConfig(
        checkpoint=args.checkpoint, host=args.host, http_port=args.http_port, grpc_port=args.grpc_port,
        device=args.device, precision=args.precision, max_batch_size=args.max_batch_size,
        max_delay_ms=args.max_delay_ms, max_queue=args.max_queue, max_image_bytes=args.max_image_bytes,
        max_image_pixels=args.max_image_pixels, max_detections=args.max_detections,
        default_deadline_ms=args.default_deadline_ms, torch_threads=args.torch_threads,
        grace_s=args.grace_s, warmup=not args.no_warmup,
    )


class Runner:
    """Both servers over one service in the running loop; tests drive it directly (ports 0 = free ports)."""

    def __init__(self, config: ServiceConfig, engine=None) -> None:
        self.config = config
        self.engine = engine
        self.service = None
        self.http_port = 0
        self.grpc_port = 0
        self._uvicorn = None
        self._http_task: asyncio.Task | None = None
        self._grpc = None

    async def start(self) -> None:
        import uvicorn

        from crt6d.service.core import PoseService
        from crt6d.service.engine import load_engine
        from crt6d.service.grpc_server import build_grpc_server
        from crt6d.service.rest import create_app

        cfg = self.config
        if cfg.torch_threads:
            import torch

            torch.set_num_threads(cfg.torch_threads)
        if self.engine is None:
            self.engine = await asyncio.to_thread(
                load_engine, cfg.checkpoint, device=cfg.device, precision=cfg.precision,
                channels_last=cfg.channels_last,
            )
        self.service = PoseService(self.engine, cfg)
        self._grpc = build_grpc_server(self.service, host=cfg.host, port=cfg.grpc_port)
        await self._grpc.start()
        self.grpc_port = self._grpc.port

        class _Server(uvicorn.Server):
            @contextlib.contextmanager
            def capture_signals(self):  # signals are ours (drain first), not uvicorn's
                yield

        self._uvicorn = _Server(
            uvicorn.Config(
                create_app(self.service), host=cfg.host, port=cfg.http_port, lifespan="off",
                log_level="warning", access_log=False, timeout_graceful_shutdown=max(cfg.grace_s, 0.1),
            )
        )
        self._http_task = asyncio.ensure_future(self._uvicorn.serve())
        while not self._uvicorn.started:
            if self._http_task.done():
                self._http_task.result()
                raise OSError(f"HTTP server did not start on {cfg.host}:{cfg.http_port}")
            await asyncio.sleep(0.01)
        self.http_port = self._uvicorn.servers[0].sockets[0].getsockname()[1]
        log.info("REST on http://%s:%d, gRPC on %s:%d; warming up", cfg.host, self.http_port, cfg.host, self.grpc_port)
        await self.service.start()
        info = self.service.model_info
        log.info(
            "ready: preset=%s s=%d refiners=%d device=%s precision=%s checkpoint=%s%s",
            info.preset, info.input_size, info.n_refiners, info.device, info.precision, info.checkpoint,
            " (RANDOM WEIGHTS)" if info.random_weights else "",
        )

    async def shutdown(self) -> None:
        """Not ready first, in-flight requests finish, both servers stop; within ``grace_s``."""
        deadline = time.monotonic() + self.config.grace_s
        if self.service is not None:
            clean = await self.service.drain(max(0.0, self.config.grace_s * 0.9))
            log.info("drained (%s)", "all in-flight requests done" if clean else "grace period over")
        remaining = lambda: max(0.0, deadline - time.monotonic())  # noqa: E731
        if self._grpc is not None:
            await self._grpc.stop(remaining())
        if self._uvicorn is not None and self._http_task is not None:
            self._uvicorn.should_exit = True
            try:
                await asyncio.wait_for(self._http_task, timeout=remaining() + 0.5)
            except (asyncio.TimeoutError, asyncio.CancelledError):
                self._uvicorn.force_exit = True
        if self.service is not None:
            await self.service.close()


async def serve(config: ServiceConfig) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    runner = Runner(config)
    start = asyncio.ensure_future(runner.start())
    stopper = asyncio.ensure_future(stop.wait())
    await asyncio.wait({start, stopper}, return_when=asyncio.FIRST_COMPLETED)
    if start.done() and start.exception() is not None:
        stopper.cancel()
        await runner.shutdown()
        raise start.exception()
    await stopper
    log.info("signal received: draining (grace %.1f s)", config.grace_s)
    if not start.done():
        start.cancel()
    await runner.shutdown()
    log.info("stopped")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        config = config_from_args(args)
    except ValidationError as exc:
        print(f"crt6d serve: invalid configuration:\n{exc}", file=sys.stderr)
        return 2
    return asyncio.run(serve(config))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
