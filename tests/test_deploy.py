"""Deployment files are valid and consistent with the service (no Docker engine needed).

promtool checks skip cleanly when promtool is absent (Debian: apt-get install prometheus). The Dockerfile's
install replay in a clean virtualenv is ``scripts/validate_deploy.sh --venv`` (downloads the torch CUDA
wheels, minutes); the test running it is opt-in with CRT6D_VALIDATE_VENV=1.
"""

from __future__ import annotations

import sys
from pathlib import Path as _Path

# helpers shared with test_client_live.py (works with any pytest import mode)
sys.path.insert(0, str(_Path(__file__).resolve().parent))

import json
import os
import re
import shutil
import subprocess
import urllib.request
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
K8S = DEPLOY / "k8s"
PROMTOOL = shutil.which("promtool")
needs_promtool = pytest.mark.skipif(PROMTOOL is None, reason="promtool not installed (apt-get install prometheus)")

METRIC_RE = re.compile(r"\bcrt6d_[A-Za-z0-9_]+")


# --------------------------------------------------------------------------------------------- helpers
def exported_names(exposition: str) -> set[str]:
    """Every sample name a Prometheus text exposition can produce, from its ``# TYPE`` lines (families
    with no samples yet, e.g. labelled counters before the first request, count too)."""
    names: set[str] = set()
    for line in exposition.splitlines():
        if not line.startswith("# TYPE "):
            continue
        _, _, name, kind = line.split(maxsplit=3)
        names.add(name)
        if kind == "counter":
            base = name[: -len("_total")] if name.endswith("_total") else name
            names |= {base + "_total", base + "_created"}
        elif kind in ("histogram", "gaugehistogram"):
            names |= {name + s for s in ("_bucket", "_sum", "_count", "_created")}
        elif kind == "summary":
            names |= {name + s for s in ("_sum", "_count", "_created")}
        elif kind == "info":
            names.add(name + "_info")
    return names


def service_exposition() -> str:
    metrics = pytest.importorskip("crt6d.service.metrics")
    return metrics.ServiceMetrics().render().decode()


def dashboard_queries() -> list[str]:
    dash = json.loads((DEPLOY / "grafana" / "dashboards" / "crt6d.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]
    for var in dash.get("templating", {}).get("list", []):
        q = var.get("query")
        exprs.append(q["query"] if isinstance(q, dict) else q)
    return exprs


def rule_exprs() -> list[str]:
    rules = yaml.safe_load((DEPLOY / "prometheus" / "rules.yml").read_text())
    return [r["expr"] for g in rules["groups"] for r in g["rules"]]


def load_k8s() -> dict[str, list[dict]]:
    docs: dict[str, list[dict]] = {}
    for f in sorted(K8S.glob("*.yaml")):
        for d in yaml.safe_load_all(f.read_text()):
            if d:
                docs.setdefault(d["kind"], []).append(d)
    return docs


def serve_parser():
    main = pytest.importorskip("crt6d.service.main")
    return main


def check_serve_args(argv: list[str]) -> None:
    """``argv`` (after ``crt6d serve``) is accepted by the server's own parser and config."""
    main = serve_parser()
    args = main.build_parser().parse_args(argv)
    main.config_from_args(args)  # raises on an invalid configuration


def check_serve_env(env: dict, argv: list[str] | None = None):
    """``env`` holds only ``crt6d serve`` settings (CRT6D_<FIELD>) and, with ``argv``, builds a valid config."""
    main = serve_parser()
    from crt6d.service.config import ServiceConfig

    fields = {main.env_name(n) for n in ServiceConfig.model_fields}
    assert set(env) <= fields, f"not serve settings: {sorted(set(env) - fields)}"
    from unittest import mock

    clean = {k: v for k, v in os.environ.items() if not k.startswith("CRT6D_")}
    with mock.patch.dict(os.environ, {**clean, **{k: str(v) for k, v in env.items()}}, clear=True):
        return main.config_from_args(main.build_parser().parse_args(argv or []))


# ---------------------------------------------------------------------------------------------- prometheus
@needs_promtool
def test_promtool_check_config():
    out = subprocess.run([PROMTOOL, "check", "config", str(DEPLOY / "prometheus" / "prometheus.yml")],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert "SUCCESS" in out.stdout + out.stderr


@needs_promtool
def test_promtool_check_metrics_static():
    out = subprocess.run([PROMTOOL, "check", "metrics"], input=service_exposition(), capture_output=True,
                         text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr


@needs_promtool
def test_promtool_check_metrics_live(tmp_path_factory):
    from test_client_live import start_live_server

    from crt6d.client import Camera, Detection, EstimateRequest, RestClient

    import cv2
    import numpy as np

    server = start_live_server(tmp_path_factory)
    with server:
        ok, png = cv2.imencode(".png", np.zeros((120, 160, 3), np.uint8))
        with RestClient(server.http_url) as c:
            c.estimate(EstimateRequest(image=png.tobytes(), camera=Camera.from_intrinsics(200, 200, 80, 60),
                                       detections=(Detection(1, (40, 30, 50, 50)),)))  # fmt: skip
        text = urllib.request.urlopen(server.http_url + "/metrics", timeout=10).read().decode()
    out = subprocess.run([PROMTOOL, "check", "metrics"], input=text, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    names = exported_names(text)
    assert "crt6d_requests_total" in names and "crt6d_batch_size_bucket" in names
    used = {m for e in dashboard_queries() + rule_exprs() for m in METRIC_RE.findall(e)}
    assert used <= names, f"dashboard/rules use metrics the live service does not export: {used - names}"
    # the scrape target's metrics path is the one the service serves
    prom = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    assert prom["scrape_configs"][0]["metrics_path"] == "/metrics"


def test_dashboard_and_rules_use_exported_metrics():
    names = exported_names(service_exposition())
    exprs = dashboard_queries() + rule_exprs()
    used = {m for e in exprs for m in METRIC_RE.findall(e)}
    assert used, "no crt6d_ metric found in the dashboard"
    assert used <= names, f"unknown metrics: {sorted(used - names)}"
    # every metric the service exports is on the dashboard
    families = {n for n in names if not n.endswith("_created")}
    shown = {re.sub(r"_(bucket|sum|count|total|info)$", "", m) for m in used}
    missing = {re.sub(r"_(bucket|sum|count|total|info)$", "", n) for n in families} - shown
    assert not missing, f"exported but not on the dashboard: {sorted(missing)}"


def test_dashboard_panels():
    dash = json.loads((DEPLOY / "grafana" / "dashboards" / "crt6d.json").read_text())
    ds = yaml.safe_load((DEPLOY / "grafana" / "provisioning" / "datasources" / "prometheus.yml").read_text())
    uid = ds["datasources"][0]["uid"]
    assert dash["uid"] and dash["title"]
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids))
    for p in dash["panels"]:
        assert p["datasource"]["uid"] == uid, p["title"]
        for t in p["targets"]:
            assert t["datasource"]["uid"] == uid
            assert t["expr"].count("(") == t["expr"].count(")"), t["expr"]
    exprs = " ".join(dashboard_queries())
    assert "rate(crt6d_requests_total" in exprs
    for q in ("0.50", "0.90", "0.99"):
        assert f"histogram_quantile({q}, sum by (le) (rate(crt6d_request_duration_seconds_bucket" in exprs
    assert "crt6d_batch_size_bucket" in exprs and "crt6d_queue_depth" in exprs
    assert "sum by (reason) (rate(crt6d_rejected_requests_total" in exprs
    prov = yaml.safe_load((DEPLOY / "grafana" / "provisioning" / "dashboards" / "crt6d.yml").read_text())
    assert prov["providers"][0]["options"]["path"] == "/var/lib/grafana/dashboards"


# ------------------------------------------------------------------------------------------------ compose
def test_compose_file():
    compose = yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())
    services = compose["services"]
    prom = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    target = prom["scrape_configs"][0]["static_configs"][0]["targets"][0]
    host, port = target.split(":")
    for name in ("service", "service-cpu"):
        svc = services[name]
        assert set(svc["ports"]) == {"8080:8080", "50051:50051"}, name
        assert svc["command"] == ["crt6d", "serve"], "settings go in environment (CRT6D_*), not flags"
        env = {k: str(v) for k, v in svc["environment"].items()}
        check_serve_env(env) if _server_importable() else None
        assert env["CRT6D_HTTP_PORT"] == port and env["CRT6D_GRPC_PORT"] == "50051"
        aliases = {name} | set((svc.get("networks") or {}).get("default", {}).get("aliases", []))
        assert host in aliases, f"prometheus scrapes {host}, {name} answers as {aliases}"
        build = svc["build"]
        assert (DEPLOY / build["context"] / build["dockerfile"]).is_file()
        assert "/readyz" in " ".join(svc["healthcheck"]["test"])
    gpu = services["service"]["deploy"]["resources"]["reservations"]["devices"][0]
    assert gpu["driver"] == "nvidia" and "gpu" in gpu["capabilities"]
    assert services["service-cpu"]["build"]["args"]["BASE_IMAGE"].startswith("python:3.11")
    for name in ("prometheus", "grafana"):
        for vol in services[name]["volumes"]:
            src = vol.split(":")[0]
            if src.startswith("."):
                assert (DEPLOY / src).exists(), f"{name} mounts missing {src}"
    ds = yaml.safe_load((DEPLOY / "grafana" / "provisioning" / "datasources" / "prometheus.yml").read_text())
    assert ds["datasources"][0]["url"] == "http://prometheus:9090"
    assert "9090:9090" in services["prometheus"]["ports"]


def _server_importable() -> bool:
    try:
        import crt6d.service.main  # noqa: F401
    except ImportError:
        return False
    return True


# --------------------------------------------------------------------------------------------- kubernetes
def test_k8s_manifests():
    docs = load_k8s()
    (dep,), (cm,), (hpa,) = docs["Deployment"], docs["ConfigMap"], docs["HorizontalPodAutoscaler"]
    services = docs["Service"]
    spec = dep["spec"]["template"]["spec"]
    (c,) = spec["containers"]
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items()
    # resources: one GPU, requested = limited (extended resources), memory limit set
    res = c["resources"]
    assert str(res["limits"]["nvidia.com/gpu"]) == "1" and str(res["requests"]["nvidia.com/gpu"]) == "1"
    assert "memory" in res["limits"] and "cpu" in res["requests"]
    # native gRPC probes on the container's gRPC port
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"http": 8080, "grpc": 50051}
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        assert c[probe]["grpc"]["port"] == ports["grpc"], probe
    # shutdown: preStop sleep + the server's drain grace fit in terminationGracePeriodSeconds
    pre = c["lifecycle"]["preStop"]["exec"]["command"]
    assert pre[0] == "sleep"
    grace = float(cm["data"]["CRT6D_GRACE_S"])
    assert spec["terminationGracePeriodSeconds"] >= float(pre[1]) + grace + 2
    assert spec["terminationGracePeriodSeconds"] <= float(pre[1]) + grace + 15
    # non-root, like the image
    assert spec["securityContext"]["runAsNonRoot"] is True and spec["securityContext"]["runAsUser"] == 10001
    # settings: the ConfigMap (envFrom) and the container's CRT6D_* env are crt6d serve's own variables,
    # no flags; crt6d serve accepts them; the ports are the container's
    assert c["envFrom"][0]["configMapRef"]["name"] == cm["metadata"]["name"]
    assert c["command"] == ["crt6d", "serve"] and not c.get("args")
    assert "$(" not in json.dumps(c)
    env = {**cm["data"], **{e["name"]: e["value"] for e in c["env"] if e["name"].startswith("CRT6D_")}}
    assert all(k.startswith("CRT6D_") for k in cm["data"])
    assert env["CRT6D_HTTP_PORT"] == "8080" and env["CRT6D_GRPC_PORT"] == "50051"
    if _server_importable():
        cfg = check_serve_env(env)
        assert cfg.max_batch_size == int(cm["data"]["CRT6D_MAX_BATCH_SIZE"]) and cfg.device == cm["data"]["CRT6D_DEVICE"]
    # services route both ports to the pods
    main = next(s for s in services if s["metadata"]["name"] == "crt6d")
    assert main["spec"]["selector"].items() <= labels.items()
    assert {p["port"] for p in main["spec"]["ports"]} == {8080, 50051}
    assert {p["targetPort"] for p in main["spec"]["ports"]} <= set(ports)
    # HPA
    assert hpa["apiVersion"] == "autoscaling/v2"
    ref = hpa["spec"]["scaleTargetRef"]
    assert ref["kind"] == "Deployment" and ref["name"] == dep["metadata"]["name"]
    assert 1 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
    names = exported_names(service_exposition())
    for m in hpa["spec"]["metrics"]:
        if m["type"] == "Pods":
            assert m["pods"]["metric"]["name"] in names
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    assert sorted(kust["resources"]) == sorted(p.name for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml")


def test_drain_grace_matches_the_server_default():
    cfg = pytest.importorskip("crt6d.service.config")
    cm = load_k8s()["ConfigMap"][0]
    assert float(cm["data"]["CRT6D_GRACE_S"]) == cfg.ServiceConfig().grace_s


# --------------------------------------------------------------------------------------------- Dockerfile
def _dockerfile() -> list[tuple[str, str]]:
    text = (REPO / "Dockerfile").read_text()
    text = re.sub(r"\\\n", " ", text)
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            op, _, rest = line.partition(" ")
            out.append((op.upper(), rest.strip()))
    return out


def test_dockerfile_structure():
    ins = _dockerfile()
    ops = [op for op, _ in ins]
    assert ins[0][0] == "ARG" and ins[0][1].startswith("BASE_IMAGE=nvidia/cuda:") and "runtime" in ins[0][1]
    froms = [rest for op, rest in ins if op == "FROM"]
    assert froms[0].startswith("${BASE_IMAGE}")
    # the final stage: non-root, ports, healthcheck on /readyz, crt6d serve
    last = len(ops) - 1 - ops[::-1].index("FROM")
    final = ins[last:]
    user = [rest for op, rest in final if op == "USER"]
    assert user and not user[-1].startswith(("root", "0"))
    assert {p for op, rest in final if op == "EXPOSE" for p in rest.split()} == {"8080", "50051"}
    (hc,) = [rest for op, rest in final if op == "HEALTHCHECK"]
    assert "/readyz" in hc
    code = re.search(r'python -c "(.*)"', hc).group(1)
    compile(code, "<healthcheck>", "exec")
    (cmd,) = [rest for op, rest in final if op == "CMD"]
    argv = json.loads(cmd)
    assert argv[:2] == ["crt6d", "serve"]
    if _server_importable():
        check_serve_args(argv[2:])
    # the install: the server extra from the copied sources; every COPY source exists and is not ignored
    assert any(op == "RUN" and 'pip install ".[server]"' in rest for op, rest in ins)
    ignored = [ln.strip() for ln in (REPO / ".dockerignore").read_text().splitlines()
               if ln.strip() and not ln.startswith("#")]  # fmt: skip
    for op, rest in ins:
        if op == "COPY" and not rest.startswith("--from"):
            *srcs, _ = rest.split()
            for s in srcs:
                s = re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", s)  # ${WHEELHOUSE:-placeholder}: the default
                assert (REPO / s).exists() or s == "README.md", f"COPY {s}: missing"
                assert s.rstrip("/") not in ignored, f"COPY {s} is excluded by .dockerignore"


def test_dockerfile_offline_mode():
    """``--build-arg WHEELHOUSE=dir/``: pip uses that folder only, apt-get runs only for what the base lacks;
    the default (no WHEELHOUSE) stays online."""
    ins = _dockerfile()
    froms = [i for i, (op, _) in enumerate(ins) if op == "FROM"]
    build = next(i for i in froms if ins[i][1].endswith(" AS build"))
    stage = ins[build : min([i for i in froms if i > build] or [len(ins)])]
    assert ("ARG", "WHEELHOUSE=") in stage, "WHEELHOUSE must default to empty (online)"
    (copy,) = [rest for op, rest in stage if op == "COPY" and "WHEELHOUSE" in rest]
    src, dst = copy.split()
    assert re.fullmatch(r"\$\{WHEELHOUSE:-[^}]+\}", src) and dst.startswith("/tmp/")
    runs = [rest for op, rest in stage if op == "RUN"]
    pip_runs = [i for i, r in enumerate(runs) if "pip install" in r]
    conf = next(i for i, r in enumerate(runs) if "no-index = true" in r)
    assert conf < min(pip_runs), "the offline pip config must come before the first pip install"
    assert 'if [ -n "$WHEELHOUSE" ]' in runs[conf] and dst.rstrip("/") in runs[conf]
    # the runtime stage does not see the wheelhouse: it copies /opt/venv only
    last = max(froms)
    assert not any("wheelhouse" in rest for _, rest in ins[last:])
    # apt-get only when something is missing (an offline build has no network)
    (base_run,) = [rest for op, rest in ins[froms[0] :] if op == "RUN" and "apt-get" in rest][:1]
    assert base_run.index('if [ -n "$need" ]') < base_run.index("apt-get update")
    assert "wheels/" not in (REPO / ".dockerignore").read_text().split()


def test_docker_smoke_script():
    script = (REPO / "scripts" / "docker_smoke.sh").read_text()
    assert subprocess.run(["bash", "-n", str(REPO / "scripts" / "docker_smoke.sh")]).returncode == 0
    for needle in ("--network none", "--build-arg WHEELHOUSE=wheels/", "--format docker",  # HEALTHCHECK kept
                   "podman healthcheck run", "podman stop", "trap cleanup EXIT", "/readyz", "/metrics"):
        assert needle in script, needle
    readme = (DEPLOY / "README.md").read_text()
    assert "scripts/docker_smoke.sh" in readme and "WHEELHOUSE" in readme


def test_validate_script_replays_the_dockerfile_install_lines():
    script = (REPO / "scripts" / "validate_deploy.sh").read_text()
    docker = re.sub(r"\\\n\s*", " ", (REPO / "Dockerfile").read_text())
    for var in ("PIP_BOOTSTRAP", "PIP_PROJECT", "IMPORT_CHECK"):
        cmd = re.search(rf"^{var}='(.*)'$", script, re.M).group(1)
        assert cmd in docker, f"{var}: {cmd!r} is not in the Dockerfile"
    assert 'pip install --index-url "$TORCH_INDEX_URL" torch torchvision' in docker
    assert subprocess.run(["bash", "-n", str(REPO / "scripts" / "validate_deploy.sh")]).returncode == 0


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("CRT6D_VALIDATE_VENV") != "1",
                    reason="downloads torch (~3 GB): set CRT6D_VALIDATE_VENV=1 (or run scripts/validate_deploy.sh --venv)")  # fmt: skip
def test_dockerfile_install_in_clean_venv():
    env = {k: v for k, v in os.environ.items() if k != "CRT6D_VALIDATE_VENV"}  # no recursion via the script
    out = subprocess.run(["bash", str(REPO / "scripts" / "validate_deploy.sh"), "--venv"], capture_output=True,
                         text=True, timeout=3600, cwd=REPO, env=env)  # fmt: skip
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    assert "venv check ok" in out.stdout
