"""``crt6d serve``: REST (uvicorn/FastAPI) and gRPC (grpc.aio) in ONE asyncio loop over ONE PoseService.

Start-up: bind both ports (``/healthz`` answers, ``/readyz`` is 503 and gRPC health NOT_SERVING), load the
checkpoint, warm the model up through the batcher, then turn ready.

SIGTERM / SIGINT: readiness goes first (``/readyz`` 503, health NOT_SERVING, new requests 503 /
UNAVAILABLE), in-flight requests finish, then both servers stop; the whole shutdown takes at most
``--grace-s`` seconds (work still running then is cancelled).

Security: ``--tls-cert/--tls-key`` put TLS on both ports (``--tls-client-ca``: mutual TLS, clients need
a certificate from that CA); ``--auth-token-file`` requires ``Authorization: Bearer <token>`` (gRPC:
``authorization`` metadata) on every call but the probes (see :mod:`crt6d.service.security`).
Slow clients: REST read timeouts (headers, body rate) and a connection cap
(:mod:`crt6d.service.http_protocol`); gRPC handshake / idle / age limits and a connection cap
(:func:`crt6d.service.grpc_server.server_options`).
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
import typing
from pathlib import Path

from pydantic import ValidationError

from crt6d.service.config import ENV_PREFIX, ServiceConfig

log = logging.getLogger("crt6d.service")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def env_name(name: str) -> str:
    """The environment variable of a ServiceConfig field: ``http_port`` -> ``CRT6D_HTTP_PORT``."""
    return ENV_PREFIX + name.upper()


def build_parser() -> argparse.ArgumentParser:
    """``crt6d serve``'s flags, one per ServiceConfig field (generated: names, choices, help, defaults).

    A flag left out is absent from the namespace (not its default), so the ``CRT6D_*`` variable or the
    field's default applies; the values go to ServiceConfig as given and are validated there."""
    p = argparse.ArgumentParser(
        prog="crt6d serve", description="Run the CRT-6D pose service (REST + gRPC).",
        epilog=f"Every flag is also an environment variable {ENV_PREFIX}<FLAG NAME> (e.g. {ENV_PREFIX}HTTP_PORT=8080, "
               f"{ENV_PREFIX}WARMUP=false); a flag given on the command line wins over the variable.",
    )
    for name, field in ServiceConfig.model_fields.items():
        default = field.get_default()
        help_text = f"{field.description} (default: {default}; env {env_name(name)})"
        kind = typing.get_origin(field.annotation)
        args = typing.get_args(field.annotation)
        if field.annotation is bool:
            p.add_argument(_flag(name), action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                           help=help_text)
        elif kind is typing.Literal:
            p.add_argument(_flag(name), choices=args, default=argparse.SUPPRESS, help=help_text)
        else:
            base = next((a for a in args if a is not type(None)), field.annotation) if args else field.annotation
            metavar = {int: "N", float: "X", Path: "PATH"}.get(base, "STR")
            p.add_argument(_flag(name), metavar=metavar, default=argparse.SUPPRESS, help=help_text)
    return p


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    """The given flags over the ``CRT6D_*`` environment over the defaults (raises ValidationError)."""
    return ServiceConfig(**vars(args))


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
        self._model_thread = None

    async def start(self) -> None:
        import uvicorn

        from crt6d.model.inference import resolve_device
        from crt6d.service.core import PoseService
        from crt6d.service.engine import load_engine
        from crt6d.service.grpc_server import build_grpc_server
        from crt6d.service.http_protocol import uvicorn_limits
        from crt6d.service.model_thread import ModelThread, resolve_workers, set_torch_threads
        from crt6d.service.rest import create_app
        from crt6d.service.security import TokenAuth

        cfg = self.config
        auth = TokenAuth.from_config(cfg)
        # torch's work (threads setting, loading, warm-up, batches) stays on the model pool
        device_type = self.engine.device.type if self.engine is not None else resolve_device(cfg.device).type
        workers, threads = resolve_workers(device_type, cfg.model_workers, cfg.torch_threads, cfg.compile)
        self._model_thread = ModelThread(workers=workers)
        threads = await self._model_thread.call(set_torch_threads, threads)
        log.info("model: %d worker(s) x %d torch thread(s) on %s", workers, threads, device_type)
        if self.engine is None:
            self.engine = await self._model_thread.call(
                load_engine, cfg.checkpoint, device=cfg.device, precision=cfg.precision,
                channels_last=cfg.channels_last, compile=cfg.compile,
            )
        self.service = PoseService(self.engine, cfg, model_thread=self._model_thread)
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
                log_level="warning", access_log=False, timeout_graceful_shutdown=max(cfg.grace_s, 0.1),
                **uvicorn_limits(cfg), **tls,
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
        if self._model_thread is not None:
            self._model_thread.shutdown(wait=False)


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
    try:
        config = config_from_args(args)
    except ValidationError as exc:
        print(f"crt6d serve: invalid configuration (flags and {ENV_PREFIX}* variables):\n{exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=config.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log.info("settings: %s", config.model_dump_json(exclude={"auth_token_file"}))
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
