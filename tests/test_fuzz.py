"""Fixed-seed subset of ``scripts/fuzz_service.py`` (``schemathesis run --checks all`` over REST, hypothesis
over gRPC), through its ``--server`` path against a server it starts: no schemathesis failure, no 5xx /
INTERNAL / UNKNOWN, the server healthy afterwards, its RSS bounded and its exit on SIGTERM clean."""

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
    with fuzz.ServerProcess(extra=fuzz.SERVER_LIMITS) as srv:
        before = fuzz.rss_mb(srv.pid)
        # 40 cases per REST operation (coverage phase included) and 150 gRPC calls: about a minute
        ok, results = fuzz.run_fuzz(fuzz.RemoteServer(srv.url, srv.target), 40, 150, seed=7)
        after = fuzz.rss_mb(srv.pid)
        assert srv.stop() == 0
    rest, grpc_ = results["rest"], results["grpc"]
    assert rest["returncode"] == 0, rest["output"][-4000:]
    assert rest["cases"] >= 80 and grpc_["cases"] >= 100
    assert rest["status"][200] > 10  # schema-valid estimates reach the model
    assert fuzz.server_error_count(rest, grpc_) == (0, 0), rest["errors"][:5] + grpc_["errors"][:5]
    assert not rest["errors"] and not grpc_["errors"] and ok
    assert after - before < 100.0


def test_grpc_target_needs_server(capsys):
    with pytest.raises(SystemExit) as info:
        _fuzz().main(["--grpc", "127.0.0.1:1"])
    assert info.value.code == 2 and "--grpc needs --server" in capsys.readouterr().err
