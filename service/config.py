"""Typed, validated, immutable settings of the pose service: the one place they are defined.

Every field is settable three ways, first found wins: a ``crt6d serve`` flag (``--http-port``; generated
from the fields by :func:`crt6d.service.main.build_parser`, help text = the field's description), an
environment variable ``CRT6D_<FIELD>`` (``CRT6D_HTTP_PORT=8080``; booleans ``true``/``false``, an
optional number ``none``), the default below. Sizes are in crops, bytes and pixels; times in seconds
unless the name says ``_ms``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ENV_PREFIX = "CRT6D_"


class ServiceConfig(BaseSettings):
    """Everything ``crt6d serve`` can be told (flags, ``CRT6D_*`` variables, or keyword arguments)."""

    model_config = SettingsConfigDict(frozen=True, extra="forbid", env_prefix=ENV_PREFIX,
                                      env_parse_none_str="none", case_sensitive=False)

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        return (init_settings, env_settings)  # keyword arguments (the flags), then CRT6D_* variables

    # model / engine
    checkpoint: Path | None = Field(None, description="checkpoint file; None = the bundled default")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="torch device; auto = CUDA when available")
    precision: Literal["auto", "fp32", "bf16", "fp16"] = Field(
        "auto", description="auto: bf16 on CPUs with AMX, bf16 (or fp16) on CUDA, else fp32"
    )
    channels_last: bool = Field(True, description="channels_last memory format for the model and its inputs")
    compile: Literal["off", "default", "reduce-overhead", "max-autotune"] = Field(
        "off",
        description="torch.compile the backbone with this mode (reduce-overhead = CUDA graphs on a GPU); batches "
        "are padded to a power of two and every padded size up to max_batch_size is compiled during warm-up",
    )
    torch_threads: int | None = Field(
        None, ge=1, description="torch intra-op threads of each model worker (None: torch's default for one "
        "worker, cores / model_workers for several)",
    )
    model_workers: int | None = Field(
        None, ge=1, description="threads running model batches at once (None = 1); on a CPU, several workers "
        "with fewer torch threads each can raise throughput under load at some latency cost (keep model_workers "
        "x torch_threads <= cores)",
    )
    warmup: bool = Field(True, description="run warm-up batches through the batcher before turning ready")

    # transports
    host: str = Field("0.0.0.0", description="address both servers bind")
    http_port: int = Field(8080, ge=0, le=65535, description="0 = pick a free port")
    grpc_port: int = Field(50051, ge=0, le=65535, description="0 = pick a free port")
    grpc_max_message_bytes: int = Field(
        64 * 1024 * 1024, ge=1024, description="upper bound of a gRPC message (the image limits may lower it)"
    )
    stream_max_inflight: int = Field(8, ge=1, description="frames of one gRPC stream processed at once")
    stream_mode: Literal["in_order", "latest"] = Field(
        "in_order",
        description="gRPC streams: in_order answers every frame in order; latest (live cameras) answers only the "
        "newest frame when the model is behind and reports the skipped ones (dropped_frame_ids); a call's "
        "crt6d-stream-mode metadata overrides it",
    )
    stream_max_tracks: int = Field(
        32, ge=1, description="gRPC stream tracking (options.track): tracks one stream holds at most; a new detection "
        "beyond it ends the track a detection confirmed longest ago, or gets a pose without a track (and a warning)",
    )
    track_iterations: int = Field(
        1, ge=0, description="tracking: refinement iterations of a pose refined from its track's last pose when "
        "options.iterations is unset (detections run all iterations)",
    )
    track_min_confidence: float = Field(
        0.0, ge=0.0, le=1.0, description="tracking: a track whose pose confidence falls below this ends (0 = never; "
        "options.track_min_confidence overrides it; checkpoints without a verification head give no confidence, "
        "then only the box and sanity rules end a track)",
    )
    track_smoothing: float = Field(
        1.0, gt=0.0, le=1.0, description="tracking: share of the way from a tracked pose's last pose to its refined "
        "one that it takes each frame (1 = the refined pose; lower damps the refiner's frame-to-frame noise and "
        "lags the motion)",
    )
    track_on_detection: Literal["continue", "reanchor", "best"] = Field(
        "best", description="tracking: a detection that matches a live track continues it from its last pose in the "
        "detection's box (continue), is estimated afresh from the coarse head (reanchor), or both and the more "
        "confident pose stays (best; without a verification head it is continue)",
    )
    track_refresh: int = Field(
        0, ge=0, description="tracking: every N-th frame a tracked pose without a detection also gets a fresh "
        "estimate in its projected box (coarse head, all iterations) and the more confident of the two stays "
        "(0 = never; needs a verification head)",
    )
    track_motion: Literal["none", "flow"] = Field(
        "none", description="tracking: before a tracked pose is refined, start it from its last pose as it was (none), "
        "or carry it from the stream's previous tracking frame into this one by image flow and PnP (flow; "
        "docs/tracking.md#a-motion-model-image-flow)",
    )
    grpc_max_concurrent_rpcs: int = Field(
        64, ge=1, description="gRPC calls (streams included) served at once; more get RESOURCE_EXHAUSTED"
    )
    enforce_retry_after: bool = Field(
        True, description="REST: a connection that sends its next estimate request before the Retry-After of its "
        "last 429 waits until then before admission is checked again (retry storms cost no CPU)",
    )
    http_max_concurrent_requests: int = Field(
        64, ge=1, description="REST estimate requests (reading, decoding, queued) at once; more get 429"
    )

    # slow clients (docs/architecture.md#slow-clients-and-connection-limits)
    http_header_timeout_s: float = Field(
        10.0, gt=0.0, description="REST: a request's line and headers must be complete this long after the "
        "connection opened or the request's first byte; else 408 and the connection closes",
    )
    http_body_min_rate: float = Field(
        1024.0, ge=0.0, description="REST: bytes/s a request body must average once http_body_grace_s have "
        "passed since its headers; slower: 408 and the connection closes (0 = no minimum)",
    )
    http_body_grace_s: float = Field(10.0, ge=0.0, description="REST: time a body may take before http_body_min_rate applies")
    http_max_connections: int = Field(
        1024, ge=1, description="REST: open connections; a request on any connection beyond them gets 503 and the "
        "connection closes",
    )
    grpc_max_connections: int = Field(
        1024, ge=1, description="gRPC: open connections; one beyond them is closed as soon as it is accepted",
    )
    grpc_max_streams_per_connection: int = Field(
        100, ge=1, description="gRPC: concurrent calls on one connection (HTTP/2 SETTINGS_MAX_CONCURRENT_STREAMS)"
    )
    grpc_handshake_timeout_s: float = Field(
        10.0, gt=0.0, description="gRPC: a connection must finish TLS and send the HTTP/2 preface within this; else "
        "it is closed",
    )
    grpc_max_connection_idle_s: float | None = Field(
        300.0, gt=0.0, description="gRPC: a connection without calls this long is closed (GOAWAY); None = never"
    )
    grpc_max_connection_age_s: float | None = Field(
        1800.0, gt=0.0, description="gRPC: a connection older than this (jittered by 10 percent) takes no new calls "
        "(GOAWAY; clients reconnect, which rebalances them); None = no limit",
    )
    grpc_max_connection_age_grace_s: float | None = Field(
        None, ge=0.0, description="gRPC: calls still running on a connection past its max age get this long, then it "
        "closes; None = until they end (long StreamEstimate calls are not cut)",
    )
    grpc_keepalive_time_s: float = Field(
        7200.0, gt=0.0, description="gRPC: the server pings a connection silent this long (dead peers are dropped)"
    )
    grpc_keepalive_timeout_s: float = Field(
        20.0, gt=0.0, description="gRPC: a keepalive ping not answered within this closes the connection"
    )

    # security
    tls_cert: Path | None = Field(None, description="PEM server certificate (chain): TLS on both ports")
    tls_key: Path | None = Field(None, description="PEM private key of tls_cert")
    tls_client_ca: Path | None = Field(None, description="PEM CA bundle: require client certificates (mutual TLS)")
    auth_token_file: Path | None = Field(
        None, description="bearer tokens, one per line; every call but health/readiness (and metrics) needs one"
    )
    metrics_auth: bool = Field(False, description="/metrics needs a token too")

    # batcher
    max_batch_size: int = Field(16, ge=1, description="crops per model call")
    max_delay_ms: float = Field(5.0, ge=0.0, description="flush when the oldest crop waited this long")
    max_queue: int = Field(256, ge=1, description="queued crops; a request that does not fit gets 429")
    decode_workers: int = Field(2, ge=1, description="threads decoding and cropping images")
    max_decode_queue: int = Field(
        32, ge=1, description="requests waiting for or in decoding (both transports); more get 429"
    )

    # request limits
    max_image_bytes: int = Field(16 * 1024 * 1024, ge=1, description="largest encoded image (or raw RGB) accepted")
    max_image_pixels: int = Field(4096 * 4096, ge=1, description="largest width x height accepted (read from the header)")
    max_detections: int = Field(64, ge=1, description="detections per request")
    max_iterations: int | None = Field(
        None, ge=0, description="upper bound of options.iterations (None = the model's refiner count)"
    )
    rotation_tolerance: float = Field(
        1e-2, gt=0.0, description="max |R^T R - I| entry of an initial R; one within it but not orthonormal (beyond "
        "1e-6) is projected onto the nearest rotation and its pose carries a warning",
    )
    default_deadline_ms: float | None = Field(None, gt=0.0, description="deadline of requests that set none")
    max_deadline_ms: float = Field(600_000.0, gt=0.0, description="largest options.deadline_ms accepted")

    # shutdown
    grace_s: float = Field(10.0, ge=0.0, description="SIGTERM: time allowed for in-flight work")
    log_level: Literal["debug", "info", "warning", "error", "critical"] = Field(
        "info", description="log level of the crt6d.service loggers"
    )

    @model_validator(mode="after")
    def _check(self) -> "ServiceConfig":
        if self.max_queue < self.max_batch_size:
            raise ValueError(f"max_queue ({self.max_queue}) must be >= max_batch_size ({self.max_batch_size})")
        if self.http_port and self.http_port == self.grpc_port:
            raise ValueError("http_port and grpc_port must differ")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key must be given together")
        if self.tls_client_ca is not None and self.tls_cert is None:
            raise ValueError("tls_client_ca (mutual TLS) needs tls_cert and tls_key")
        if self.compile != "off" and self.model_workers not in (None, 1):
            raise ValueError(f"compile={self.compile!r} runs on one model worker; model_workers is {self.model_workers}")
        if self.metrics_auth and self.auth_token_file is None:
            raise ValueError("metrics_auth needs auth_token_file")
        return self

    @property
    def max_request_bytes(self) -> int:
        """Largest REST body accepted: a base64 image of ``max_image_bytes`` plus room for the JSON."""
        return self.max_image_bytes * 4 // 3 + 1024 * 1024

    @property
    def grpc_max_receive_bytes(self) -> int:
        """Largest gRPC message accepted: the larger image form (encoded or raw RGB) plus 1 MiB."""
        need = max(self.max_image_bytes, 3 * self.max_image_pixels) + 1024 * 1024
        return min(self.grpc_max_message_bytes, need)
