"""Bearer tokens and TLS material shared by both transports.

Tokens: ``--auth-token-file`` holds one token per line (blank lines and ``#`` comments ignored).
REST reads ``Authorization: Bearer <token>``, gRPC the ``authorization`` metadata with the same value.
A presented token is compared with every configured one in constant time (SHA-256 digests, so neither
the length nor the position of a match shows in the timing).

Paths open without a token (probes): REST ``/healthz``, ``/readyz`` and, unless ``--metrics-auth``,
``/metrics``; gRPC ``grpc.health.v1.Health``. Everything else (estimates, objects, the OpenAPI
document, gRPC reflection) needs a token once a token file is configured.
"""

from __future__ import annotations

import hashlib
import hmac
from pathlib import Path

from crt6d.service.config import ServiceConfig

OPEN_REST_PATHS = frozenset({"/healthz", "/readyz"})
OPEN_GRPC_PREFIXES = ("/grpc.health.v1.Health/",)


def load_tokens(path: Path) -> tuple[str, ...]:
    tokens = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            tokens.append(line)
    if not tokens:
        raise ValueError(f"auth token file {path} holds no token")
    return tuple(tokens)


class TokenAuth:
    """``check(header_value)`` -> True when it is ``Bearer <a configured token>``."""

    def __init__(self, tokens: tuple[str, ...]) -> None:
        self._digests = tuple(hashlib.sha256(t.encode()).digest() for t in tokens)

    @classmethod
    def from_config(cls, config: ServiceConfig) -> "TokenAuth | None":
        return None if config.auth_token_file is None else cls(load_tokens(config.auth_token_file))

    def check(self, authorization: str | bytes | None) -> bool:
        if authorization is None:
            return False
        if isinstance(authorization, bytes):
            authorization = authorization.decode("latin-1")
        scheme, _, token = authorization.strip().partition(" ")
        if scheme.lower() != "bearer":
            return False
        digest = hashlib.sha256(token.strip().encode("utf-8", "replace")).digest()
        ok = False
        for d in self._digests:  # no early exit
            ok |= hmac.compare_digest(digest, d)
        return ok


def rest_path_is_open(path: str, config: ServiceConfig) -> bool:
    return path in OPEN_REST_PATHS or (path == "/metrics" and not config.metrics_auth)


def grpc_method_is_open(method: str) -> bool:
    return method.startswith(OPEN_GRPC_PREFIXES)


def read_pem(path: Path | None) -> bytes | None:
    return None if path is None else Path(path).read_bytes()
