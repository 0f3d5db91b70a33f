#!/usr/bin/env bash
# Validate the deployment files without a Docker engine.
#
#   scripts/validate_deploy.sh            static checks: promtool check config, then tests/test_deploy.py
#                                         (manifests, compose, dashboard queries vs exported metrics,
#                                         promtool check metrics on a live /metrics, Dockerfile structure)
#   scripts/validate_deploy.sh --venv     also replays the Dockerfile's install steps in a clean virtualenv
#                                         from a copy of the Docker build context (the real torch wheel from
#                                         PyPI, ~3 GB of CUDA wheels: minutes, not for every CI run), then
#                                         starts `crt6d serve` from it and checks /readyz, /metrics, gRPC.
#
# Needs: python3 with the project's [dev] extras for the tests; promtool (Debian: apt-get install -y
# --no-install-recommends prometheus) for the Prometheus checks (skipped with a note when absent).
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
PY=${PYTHON:-python3}

VENV_CHECK=0
for arg in "$@"; do
    case "$arg" in
        --venv) VENV_CHECK=1 ;;
        -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
        *) echo "unknown argument: $arg" >&2; exit 2 ;;
    esac
done

echo "== promtool check config"
if command -v promtool >/dev/null; then
    promtool check config deploy/prometheus/prometheus.yml
else
    echo "promtool not found (apt-get install -y --no-install-recommends prometheus); skipped"
fi

echo "== tests/test_deploy.py"
"$PY" -m pytest -q -p no:cacheprovider tests/test_deploy.py

[ "$VENV_CHECK" = 1 ] || exit 0

# ----------------------------------------------------------------------------- Dockerfile install replay
# These are the Dockerfile's install commands, verbatim (tests/test_deploy.py checks that each one
# appears in the Dockerfile, so the two cannot drift apart).
PIP_BOOTSTRAP='pip install --upgrade pip setuptools wheel'
PIP_PROJECT='pip install ".[server]"'
IMPORT_CHECK='python -c "import crt6d.service.main, crt6d.client, crt6d.proto.crt6d.v1.pose_service_pb2_grpc"'

WORK=$(mktemp -d "${TMPDIR:-/tmp}/crt6d-venv-check.XXXXXX")
SERVER_PID=""
cleanup() {
    if [ -n "$SERVER_PID" ]; then kill "$SERVER_PID" 2>/dev/null || true; wait "$SERVER_PID" 2>/dev/null || true; fi
    rm -rf "$WORK"
}
trap cleanup EXIT
trap 'echo "validate_deploy.sh: failed at line $LINENO" >&2' ERR

echo "== build context copy (the Dockerfile's COPY lines) -> $WORK/src"
mkdir -p "$WORK/src"
for p in pyproject.toml README.md; do
    [ -f "$p" ] || { echo "missing $p (the Dockerfile COPYs it; pyproject.toml names README.md)" >&2; exit 1; }
    cp "$p" "$WORK/src/"
done
for d in model service client proto; do
    (cd "$REPO" && tar --exclude='__pycache__' --exclude='*.pyc' -cf - "$d") | (cd "$WORK/src" && tar -xf -)
done

echo "== clean virtualenv: $WORK/venv"
"$PY" -m venv "$WORK/venv"
# shellcheck disable=SC1091
. "$WORK/venv/bin/activate"
cd "$WORK/src"
t0=$(date +%s)
eval "$PIP_BOOTSTRAP"
if [ -n "${TORCH_INDEX_URL:-}" ]; then pip install --index-url "$TORCH_INDEX_URL" torch torchvision; fi
eval "$PIP_PROJECT"
eval "$IMPORT_CHECK"
echo "install took $(( $(date +%s) - t0 )) s"

echo "== smoke test: crt6d serve from the clean venv"
cd "$WORK"
python - <<'PY'
import socket
from crt6d.model.checkpoint import make_random_checkpoint
make_random_checkpoint("random.safetensors")
ports = []
for _ in range(2):
    s = socket.socket(); s.bind(("127.0.0.1", 0)); ports.append(s.getsockname()[1]); s.close()
open("ports", "w").write(" ".join(map(str, ports)) + "\n")
PY
read -r HTTP_PORT GRPC_PORT < ports || true
[ -n "${GRPC_PORT:-}" ] || { echo "could not pick free ports" >&2; exit 1; }
crt6d serve --checkpoint random.safetensors --host 127.0.0.1 --http-port "$HTTP_PORT" --grpc-port "$GRPC_PORT" \
    --torch-threads 1 --grace-s 2 >serve.log 2>&1 &
SERVER_PID=$!
python - "$HTTP_PORT" "$GRPC_PORT" <<'PY'
import sys, time, urllib.request
http_port, grpc_port = sys.argv[1], sys.argv[2]
deadline = time.time() + 180
while True:
    try:
        if urllib.request.urlopen(f"http://127.0.0.1:{http_port}/readyz", timeout=2).status == 200:
            break
    except Exception:
        pass
    if time.time() > deadline:
        print(open("serve.log").read()); sys.exit("server not ready within 180 s")
    time.sleep(1)
metrics = urllib.request.urlopen(f"http://127.0.0.1:{http_port}/metrics", timeout=5).read().decode()
assert "crt6d_queue_depth" in metrics, metrics[:500]
from crt6d.client import GrpcClient
with GrpcClient(f"127.0.0.1:{grpc_port}") as c:
    assert c.ready(), "gRPC health not SERVING"
    print("objects:", [o.obj_id for o in c.list_objects().objects])
print("smoke test ok")
PY
kill -TERM "$SERVER_PID"; wait "$SERVER_PID" || true; SERVER_PID=""
echo "== venv check ok"
