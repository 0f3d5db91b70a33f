"""Typed, validated, immutable configuration of the pose service (built once in ``main()`` or by tests)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class ServiceConfig(BaseModel):
    """Everything ``crt6d serve`` can be told. Sizes are in crops, bytes and pixels; times in seconds
    unless the name says ``_ms``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # model / engine
    checkpoint: Path | None = Field(None, description="checkpoint file; None = the bundled default")
    device: Literal["auto", "cpu", "cuda"] = "auto"
    precision: Literal["auto", "fp32", "bf16", "fp16"] = Field(
        "auto", description="auto: bf16 on CPUs with AMX, bf16 (or fp16) on CUDA, else fp32"
    )
    channels_last: bool = True
    torch_threads: int | None = Field(None, ge=1, description="torch intra-op threads (None = torch default)")
    warmup: bool = True

    # transports
    host: str = "0.0.0.0"
    http_port: int = Field(8080, ge=0, le=65535, description="0 = pick a free port")
    grpc_port: int = Field(50051, ge=0, le=65535, description="0 = pick a free port")
    grpc_max_message_bytes: int = Field(64 * 1024 * 1024, ge=1024)
    stream_max_inflight: int = Field(8, ge=1, description="frames of one gRPC stream processed at once")
    grpc_max_concurrent_rpcs: int = Field(
        64, ge=1, description="gRPC calls (streams included) served at once; more get RESOURCE_EXHAUSTED"
    )
    http_max_concurrent_requests: int = Field(
        64, ge=1, description="REST estimate requests (reading, decoding, queued) at once; more get 429"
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
    max_image_bytes: int = Field(16 * 1024 * 1024, ge=1)
    max_image_pixels: int = Field(4096 * 4096, ge=1)
    max_detections: int = Field(64, ge=1)
    max_iterations: int | None = Field(
        None, ge=0, description="upper bound of options.iterations (None = the model's refiner count)"
    )
    rotation_tolerance: float = Field(1e-3, gt=0.0, description="max |R^T R - I| entry of an initial R")
    default_deadline_ms: float | None = Field(None, gt=0.0, description="deadline of requests that set none")
    max_deadline_ms: float = Field(600_000.0, gt=0.0)

    # shutdown
    grace_s: float = Field(10.0, ge=0.0, description="SIGTERM: time allowed for in-flight work")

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
