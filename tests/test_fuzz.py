"""Fixed-seed subset of ``scripts/fuzz_service.py`` (schemathesis over REST, hypothesis over gRPC):
no 5xx / INTERNAL / UNKNOWN, the server healthy afterwards and its RSS bounded."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("schemathesis")
pytest.importorskip("hypothesis")

REPO = Path(__file__).resolve().parents[1]


def _fuzz():
    spec = importlib.util.spec_from_file_location("fuzz_service", REPO / "scripts" / "fuzz_service.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fuzz_both_transports_fixed_seed():
    fuzz = _fuzz()
    with fuzz.ServerProcess(extra=["--max-image-bytes", "2000000", "--max-image-pixels", "4000000"]) as srv:
        before = fuzz.rss_mb(srv.pid)
        rest = fuzz.fuzz_rest(srv.url, 200, seed=1)
        grpc_ = fuzz.fuzz_grpc(srv.target, 200, seed=1)
        after = fuzz.rss_mb(srv.pid)
        assert srv.healthy()
        fuzz.print_table([("REST", rest, 0, (before, after, after)), ("gRPC", grpc_, 0, (before, after, after))])
        assert srv.stop() == 0
    assert rest["cases"] >= 150 and grpc_["cases"] >= 150
    assert fuzz.server_error_count(rest, grpc_) == (0, 0), rest["errors"][:5] + grpc_["errors"][:5]
    assert not rest["errors"] and not grpc_["errors"]
    assert after - before < 100.0
