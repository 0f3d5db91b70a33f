"""The real Prometheus server scrapes a running ``crt6d serve`` and evaluates deploy/prometheus/rules.yml.

``crt6d serve`` (a subprocess, tiny random-weight model) and ``prometheus`` (the binary, Debian:
apt-get install prometheus) run on free 127.0.0.1 ports with a temporary configuration (scrape and rule
evaluation every second) and a temporary TSDB. The tests make a known set of requests, wait for a scrape
that sees them and read the numbers back through Prometheus' HTTP API (``/api/v1/query``,
``/api/v1/rules``, ``/api/v1/targets``). The second case scrapes over TLS with a bearer token
(``--metrics-auth``), the way deploy/prometheus/prometheus.yml scrapes the compose service.
Skipped when the prometheus binary or the server side (torch, FastAPI, ...) is missing.
"""

from __future__ import annotations

import sys
from pathlib import Path as _Path

# helpers shared with test_client_tls.py (works with any pytest import mode)
sys.path.insert(0, str(_Path(__file__).resolve().parent))

import base64
import json
import shutil
import socket
import ssl
import subprocess
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

yaml = pytest.importorskip("yaml")
pytest.importorskip("torch")
pytest.importorskip("fastapi")

PROMETHEUS = shutil.which("prometheus")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(PROMETHEUS is None, reason="prometheus not installed (Debian: apt-get install prometheus)"),
]

REPO = Path(__file__).resolve().parents[1]
PROM_DIR = REPO / "deploy" / "prometheus"
TOKEN = "prometheus-scrape-token"
K = np.array([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------------------ helpers
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(what: str, probe: Callable[[], object], timeout: float, proc: subprocess.Popen | None = None,
             log: Path | None = None):  # fmt: skip
    """``probe()`` until it returns something truthy (exceptions count as not yet), at most ``timeout`` s."""
    deadline = time.monotonic() + timeout
    seen: object = None
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"{what}: process exited with {proc.returncode}\n{log.read_text()[-3000:] if log else ''}")
        try:
            seen = probe()
            if seen:
                return seen
        except (OSError, ValueError, KeyError) as e:  # not up yet / no sample yet
            seen = e
        time.sleep(0.25)
    pytest.fail(f"{what}: not within {timeout:.0f} s (last: {seen!r})\n{log.read_text()[-3000:] if log else ''}")


def stop(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


class Serve:
    """``crt6d serve`` in a subprocess on free ports (``extra``: more flags; ``ca``: the server speaks TLS and
    this CA verifies it)."""

    def __init__(self, tmp: Path, checkpoint: Path, extra: list[str] = (), ca: Path | None = None) -> None:
        self.http_port, self.grpc_port = free_port(), free_port()
        self.log = tmp / "serve.log"
        self.ca = ca
        self.cmd = [sys.executable, "-m", "crt6d.client.cli", "serve", "--checkpoint", str(checkpoint),
                    "--host", "127.0.0.1", "--http-port", str(self.http_port), "--grpc-port", str(self.grpc_port),
                    "--device", "cpu", "--torch-threads", "1", "--max-batch-size", "8", "--max-delay-ms", "2",
                    "--grace-s", "2", *extra]  # fmt: skip
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"{'https' if self.ca else 'http'}://127.0.0.1:{self.http_port}"

    def __enter__(self) -> "Serve":
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen(self.cmd, stdout=log, stderr=subprocess.STDOUT)
        ctx = ssl.create_default_context(cafile=str(self.ca)) if self.ca else None
        wait_for("crt6d serve /readyz", lambda: urllib.request.urlopen(self.url + "/readyz", timeout=2,
                 context=ctx).status == 200, 180, self.proc, self.log)  # fmt: skip
        return self

    def __exit__(self, *exc) -> None:
        stop(self.proc)


class Prometheus:
    """The prometheus binary on a free port with ``config`` (a dict) and a temporary TSDB."""

    def __init__(self, tmp: Path, config: dict) -> None:
        self.port = free_port()
        self.config_path = tmp / "prometheus.yml"
        self.config_path.write_text(yaml.safe_dump(config))
        self.log = tmp / "prometheus.log"
        self.cmd = [PROMETHEUS, f"--config.file={self.config_path}", f"--storage.tsdb.path={tmp / 'tsdb'}",
                    f"--web.listen-address=127.0.0.1:{self.port}", "--storage.tsdb.retention.time=1h"]  # fmt: skip
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> "Prometheus":
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen(self.cmd, stdout=log, stderr=subprocess.STDOUT)
        wait_for("prometheus /-/ready", lambda: self._get("/-/ready", raw=True), 60, self.proc, self.log)
        return self

    def __exit__(self, *exc) -> None:
        stop(self.proc)

    def _get(self, path: str, raw: bool = False, **params):
        url = f"http://127.0.0.1:{self.port}{path}"
        if params:
            url += "?" + urllib.parse.urlencode(params)
        with urllib.request.urlopen(url, timeout=30) as r:
            body = r.read()
        if raw:
            return r.status == 200
        data = json.loads(body)
        assert data["status"] == "success", data
        return data["data"]

    def query(self, expr: str) -> dict[frozenset, float]:
        """Instant vector -> {frozenset(labels.items()): value}."""
        res = self._get("/api/v1/query", query=expr)
        assert res["resultType"] == "vector", res
        return {frozenset(s["metric"].items()): float(s["value"][1]) for s in res["result"]}

    def scalar(self, expr: str) -> float:
        """The value of a one-sample query (KeyError while there is none yet)."""
        values = list(self.query(expr).values())
        if len(values) != 1:
            raise KeyError(f"{expr}: {len(values)} samples")
        return values[0]

    def wait_value(self, expr: str, expected: float, timeout: float = 60.0) -> None:
        wait_for(f"{expr} == {expected}", lambda: self.scalar(expr) == expected, timeout, self.proc, self.log)

    def rules(self) -> list[dict]:
        return [dict(r, group=g["name"]) for g in self._get("/api/v1/rules")["groups"] for r in g["rules"]]

    def targets(self) -> dict[str, dict]:
        return {t["labels"]["job"]: t for t in self._get("/api/v1/targets")["activeTargets"]}


def last(metric: str, job: str = "crt6d") -> str:
    """The last scraped value of ``metric``, also just after a failed scrape (which marks series stale)."""
    return f'last_over_time({metric}{{job="{job}"}}[5m])'


def estimate_body(obj_ids, shape=(240, 320)) -> bytes:
    img = np.random.default_rng(0).integers(0, 255, (*shape, 3), dtype=np.uint8)
    png = cv2.imencode(".png", img)[1].tobytes()
    return json.dumps({
        "image": base64.b64encode(png).decode(),
        "camera": {"K": K.reshape(-1).tolist()},
        "detections": [{"obj_id": o, "bbox": [40 + 50 * i, 50, 80, 90]} for i, o in enumerate(obj_ids)],
    }).encode()  # fmt: skip


def post_estimate(url: str, obj_ids, token: str | None = None, context=None, shape=(240, 320)) -> int:
    headers = {"content-type": "application/json"}
    if token:
        headers["authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url + "/v1/estimate", data=estimate_body(obj_ids, shape), headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=120, context=context) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


# ----------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    try:
        from crt6d.model.checkpoint import make_random_checkpoint
    except ImportError as e:
        pytest.skip(f"model not importable: {e}")
    return make_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.safetensors", preset="tiny")


def deploy_config(target: str, scheme: str = "http") -> dict:
    """deploy/prometheus/prometheus.yml, made to scrape ``target`` every second and to evaluate the deploy
    rules (absolute path) every second; the crt6d job keeps its name, path and labels."""
    cfg = yaml.safe_load((PROM_DIR / "prometheus.yml").read_text())
    cfg["global"].update(scrape_interval="1s", evaluation_interval="1s", scrape_timeout="1s")
    cfg["rule_files"] = [str(PROM_DIR / f) for f in cfg["rule_files"]]
    job = next(j for j in cfg["scrape_configs"] if j["job_name"] == "crt6d")
    job["static_configs"][0]["targets"] = [target]
    job["scheme"] = scheme
    if scheme == "http":
        job.pop("tls_config", None)
    cfg["scrape_configs"] = [job]
    return cfg


# -------------------------------------------------------------------------------------------------- tests
def test_scrape_counts_and_rules(tmp_path, checkpoint):
    """Known requests -> the request counter, the batch-size histogram and the rules as Prometheus sees them."""
    groups = yaml.safe_load((PROM_DIR / "rules.yml").read_text())["groups"]
    expected_rules = {r.get("record") or r.get("alert") for g in groups for r in g["rules"]}
    with Serve(tmp_path, checkpoint) as srv, Prometheus(tmp_path, deploy_config(f"127.0.0.1:{srv.http_port}")) as prom:
        prom.wait_value('up{job="crt6d"}', 1.0)
        # one batch per request (sequential requests, all crops of a request queued at once, <= max batch)
        crops = [(1,), (1, 2), (2, 1, 2)]
        for ids in crops:
            assert post_estimate(srv.url, ids) == 200
        assert post_estimate(srv.url, (999,)) == 404  # unknown object: counted, rejected, never batched
        prom.wait_value(f'sum({last("crt6d_requests_total")})', 4.0)
        requests = prom.query(last("crt6d_requests_total"))
        by_code = {dict(k)["code"]: v for k, v in requests.items() if dict(k)["transport"] == "rest"}
        assert by_code == {"OK": 3.0, "NOT_FOUND": 1.0}, requests
        assert all(dict(k)["service"] == "crt6d" for k in requests)  # the deploy file's target labels
        assert prom.scalar(last("crt6d_batch_size_count")) == len(crops)
        assert prom.scalar(last("crt6d_batch_size_sum")) == sum(map(len, crops))
        assert prom.scalar(last("crt6d_crops_total")) == sum(map(len, crops))
        assert prom.scalar(f'sum({last("crt6d_rejected_requests_total")})') == 1.0
        # every rule of deploy/prometheus/rules.yml loaded and evaluated without error
        def evaluated():
            rules = prom.rules()
            done = all(r["health"] == "ok" and not r["lastEvaluation"].startswith("0001") for r in rules)
            return rules if done and {r["name"] for r in rules} == expected_rules else None

        rules = wait_for("rules evaluated", evaluated, 30, prom.proc, prom.log)
        assert all(not r.get("lastError") for r in rules), [r for r in rules if r.get("lastError")]
        assert {r["type"] for r in rules if r["name"].startswith("Crt6d")} == {"alerting"}
        wait_for("Crt6dDown inactive (the target is up)",
                 lambda: next(r for r in prom.rules() if r["name"] == "Crt6dDown")["state"] == "inactive", 30)  # fmt: skip
        # the recording rules produce series from the scraped metrics
        prom.wait_value("count(crt6d:requests:rate5m)", 2.0)  # (rest, OK) and (rest, NOT_FOUND)


def test_scrape_over_tls_with_token(tmp_path, checkpoint):
    """``--metrics-auth`` over TLS: the scrape with the CA and the token file is up, one without the token
    is refused (up 0, HTTP 401)."""
    from test_client_tls import _cert, _pem_key
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = _cert("crt6d test CA", ca_key, None, ca_key, ca=True)
    key = ec.generate_private_key(ec.SECP256R1())
    cert = _cert("crt6d server", ca_key, ca.subject, key, san=True)  # SAN: localhost, 127.0.0.1
    (tmp_path / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    (tmp_path / "server.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    (tmp_path / "server.key").write_bytes(_pem_key(key))
    (tmp_path / "tokens.txt").write_text(f"# scrape token\n{TOKEN}\n")
    (tmp_path / "scrape-token").write_text(TOKEN + "\n")
    extra = ["--tls-cert", str(tmp_path / "server.pem"), "--tls-key", str(tmp_path / "server.key"),
             "--auth-token-file", str(tmp_path / "tokens.txt"), "--metrics-auth"]  # fmt: skip
    with Serve(tmp_path, checkpoint, extra, ca=tmp_path / "ca.pem") as srv:
        target = f"127.0.0.1:{srv.http_port}"
        tls = {"ca_file": str(tmp_path / "ca.pem")}
        cfg = {
            "global": {"scrape_interval": "1s", "scrape_timeout": "1s"},
            "scrape_configs": [
                {"job_name": "crt6d", "scheme": "https", "tls_config": tls,
                 "authorization": {"type": "Bearer", "credentials_file": str(tmp_path / "scrape-token")},
                 "static_configs": [{"targets": [target]}]},
                {"job_name": "crt6d-no-token", "scheme": "https", "tls_config": tls,
                 "static_configs": [{"targets": [target]}]},
            ],
        }  # fmt: skip
        ctx = ssl.create_default_context(cafile=str(tmp_path / "ca.pem"))
        with Prometheus(tmp_path, cfg) as prom:
            prom.wait_value('up{job="crt6d"}', 1.0)
            assert post_estimate(srv.url, (1, 2), token=TOKEN, context=ctx) == 200
            # no token: refused, counted, not batched (a small body: the server answers before reading it)
            assert post_estimate(srv.url, (1,), context=ctx, shape=(16, 16)) == 401
            prom.wait_value(f'sum({last("crt6d_requests_total")})', 2.0)
            codes = {dict(k)["code"]: v for k, v in prom.query(last("crt6d_requests_total")).items()}
            assert codes == {"OK": 1.0, "UNAUTHENTICATED": 1.0}, codes
            assert prom.scalar(last("crt6d_batch_size_sum")) == 2.0
            prom.wait_value('up{job="crt6d-no-token"}', 0.0)
            refused = wait_for("a failed scrape", lambda: prom.targets()["crt6d-no-token"]["lastError"], 30)
            assert "401" in refused, refused
            assert prom.targets()["crt6d"]["health"] == "up"
