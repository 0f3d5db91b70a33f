"""``crt6d serve``: REST (uvicorn/FastAPI) and gRPC (grpc.aio) in ONE asyncio loop over ONE PoseService.

Start-up: bind both ports (``/healthz`` answers, ``/readyz`` is 503 and gRPC health NOT_SERVING), load the
checkpoint, warm the model up through the batcher, then turn ready.

SIGTERM / SIGINT: readiness goes first (``/readyz`` 503, health NOT_SERVING, new requests 503 /
UNAVAILABLE), in-flight requests finish, then both servers stop; the whole shutdown takes at most
``--grace-s`` seconds (work still running then is cancelled).

Security: ``--tls-cert/--tls-key`` put TLS on both ports (``--tls-client-ca``: mutual TLS, clients need
a certificate from that CA); ``--auth-token-file`` requires ``Authorization: Bearer <token>`` (gRPC:
``authorization`` metadata) on every call but the probes (see :mod:`crt6d.service.security`).
OpenCV's own pixel limit (``OPENCV_IO_MAX_IMAGE_PIXELS``) is set to ``--max-image-pixels`` before cv2
loads, unless the environment already sets it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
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
    p.add_argument("--max-decode-queue", type=int, default=d.max_decode_queue,
                   help="requests waiting for or in decoding before 429")
    p.add_argument("--grpc-max-concurrent-rpcs", type=int, default=d.grpc_max_concurrent_rpcs,
                   help="gRPC calls served at once (streams included); more get RESOURCE_EXHAUSTED")
    p.add_argument("--http-max-concurrent-requests", type=int, default=d.http_max_concurrent_requests,
                   help="REST estimate requests at once; more get 429")
    p.add_argument("--stream-max-inflight", type=int, default=d.stream_max_inflight,
                   help="frames of one gRPC stream processed at once")
    s = p.add_argument_group("security")
    s.add_argument("--tls-cert", type=Path, default=None, metavar="PEM", help="server certificate (chain): TLS on both ports")
    s.add_argument("--tls-key", type=Path, default=None, metavar="PEM", help="private key of --tls-cert")
    s.add_argument("--tls-client-ca", type=Path, default=None, metavar="PEM",
                   help="CA bundle: require client certificates signed by it (mutual TLS)")
    s.add_argument("--auth-token-file", type=Path, default=None, metavar="FILE",
                   help="bearer tokens, one per line; every call but /healthz, /readyz, /metrics and gRPC health needs one")
    s.add_argument("--metrics-auth", action="store_true", help="/metrics needs a token too")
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
        grace_s=args.grace_s, warmup=not args.no_warmup, max_decode_queue=args.max_decode_queue,
        grpc_max_concurrent_rpcs=args.grpc_max_concurrent_rpcs,
        http_max_concurrent_requests=args.http_max_concurrent_requests, stream_max_inflight=args.stream_max_inflight,
        tls_cert=args.tls_cert, tls_key=args.tls_key, tls_client_ca=args.tls_client_ca,
        auth_token_file=args.auth_token_file, metrics_auth=args.metrics_auth,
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
        from crt6d.service.security import TokenAuth

        cfg = self.config
        auth = TokenAuth.from_config(cfg)
        if cfg.torch_threads:
            import torch

            torch.set_num_threads(cfg.torch_threads)
        if self.engine is None:
            self.engine = await asyncio.to_thread(
                load_engine, cfg.checkpoint, device=cfg.device, precision=cfg.precision,
                channels_last=cfg.channels_last,
            )
        self.service = PoseService(self.engine, cfg)
        self._grpc = build_grpc_server(self.service, host=cfg.host, port=cfg.grpc_port, auth=auth)
        await self._grpc.start()
        self.grpc_port = self._grpc.port

        class _Server(uvicorn.Server):
            @contextlib.contextmanager
            def capture_signals(self):  # signals are ours (drain first), not uvicorn's
                yield

        tls: dict = {}
        if cfg.tls_cert is not None:
            import ssl

            tls = {"ssl_certfile": str(cfg.tls_cert), "ssl_keyfile": str(cfg.tls_key)}
            if cfg.tls_client_ca is not None:
                tls |= {"ssl_ca_certs": str(cfg.tls_client_ca), "ssl_cert_reqs": ssl.CERT_REQUIRED}
        self._uvicorn = _Server(
            uvicorn.Config(
                create_app(self.service, auth=auth), host=cfg.host, port=cfg.http_port, lifespan="off",
                log_level="warning", access_log=False, timeout_graceful_shutdown=max(cfg.grace_s, 0.1), **tls,
            )
        )
        self._http_task = asyncio.ensure_future(self._uvicorn.serve())
        while not self._uvicorn.started:
            if self._http_task.done():
                self._http_task.result()
                raise OSError(f"HTTP server did not start on {cfg.host}:{cfg.http_port}")
            await asyncio.sleep(0.01)
        self.http_port = self._uvicorn.servers[0].sockets[0].getsockname()[1]
        log.info(
            "REST on %s://%s:%d, gRPC on %s:%d (%s%s); warming up", "https" if tls else "http", cfg.host,
            self.http_port, cfg.host, self.grpc_port, "mutual TLS" if cfg.tls_client_ca else ("TLS" if tls else "plaintext"),
            ", bearer tokens" if auth is not None else ", no authentication",
        )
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
    for path in (config.tls_cert, config.tls_key, config.tls_client_ca, config.auth_token_file):
        if path is not None and not Path(path).is_file():
            print(f"crt6d serve: {path} is not a readable file", file=sys.stderr)
            return 2
    if config.auth_token_file is not None:
        from crt6d.service.security import load_tokens

        try:
            load_tokens(config.auth_token_file)
        except (OSError, ValueError) as exc:
            print(f"crt6d serve: {exc}", file=sys.stderr)
            return 2
    set_opencv_pixel_limit(config.max_image_pixels)
    return asyncio.run(serve(config))


def set_opencv_pixel_limit(max_pixels: int) -> None:
    """OpenCV's own decode limit (a second wall behind the header check); it reads the variable once,
    when cv2 loads, so this must run first."""
    if "OPENCV_IO_MAX_IMAGE_PIXELS" in os.environ:
        return
    os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] = str(max_pixels)
    if "cv2" in sys.modules:
        log.warning("cv2 was loaded before the pixel limit was set; OpenCV keeps its default limit")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
