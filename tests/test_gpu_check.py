"""scripts/gpu_check.sh --dry-run: the GPU check's steps (bench-model, the served benchmark with its overload
and stream rows, the merged report) on the CPU with tiny settings. No timing is asserted."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("httpx")
pytest.importorskip("grpc")

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_gpu_check_dry_run(tmp_path):
    env = dict(os.environ, PYTHON=sys.executable, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    proc = subprocess.run(["bash", str(REPO / "scripts" / "gpu_check.sh"), "--dry-run", "--out", str(tmp_path)],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["dry_run"] is True and report["device"] == "cpu"
    assert "cpu" in report["bench_model"]
    serve = report["bench_serve"]
    assert {r["transport"] for r in serve["rows"]} == {"rest", "grpc"}
    assert all(r["errors"] == 0 for r in serve["rows"])
    assert serve["overload"]["failed"] == 0 and serve["overload"]["answered_per_s"] > 0
    assert serve["stream"]["frames"] == 4 and serve["stream"]["errors"] == 0
    md = (tmp_path / "report.md").read_text()
    assert "## bench-model" in md and "overload" in md and "stream" in md
