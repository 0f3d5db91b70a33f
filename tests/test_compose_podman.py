"""scripts/compose_podman.py: deploy/docker-compose.yml's services as ``podman run`` arguments (what
scripts/docker_smoke.sh --compose runs)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("yaml")

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def cp(script):
    return script("compose_podman")


@pytest.fixture
def project(tmp_path) -> Path:
    """A copy of deploy/ with the secrets the compose file expects next to it."""
    dst = tmp_path / "deploy"
    shutil.copytree(REPO / "deploy", dst, ignore=shutil.ignore_patterns("secrets"))
    (dst / "secrets").mkdir()
    for f in ("tokens.txt", "server.pem", "server.key"):
        (dst / "secrets" / f).write_text("x\n")
    return dst


def pairs(args: list[str], flag: str) -> list[str]:
    return [args[i + 1] for i, a in enumerate(args) if a == flag]


def test_service_cpu(cp, project):
    compose = cp.load(project / "docker-compose.yml", env={})
    name, args, volumes = cp.run_args(compose, "service-cpu", project, "p", image="localhost/crt6d:test")
    assert name == "p-service-cpu-1" and volumes == []
    assert args[:5] == ["-d", "--name", name, "--network", "host"]
    # the alias Prometheus scrapes (service) resolves to the host, like every service name
    assert {"--add-host=service:127.0.0.1", "--add-host=prometheus:127.0.0.1"} <= set(args)
    env = dict(e.split("=", 1) for e in pairs(args, "-e"))
    assert env == {k: str(v) for k, v in compose["services"]["service-cpu"]["environment"].items()}
    assert env["CRT6D_TLS_CERT"] == "/run/secrets/crt6d_tls_cert"
    mounts = pairs(args, "-v")
    assert f"{project / 'secrets' / 'server.pem'}:/run/secrets/crt6d_tls_cert:ro" in mounts
    assert f"{project / 'secrets' / 'tokens.txt'}:/run/secrets/crt6d_tokens:ro" in mounts
    assert pairs(args, "--tmpfs") == ["/tmp:size=256m"]
    assert pairs(args, "--stop-timeout") == ["20"] and pairs(args, "--stop-signal") == ["SIGTERM"]
    # podman 4.3 takes the exec form without the CMD keyword
    (hc,) = pairs(args, "--health-cmd")
    test = compose["services"]["service-cpu"]["healthcheck"]["test"]
    assert test[0] == "CMD" and json.loads(hc) == test[1:] and "/readyz" in hc
    assert pairs(args, "--health-start-period") == ["120s"] and pairs(args, "--health-retries") == ["3"]
    i = args.index("localhost/crt6d:test")
    assert args[i + 1 :] == ["crt6d", "serve"]
    assert not {"-p", "--publish", "--restart", "--gpus"} & set(args)


def test_prometheus_and_cli(cp, project, tmp_path):
    out = subprocess.run([sys.executable, str(REPO / "scripts" / "compose_podman.py"), str(project / "docker-compose.yml"),
                          "service-cpu", "prometheus", "--project", "smoke", "--out", str(tmp_path / "args"),
                          "--image", "prometheus=localhost/prom:test"], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["service-cpu smoke-service-cpu-1", "prometheus smoke-prometheus-1"]
    args = (tmp_path / "args" / "prometheus.args").read_bytes().split(b"\0")
    assert args[-1] == b"" and b"\n" not in b"".join(args)
    args = [a.decode() for a in args[:-1]]
    assert f"{project / 'prometheus' / 'prometheus.yml'}:/etc/prometheus/prometheus.yml:ro" in pairs(args, "-v")
    assert "smoke_prometheus-data:/prometheus" in pairs(args, "-v")  # compose's name for a named volume
    assert (tmp_path / "args" / "volumes").read_text() == "smoke_prometheus-data\n"
    i = args.index("localhost/prom:test")
    assert args[i + 1] == "--config.file=/etc/prometheus/prometheus.yml"
    svc = (tmp_path / "args" / "service-cpu.args").read_bytes().split(b"\0")
    assert b"crt6d:cpu" in svc  # no --image: the file's own, ${CRT6D_TAG:-cpu} substituted


def test_refuses_what_it_cannot_translate(cp, project):
    compose = cp.load(project / "docker-compose.yml", env={})
    compose["services"]["prometheus"]["privileged"] = True
    with pytest.raises(ValueError, match="privileged"):
        cp.run_args(compose, "prometheus", project, "p")
    compose = cp.load(project / "docker-compose.yml", env={})
    (project / "secrets" / "server.key").unlink()
    with pytest.raises(ValueError, match="crt6d_tls_key"):
        cp.run_args(compose, "service-cpu", project, "p")
    compose["services"]["prometheus"]["volumes"].append("undeclared:/data")
    with pytest.raises(ValueError, match="undeclared"):
        cp.run_args(compose, "prometheus", project, "p")


def test_interpolation_and_durations(cp):
    env = {"SET": "v", "EMPTY": ""}
    got = cp.interpolate({"a": ["${SET}", "${UNSET:-d}", "${EMPTY:-d}", "${EMPTY-d}", "$SET/x", "$$HOME", "${UNSET}"]},
                         env)  # fmt: skip
    assert got == {"a": ["v", "d", "d", "", "v/x", "$HOME", ""]}
    assert [cp.seconds(d) for d in ("20s", "1m30s", "1h", 7, "2.5s")] == [20, 90, 3600, 7, 2]
    with pytest.raises(ValueError):
        cp.seconds("soon")


def test_docker_smoke_runs_the_compose_file():
    text = (REPO / "scripts" / "docker_smoke.sh").read_text()
    assert "scripts/compose_podman.py" in text and "service-cpu prometheus" in text
    assert 'up{job="crt6d"}' in text and "--include=$include" in text and "prometheus,ca-certificates" in text
