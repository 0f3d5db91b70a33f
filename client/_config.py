"""Typed, immutable client configuration: timeouts, retries, TLS.

All three are frozen dataclasses validated on construction, shared by the REST and gRPC clients::

    from crt6d.client import Client, Timeout, RetryPolicy, TLSConfig

    client = Client("https://pose.example.com",
                    timeout=Timeout(connect=2.0, request=10.0),
                    retry=RetryPolicy(max_attempts=5),
                    tls=TLSConfig(root_certs="ca.pem", client_cert="me.pem", client_key="me.key"))

Deadline semantics (both transports): a call's ``timeout`` (or ``Timeout.request``) is the budget for
the whole call, retries and back-off sleeps included. Each attempt is given what is left; the server is
told the remaining budget (gRPC: the call deadline; REST: ``options.deadline_ms`` unless the request
already sets one), so it drops work whose client has given up.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ._exceptions import ConnectError, CRT6DError, Overloaded, StatusError, Unavailable

__all__ = ["Timeout", "RetryPolicy", "TLSConfig", "NO_RETRY"]


@dataclass(frozen=True)
class Timeout:
    """Client-side time limits in seconds.

    connect: limit for establishing a connection (TCP + TLS; for gRPC, channel readiness).
    request: default budget for one whole call including retries (None = no limit).
    """

    connect: float = 5.0
    request: float | None = 30.0

    def __post_init__(self) -> None:
        if not self.connect > 0:
            raise ValueError(f"Timeout.connect must be > 0, got {self.connect!r}")
        if self.request is not None and not self.request > 0:
            raise ValueError(f"Timeout.request must be > 0 or None, got {self.request!r}")

    @classmethod
    def coerce(cls, value: "Timeout | float | None") -> "Timeout":
        if isinstance(value, Timeout):
            return value
        if value is None:
            return cls(request=None)
        return cls(request=float(value))


#: errors retried by default: UNAVAILABLE / 503 / 502, 429 and queue-full RESOURCE_EXHAUSTED,
#: and connection failures (the server is restarting or not ready yet)
DEFAULT_RETRY_ON: tuple[type[CRT6DError], ...] = (Unavailable, Overloaded, ConnectError)


@dataclass(frozen=True)
class RetryPolicy:
    """Exponential back-off with jitter.

    Attempt ``n`` (1-based) that fails with a retryable error waits
    ``min(max_backoff, initial_backoff * multiplier**(n-1))`` scaled by a uniform factor in
    ``[1 - jitter, 1 + jitter]``; a server's Retry-After (HTTP header or gRPC ``retry-after`` metadata)
    is a lower bound on the wait (capped at ``max_retry_after``). No retry is made when the wait would
    overrun the call's deadline: the last error is raised instead.

    Estimation is side-effect free, so retrying is safe for every RPC.
    """

    max_attempts: int = 4
    initial_backoff: float = 0.1
    max_backoff: float = 5.0
    multiplier: float = 2.0
    jitter: float = 0.2
    max_retry_after: float = 30.0
    retry_on: tuple[type[CRT6DError], ...] = DEFAULT_RETRY_ON
    rng: Callable[[], float] = field(default=random.random, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError(f"RetryPolicy.max_attempts must be >= 1, got {self.max_attempts}")
        if self.initial_backoff < 0 or self.max_backoff < self.initial_backoff:
            raise ValueError("RetryPolicy needs 0 <= initial_backoff <= max_backoff")
        if self.multiplier < 1:
            raise ValueError(f"RetryPolicy.multiplier must be >= 1, got {self.multiplier}")
        if not 0 <= self.jitter <= 1:
            raise ValueError(f"RetryPolicy.jitter must be in [0, 1], got {self.jitter}")
        if self.max_retry_after < 0:
            raise ValueError("RetryPolicy.max_retry_after must be >= 0")

    def should_retry(self, error: BaseException, attempt: int) -> bool:
        """Whether ``error`` raised by attempt number ``attempt`` (1-based) is retried."""
        return attempt < self.max_attempts and isinstance(error, self.retry_on)

    def backoff(self, attempt: int, error: BaseException | None = None) -> float:
        """Seconds to wait after failed attempt number ``attempt`` (1-based)."""
        base = min(self.max_backoff, self.initial_backoff * self.multiplier ** (attempt - 1))
        delay = base * (1.0 - self.jitter + 2.0 * self.jitter * self.rng())
        retry_after = getattr(error, "retry_after", None) if isinstance(error, StatusError) else None
        if retry_after is not None:
            delay = max(delay, min(float(retry_after), self.max_retry_after))
        return delay


NO_RETRY = RetryPolicy(max_attempts=1)


def _read(value: bytes | str | Path | None) -> bytes | None:
    if value is None or isinstance(value, bytes):
        return value
    return Path(value).read_bytes()


@dataclass(frozen=True)
class TLSConfig:
    """TLS options for both transports.

    root_certs: CA bundle (PEM path or bytes) to verify the server; None = system trust store.
    client_cert / client_key: PEM path or bytes for mutual TLS (both or neither).
    insecure: skip server certificate verification (REST only; gRPC always verifies, so for a
        self-signed server pass its certificate as root_certs). Never use in production.
    server_name: override the name checked against the certificate (gRPC
        ``grpc.ssl_target_name_override``; useful when connecting by IP).
    """

    root_certs: bytes | str | Path | None = None
    client_cert: bytes | str | Path | None = None
    client_key: bytes | str | Path | None = None
    insecure: bool = False
    server_name: str | None = None

    def __post_init__(self) -> None:
        if (self.client_cert is None) != (self.client_key is None):
            raise ValueError("TLSConfig: client_cert and client_key must be given together")
        if self.insecure and self.root_certs is not None:
            raise ValueError("TLSConfig: insecure=True and root_certs are mutually exclusive")

    def httpx_verify(self):  # -> ssl.SSLContext | bool
        """The ``verify=`` argument for httpx (an SSLContext carrying the client certificate)."""
        import ssl

        if self.insecure:
            ctx = ssl.create_default_context()
            ctx.check_hostname = False
            ctx.verify_mode = ssl.CERT_NONE
        elif self.root_certs is not None:
            ctx = ssl.create_default_context(cadata=_read(self.root_certs).decode())
        else:
            ctx = ssl.create_default_context()
        if self.client_cert is not None:
            import os
            import tempfile

            # ssl.load_cert_chain only reads files: spill bytes to private temp files
            paths = []
            for part in (self.client_cert, self.client_key):
                if isinstance(part, bytes):
                    fd, p = tempfile.mkstemp(suffix=".pem")
                    with os.fdopen(fd, "wb") as f:
                        f.write(part)
                    paths.append(p)
                else:
                    paths.append(str(part))
            try:
                ctx.load_cert_chain(paths[0], paths[1])
            finally:
                for part, p in zip((self.client_cert, self.client_key), paths):
                    if isinstance(part, bytes):
                        os.unlink(p)
        return ctx

    def grpc_credentials(self):  # -> grpc.ChannelCredentials
        import grpc

        if self.insecure:
            raise ValueError(
                "TLSConfig(insecure=True) is not supported for gRPC: pass the server's certificate "
                "as root_certs, or use a grpc:// (plaintext) URL"
            )
        return grpc.ssl_channel_credentials(
            root_certificates=_read(self.root_certs),
            private_key=_read(self.client_key),
            certificate_chain=_read(self.client_cert),
        )

    def grpc_options(self) -> list[tuple[str, str]]:
        return [("grpc.ssl_target_name_override", self.server_name)] if self.server_name else []
