#!/usr/bin/env bash
# Build the Docker image for real, offline, with podman, run it and check it from outside.
#
#   scripts/docker_smoke.sh [--cache DIR] [--ref REF] [--compose] [--keep] [--no-install]
#                           [--mirror URL] [--suite NAME]
#
#   --cache DIR    base rootfs tarball, wheelhouse and client venv (default $CRT6D_DOCKER_CACHE,
#                  else ~/.cache/crt6d-docker); kept between runs, so a second run downloads nothing
#   --ref REF      build context from `git archive REF` instead of the working tree
#   --compose      also run the image through `podman play kube` with deploy/k8s, then
#                  deploy/docker-compose.yml's service-cpu + prometheus (scripts/compose_podman.py; a
#                  Prometheus image from Debian's package, debootstrapped too) and check that Prometheus
#                  scrapes the service (up == 1); see deploy/README.md for what podman 4.3 needs
#   --keep         keep the image (crt6d:smoke) afterwards; the container is always removed
#   --no-install   do not apt-get install podman, runc, debootstrap when missing (fail instead)
#   --mirror URL   Debian mirror for debootstrap (default $CRT6D_DEBIAN_MIRROR, else the one this machine's
#                  apt uses: scripts/apt_source.py reads /etc/apt/sources.list{,.d/*.list,.d/*.sources})
#   --suite NAME   Debian suite of the base images (default $CRT6D_DEBIAN_SUITE, else the host's release)
#
# Steps: apt-get install podman runc debootstrap (when missing) -> Debian base image (debootstrap
# --variant=minbase + podman import, cached as localhost/debian-base:SUITE) -> wheelhouse (pip download
# on the host for the base image's Python, cached) -> podman build --network none --build-arg
# WHEELHOUSE=wheels/ -> podman run (host network, the image's own non-root user) -> checks: /readyz,
# grpc.health.v1, crt6d predict --sample over REST and gRPC, /metrics, the image's HEALTHCHECK, SIGTERM
# drain (podman stop: exit code 0 within the grace period). Prints image size, build time, time to ready.
# Needs root (rootful podman; debootstrap) and free host ports 8080 and 50051 (and 9090 with --compose).
# Exit non-zero on any failure.
#
# podman here: crun fails ("cgroups in hybrid mode not supported") -> --runtime runc; the default ulimits
# fail ("setrlimit: Operation not permitted") -> a containers.conf with default_ulimits = [] (CONTAINERS_CONF).
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)

CACHE=${CRT6D_DOCKER_CACHE:-$HOME/.cache/crt6d-docker}
MIRROR=${CRT6D_DEBIAN_MIRROR:-}
SUITE=${CRT6D_DEBIAN_SUITE:-}
REF=""
COMPOSE=0
KEEP=0
INSTALL=1
while [ $# -gt 0 ]; do
    case "$1" in
        --cache) CACHE=$2; shift ;;
        --cache=*) CACHE=${1#*=} ;;
        --ref) REF=$2; shift ;;
        --ref=*) REF=${1#*=} ;;
        --compose) COMPOSE=1 ;;
        --keep) KEEP=1 ;;
        --no-install) INSTALL=0 ;;
        --mirror) MIRROR=$2; shift ;;
        --mirror=*) MIRROR=${1#*=} ;;
        --suite) SUITE=$2; shift ;;
        --suite=*) SUITE=${1#*=} ;;
        -h|--help) sed -n '2,30p' "$0"; exit 0 ;;
        *) echo "unknown argument: $1" >&2; exit 2 ;;
    esac
    shift
done

IMAGE=localhost/crt6d:smoke
NAME=crt6d-smoke-$$
HTTP=http://127.0.0.1:8080
GRPC=127.0.0.1:50051
STOP_TIMEOUT=20   # the compose file's stop_grace_period; the server's --grace-s default is 10

say() { printf '\n== %s\n' "$*"; }
die() { echo "docker_smoke.sh: FAILED: $*" >&2; exit 1; }
now() { date +%s.%N; }
secs() { python3 -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.1f}')" "$1" "$2"; }

[ "$(id -u)" -eq 0 ] || die "run as root (rootful podman, debootstrap)"
command -v python3 >/dev/null || die "python3 is needed on the host"

# Debian mirror and suite for debootstrap: the flags, else the environment, else this machine's apt sources
if [ -z "$MIRROR" ] || [ -z "$SUITE" ]; then
    if apt_src=$(python3 "$REPO/scripts/apt_source.py" ${SUITE:+--suite "$SUITE"}); then
        read -r apt_mirror apt_suite <<<"$apt_src"
        MIRROR=${MIRROR:-$apt_mirror}
        SUITE=${SUITE:-$apt_suite}
    fi
fi
[ -n "$SUITE" ] || die "no Debian suite found in the apt sources: give --suite NAME (and --mirror URL)"
BASE_IMAGE=localhost/debian-base:$SUITE
PROM_IMAGE=localhost/crt6d-prometheus:$SUITE

WORK=$(mktemp -d "${TMPDIR:-/tmp}/crt6d-docker-smoke.XXXXXX")
CONTAINERS=()
VOLUMES=()
cleanup() {
    local rc=$?
    for c in "${CONTAINERS[@]}"; do
        podman rm -f -t 0 "$c" >/dev/null 2>&1 || true
    done
    for v in "${VOLUMES[@]}"; do
        podman volume rm -f "$v" >/dev/null 2>&1 || true
    done
    if [ "$COMPOSE" = 1 ] && [ -n "${KUBE_YAML:-}" ]; then
        podman play kube --down "$KUBE_YAML" >/dev/null 2>&1 || true
    fi
    if [ "$KEEP" = 0 ] && command -v podman >/dev/null; then
        podman rmi -f "$IMAGE" >/dev/null 2>&1 || true
    fi
    rm -rf "$WORK"
    [ "$rc" = 0 ] && echo "docker_smoke.sh: all checks passed" || echo "docker_smoke.sh: exit $rc" >&2
}
trap cleanup EXIT
trap 'echo "docker_smoke.sh: failed at line $LINENO" >&2' ERR

# ------------------------------------------------------------------------------------------ tools
say "tools: podman, runc, debootstrap"
need=()
for t in podman:podman runc:runc debootstrap:debootstrap; do
    command -v "${t%%:*}" >/dev/null || need+=("${t#*:}")
done
# play kube builds a local pause image from catatonit
[ "$COMPOSE" = 1 ] && ! command -v catatonit >/dev/null && need+=(catatonit)
if [ ${#need[@]} -gt 0 ]; then
    [ "$INSTALL" = 1 ] || die "missing: ${need[*]} (apt-get install -y --no-install-recommends ${need[*]})"
    t0=$(now)
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq || die "apt-get update"
    apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null || die "apt-get install ${need[*]}"
    echo "installed ${need[*]} in $(secs "$t0" "$(now)") s"
fi
for t in podman runc debootstrap; do command -v "$t" >/dev/null || die "$t not installed"; done
[ "$COMPOSE" = 1 ] && { command -v catatonit >/dev/null || die "catatonit not installed"; }
podman --version
# the default ulimits cannot be set in this kind of sandbox; pids_limit 0 = no pids cgroup limit
cat >"$WORK/containers.conf" <<'EOF'
[containers]
default_ulimits = []
pids_limit = 0
EOF
export CONTAINERS_CONF=$WORK/containers.conf
PODMAN=(podman --runtime runc)

# -------------------------------------------------------------------------------------- base image
# debootstrap_image IMAGE TAR PACKAGES [podman import --change ...]: a minbase rootfs of $SUITE with
# PACKAGES, cached as TAR, imported as IMAGE (only when IMAGE is missing)
debootstrap_image() {
    local image=$1 tar=$2 include=$3 root t0
    shift 3
    podman image exists "$image" && return 0
    if [ ! -s "$tar" ]; then
        [ -n "$MIRROR" ] || die "no Debian mirror found in the apt sources: give --mirror URL"
        say "$image: debootstrap $SUITE ($MIRROR) --include=$include"
        t0=$(now)
        root=$WORK/rootfs
        nice -n 10 debootstrap --variant=minbase --include="$include" "$SUITE" "$root" "$MIRROR" \
            >"$WORK/debootstrap.log" 2>&1 || { tail -20 "$WORK/debootstrap.log"; die "debootstrap"; }
        rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
        if [ "$image" = "$PROM_IMAGE" ]; then  # the TSDB folder, the prometheus user's (as upstream's /prometheus)
            chroot "$root" install -d -o prometheus -g prometheus /prometheus
        fi
        tar -C "$root" -cf "$tar.tmp" . && mv "$tar.tmp" "$tar"
        rm -rf "$root"
        echo "debootstrap: $(secs "$t0" "$(now)") s, $(du -h "$tar" | cut -f1) tar"
    fi
    say "$image: podman import"
    podman import --quiet "$@" "$tar" "$image" >/dev/null
}
mkdir -p "$CACHE"
debootstrap_image "$BASE_IMAGE" "$CACHE/debian-$SUITE-minbase.tar" python3,python3-venv,ca-certificates,libglib2.0-0
if [ "$COMPOSE" = 1 ]; then
    # the compose file's Prometheus, from Debian's package (no image registry here): run like the
    # upstream image (entrypoint the binary, user prometheus, TSDB in /prometheus, the working directory)
    debootstrap_image "$PROM_IMAGE" "$CACHE/debian-$SUITE-prometheus.tar" prometheus,ca-certificates \
        --change 'ENTRYPOINT ["/usr/bin/prometheus"]' \
        --change 'CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]' \
        --change 'USER prometheus' --change 'WORKDIR /prometheus' --change 'EXPOSE 9090'
    PROM_VERSION=$("${PODMAN[@]}" run --rm --network none "$PROM_IMAGE" --version 2>&1) \
        || die "prometheus in $PROM_IMAGE: $PROM_VERSION"
    echo "$PROM_IMAGE: ${PROM_VERSION%%$'\n'*}"
fi
read -r PYTAG GLIBC < <("${PODMAN[@]}" run --rm --network none "$BASE_IMAGE" python3 -c \
    'import platform, sys; print("%d.%d" % sys.version_info[:2], platform.libc_ver()[1])') \
    || die "python3 in $BASE_IMAGE"
[ -n "${GLIBC:-}" ] || die "python3 in $BASE_IMAGE"
echo "$BASE_IMAGE: python $PYTAG, glibc $GLIBC"

# --------------------------------------------------------------------------------------- wheelhouse
# every requirement of `pip install ".[server]"` plus the build backend, as wheels for the image's Python
REQS=$(python3 - "$REPO/pyproject.toml" <<'PY'
import re, sys
try:
    import tomllib
except ImportError:  # Python < 3.11
    import tomli as tomllib
p = tomllib.load(open(sys.argv[1], "rb"))
reqs = list(p["build-system"]["requires"]) + list(p["project"]["dependencies"])
reqs += p["project"]["optional-dependencies"]["server"]
print("\n".join(["pip"] + reqs))
PY
)
WHEELS=$CACHE/wheels-cp${PYTAG/./}
KEY=$(printf '%s\n%s\n%s\n' "$REQS" "$GLIBC" "${TORCH_INDEX_URL:-}" | sha256sum | cut -c1-16)
if [ "$(cat "$WHEELS/.key" 2>/dev/null)" != "$KEY" ]; then
    say "wheelhouse: pip download for cp${PYTAG/./} -> $WHEELS"
    t0=$(now)
    rm -rf "$WHEELS.tmp"; mkdir -p "$WHEELS.tmp"
    # pip does not widen --platform: name every manylinux tag the image's glibc accepts (as pip would there)
    PLAT=(--only-binary=:all: --python-version "$PYTAG" --implementation cp --abi "cp${PYTAG/./}")
    for ((m = ${GLIBC#*.}; m >= 5; m--)); do PLAT+=(--platform "manylinux_2_${m}_x86_64"); done
    PLAT+=(--platform manylinux2014_x86_64 --platform manylinux2010_x86_64 --platform manylinux1_x86_64
           --platform linux_x86_64)
    mapfile -t req_list <<<"$REQS"
    if [ -n "${TORCH_INDEX_URL:-}" ]; then
        python3 -m pip download -q -d "$WHEELS.tmp" "${PLAT[@]}" --index-url "$TORCH_INDEX_URL" torch torchvision \
            || die "pip download torch from $TORCH_INDEX_URL"
    fi
    python3 -m pip download -q -d "$WHEELS.tmp" "${PLAT[@]}" "${req_list[@]}" || die "pip download"
    rm -rf "$WHEELS"; mv "$WHEELS.tmp" "$WHEELS"; echo "$KEY" >"$WHEELS/.key"
    echo "wheelhouse: $(ls "$WHEELS"/*.whl | wc -l) wheels, $(du -sh "$WHEELS" | cut -f1), $(secs "$t0" "$(now)") s"
else
    echo "wheelhouse: cached, $(ls "$WHEELS"/*.whl | wc -l) wheels, $(du -sh "$WHEELS" | cut -f1)"
fi

# ------------------------------------------------------------------------------------ build context
say "build context${REF:+ (git archive $REF)}"
CTX=$WORK/context
mkdir -p "$CTX"
if [ -n "$REF" ]; then
    git -C "$REPO" archive "$REF" Dockerfile .dockerignore pyproject.toml README.md model service client proto \
        | tar -C "$CTX" -xf -
else
    cp Dockerfile .dockerignore pyproject.toml README.md "$CTX/"
    tar --exclude='__pycache__' --exclude='*.pyc' -cf - model service client proto | tar -C "$CTX" -xf -
fi
# hard links when the cache is on the same file system (no 3 GB copy)
cp -al "$WHEELS" "$CTX/wheels" 2>/dev/null || cp -a "$WHEELS" "$CTX/wheels"
du -sh --exclude=wheels "$CTX" | cut -f1 | sed 's/^/context without wheels: /'

# ------------------------------------------------------------------------------------------ build
say "podman build (offline: --network none, WHEELHOUSE=wheels/, BASE_IMAGE=$BASE_IMAGE)"
t0=$(now)
# --layers=false: no per-step cache images (each would hold a copy of the ~7 GB venv); the build stage
# stays a working container for COPY --from and is removed at the end
nice -n 10 "${PODMAN[@]}" build --format docker --network none --layers=false -t "$IMAGE" \
    --build-arg BASE_IMAGE="$BASE_IMAGE" --build-arg WHEELHOUSE=wheels/ --build-arg REQUIRE_BUNDLED_MODEL=1 \
    "$CTX" >"$WORK/build.log" 2>&1 || { tail -40 "$WORK/build.log"; die "podman build"; }
BUILD_S=$(secs "$t0" "$(now)")
grep -E '^(offline build|bundled model|WARNING)' "$WORK/build.log" || true
SIZE=$(podman image inspect --format '{{.Size}}' "$IMAGE")
SIZE_H=$(python3 -c "import sys; print(f'{int(sys.argv[1]) / 2**30:.2f} GiB')" "$SIZE")
echo "build: $BUILD_S s, image $IMAGE: $SIZE_H ($SIZE bytes)"
rm -rf "$CTX"

# static facts of the image: user, healthcheck, ports
USER_CFG=$(podman image inspect --format '{{.Config.User}}' "$IMAGE")
[ "$USER_CFG" = "crt6d:crt6d" ] || die "image user is '$USER_CFG', not crt6d:crt6d"
HC=$(podman image inspect --format '{{json .Config.Healthcheck}}' "$IMAGE")
grep -q '/readyz' <<<"$HC" || die "image has no HEALTHCHECK on /readyz: $HC"

# -------------------------------------------------------------------------------------------- run
PORTS=(8080 50051); [ "$COMPOSE" = 1 ] && PORTS+=(9090)
python3 - "${PORTS[@]}" <<'PY' || die "host ports ${PORTS[*]} are busy (another server running?)"
import socket, sys
for port in map(int, sys.argv[1:]):
    s = socket.socket()
    try:
        s.bind(("127.0.0.1", port))
    except OSError:
        sys.exit(f"port {port} in use")
    finally:
        s.close()
PY

wait_ready() {  # [URL [CA]]: URL/readyz answers 200 within 300 s (default $HTTP; https:// verified with CA)
    python3 - "${1:-$HTTP}" "${2:-}" <<'PY'
import ssl, sys, time, urllib.request
ctx = ssl.create_default_context(cafile=sys.argv[2]) if sys.argv[2] else None
deadline = time.time() + 300
while time.time() < deadline:
    try:
        if urllib.request.urlopen(sys.argv[1] + "/readyz", timeout=2, context=ctx).status == 200:
            sys.exit(0)
    except OSError:
        pass
    time.sleep(0.5)
sys.exit(1)
PY
}
# podman without systemd cannot start the HEALTHCHECK timer; it says so on every run/stop (harmless here:
# the check itself is run below with podman healthcheck run)
quiet_systemd() { grep -v 'unable to get systemd connection' >&2 || true; }

say "podman run (host network, image user)"
t0=$(now)
CONTAINERS+=("$NAME")
"${PODMAN[@]}" run -d --name "$NAME" --network host --stop-timeout "$STOP_TIMEOUT" "$IMAGE" \
    >/dev/null 2> >(quiet_systemd)
wait_ready || { podman logs "$NAME" 2>&1 | tail -30; die "not ready within 300 s"; }
READY_S=$(secs "$t0" "$(now)")
echo "ready after $READY_S s (podman run -> /readyz 200)"
UID_IN=$(podman exec "$NAME" id -u)
[ "$UID_IN" = 10001 ] || die "server runs as uid $UID_IN, not 10001"
podman logs "$NAME" 2>&1 | grep -E "ready:|RANDOM" || true
# logs read whole first: grep -q in a pipe can end it early, and pipefail then fails on podman's SIGPIPE
LOGS=$(podman logs "$NAME" 2>&1 || true)
grep -q "RANDOM WEIGHTS" <<<"$LOGS" && die "the image serves random weights (no bundled model)"

# ---------------------------------------------------------------------------------- client checks
# the project's client on the host: this python3 if it imports crt6d.client, else a venv in the cache
CLIENT_PY=python3
if ! python3 -c "import crt6d.client, grpc, yaml" 2>/dev/null; then
    CLIENT_VENV=$CACHE/client-venv
    if ! "$CLIENT_VENV/bin/python" -c "import crt6d.client, grpc, yaml" 2>/dev/null; then
        say "client venv: $CLIENT_VENV (pip install the project without extras, pyyaml)"
        python3 -m venv "$CLIENT_VENV"
        "$CLIENT_VENV/bin/python" -m pip install -q "$REPO" pyyaml || die "pip install the client"
    fi
    CLIENT_PY=$CLIENT_VENV/bin/python
fi
CRT6D=("$CLIENT_PY" -c "import sys; from crt6d.client.cli import main; sys.exit(main())")

say "check: /readyz, grpc.health.v1"
"$CLIENT_PY" - "$HTTP" "$GRPC" <<'PY' || die "readiness checks"
import sys, urllib.request
from crt6d.client import GrpcClient
http, grpc_target = sys.argv[1], sys.argv[2]
assert urllib.request.urlopen(http + "/readyz", timeout=5).status == 200
with GrpcClient(grpc_target) as c:
    assert c.ready(), "grpc.health.v1 Check: not SERVING"
    print("gRPC health: SERVING; objects:", [o.obj_id for o in c.list_objects().objects])
PY

for server in "$HTTP" "grpc://$GRPC"; do
    say "check: crt6d predict --sample --server $server"
    out=$("${CRT6D[@]}" predict --server "$server" --sample --json --out "$WORK/overlay.png") \
        || die "crt6d predict over $server"
    "$CLIENT_PY" - "$out" <<'PY' || die "crt6d predict over $server: unexpected output"
import json, sys
d = json.loads(sys.argv[1])
poses = d.get("poses") or d.get("results") or (d if isinstance(d, list) else [])
assert poses, f"no poses in {sys.argv[1][:300]}"
print(f"{len(poses)} poses; first: {json.dumps(poses[0])[:160]}")
PY
    [ -s "$WORK/overlay.png" ] || die "no overlay written"
done

say "check: /metrics"
"$CLIENT_PY" - "$HTTP" <<'PY' || die "/metrics"
import re, sys, urllib.request
text = urllib.request.urlopen(sys.argv[1] + "/metrics", timeout=5).read().decode()
n = sum(float(v) for v in re.findall(r'^crt6d_requests_total\{[^}]*\} ([0-9.e+]+)$', text, re.M))
assert n >= 2, f"crt6d_requests_total = {n} after two predictions"
for name in ("crt6d_request_duration_seconds_bucket", "crt6d_batch_size_bucket", "crt6d_queue_depth"):
    assert name in text, name
print(f"crt6d_requests_total = {n:g}, {len(text.splitlines())} lines")
PY

say "check: the image's HEALTHCHECK"
if podman healthcheck run "$NAME" >"$WORK/hc.out" 2>&1; then
    echo "podman healthcheck run: exit 0 $(cat "$WORK/hc.out")"
else
    cat "$WORK/hc.out"; die "podman healthcheck run"
fi
HC_CMD=$(podman image inspect --format '{{index .Config.Healthcheck.Test 1}}' "$IMAGE")
podman exec "$NAME" sh -c "$HC_CMD" || die "HEALTHCHECK command in the container: exit $?"
echo "HEALTHCHECK command: exit 0"

say "check: SIGTERM drains and exits (podman stop -t $STOP_TIMEOUT)"
t0=$(now)
podman stop -t "$STOP_TIMEOUT" "$NAME" >/dev/null 2> >(quiet_systemd)
STOP_S=$(secs "$t0" "$(now)")
EXIT=$(podman inspect --format '{{.State.ExitCode}}' "$NAME")
podman logs "$NAME" 2>&1 | grep -E "signal received|drained|stopped" || true
[ "$EXIT" = 0 ] || die "exit code $EXIT after SIGTERM (137 = killed after the stop timeout)"
LOGS=$(podman logs "$NAME" 2>&1 || true)
grep -q "drained" <<<"$LOGS" || die "no 'drained' in the logs"
python3 -c "import sys; sys.exit(0 if float(sys.argv[1]) < float(sys.argv[2]) else 1)" "$STOP_S" "$STOP_TIMEOUT" \
    || die "stop took $STOP_S s (timeout $STOP_TIMEOUT s)"
echo "stopped in $STOP_S s, exit code 0"

# ------------------------------------------------------------------------------------ play kube
if [ "$COMPOSE" = 1 ]; then
    say "podman play kube deploy/k8s (ConfigMap + Deployment, device cpu, host network)"
    # The manifests as one file, adapted to podman 4.3 on a host without GPU or registry: the image and
    # device swapped, $(VAR) args expanded from the ConfigMap (podman does not), containerPorts dropped
    # (host network), the token secret as a hostPath (podman 4.3 mounts secret data still base64-encoded),
    # the optional TLS secrets left out.
    KUBE_YAML=$WORK/kube.yaml
    mkdir -p "$WORK/auth"
    TOKEN=smoke-$$-$RANDOM
    echo "$TOKEN" >"$WORK/auth/tokens"
    chmod 755 "$WORK/auth"; chmod 644 "$WORK/auth/tokens"
    "$CLIENT_PY" - "$REPO/deploy/k8s" "$IMAGE" "$WORK/auth" >"$KUBE_YAML" <<'PY' || die "kube manifests"
import pathlib, re, sys
import yaml
k8s, image, auth = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3]
docs = [d for f in ("configmap.yaml", "deployment.yaml") for d in yaml.safe_load_all((k8s / f).read_text()) if d]
cm = next(d for d in docs if d["kind"] == "ConfigMap")["data"]
cm["CRT6D_DEVICE"] = "cpu"
spec = next(d for d in docs if d["kind"] == "Deployment")["spec"]["template"]["spec"]
c = spec["containers"][0]
c["image"] = image
c["resources"] = {"limits": {"memory": c["resources"]["limits"]["memory"]}}
if c.get("args"):
    c["args"] = [re.sub(r"\$\(([A-Z0-9_]+)\)", lambda m: cm.get(m.group(1), m.group(0)), a) for a in c["args"]]
for e in c.get("env", []):
    if e.get("name") == "CRT6D_DEVICE":
        e["value"] = "cpu"
c.pop("ports", None)
volumes = []
for v in spec.get("volumes", []):
    sec = v.get("secret")
    if sec and sec.get("optional"):
        continue
    if sec:
        v = {"name": v["name"], "hostPath": {"path": auth, "type": "Directory"}}
    volumes.append(v)
spec["volumes"] = volumes
names = {v["name"] for v in volumes}
c["volumeMounts"] = [m for m in c.get("volumeMounts", []) if m["name"] in names]
print(yaml.safe_dump_all(docs))
PY
    t0=$(now)
    "${PODMAN[@]}" play kube --network host "$KUBE_YAML" >"$WORK/kube.log" 2>&1 \
        || { grep -v systemd "$WORK/kube.log"; die "podman play kube"; }
    wait_ready || { podman pod logs "$(podman pod ps -q | head -1)" 2>&1 | tail -20; die "play kube: not ready"; }
    echo "play kube: ready after $(secs "$t0" "$(now)") s"
    "${CRT6D[@]}" predict --server "grpc://$GRPC" --sample --token "$TOKEN" >/dev/null || die "play kube: predict (gRPC)"
    "${CRT6D[@]}" predict --server "$HTTP" --sample --token "$TOKEN" >/dev/null || die "play kube: predict (REST)"
    if "${CRT6D[@]}" predict --server "$HTTP" --sample --retries 1 >/dev/null 2>&1; then
        die "play kube: a call without the token was accepted"
    fi
    echo "play kube: predict with the token ok (REST, gRPC), without it refused"
    podman play kube --down "$KUBE_YAML" >/dev/null 2>&1 || die "play kube --down"
    KUBE_YAML=""
    echo "play kube: down"

    say "compose: deploy/docker-compose.yml service-cpu + prometheus (scripts/compose_podman.py, host network)"
    # the project: the deploy folder (working tree or REF) with the secrets the compose file expects next
    # to it (a token, a certificate from a throwaway CA); the images: the one built above and $PROM_IMAGE
    PROJ=$WORK/compose
    CA_DIR=$WORK/compose-ca
    mkdir -p "$PROJ" "$CA_DIR"
    if [ -n "$REF" ]; then
        git -C "$REPO" archive "$REF:deploy" | tar -C "$PROJ" -xf -
    else
        tar -C "$REPO/deploy" --exclude=./secrets -cf - . | tar -C "$PROJ" -xf -
    fi
    mkdir -p "$PROJ/secrets"
    {
        openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 2 -subj "/CN=crt6d smoke CA" \
            -keyout "$CA_DIR/ca.key" -out "$CA_DIR/ca.pem"
        openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=service" \
            -keyout "$PROJ/secrets/server.key" -out "$CA_DIR/server.csr"
        printf 'subjectAltName=DNS:service,DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n' >"$CA_DIR/ext"
        openssl x509 -req -in "$CA_DIR/server.csr" -CA "$CA_DIR/ca.pem" -CAkey "$CA_DIR/ca.key" -CAcreateserial \
            -days 2 -extfile "$CA_DIR/ext" -out "$PROJ/secrets/server.pem"
    } >"$WORK/openssl.log" 2>&1 || { cat "$WORK/openssl.log"; die "compose: openssl (TLS certificate)"; }
    echo "$TOKEN" >"$PROJ/secrets/tokens.txt"
    chmod 755 "$PROJ/secrets"; chmod 644 "$PROJ/secrets"/*  # read through bind mounts by the image's user
    "$CLIENT_PY" "$REPO/scripts/compose_podman.py" "$PROJ/docker-compose.yml" service-cpu prometheus \
        --project "crt6d-smoke-$$" --out "$WORK/compose-args" --image "service-cpu=$IMAGE" \
        --image "prometheus=$PROM_IMAGE" >"$WORK/compose-names" || die "compose_podman.py"
    mapfile -t vols <"$WORK/compose-args/volumes"
    VOLUMES+=("${vols[@]}")
    declare -A CNAME=()
    t0=$(now)
    while read -r svc cname; do
        mapfile -d '' run_args <"$WORK/compose-args/$svc.args"
        CONTAINERS+=("$cname")
        CNAME[$svc]=$cname
        "${PODMAN[@]}" run "${run_args[@]}" </dev/null >/dev/null 2> >(quiet_systemd) || die "compose: podman run $svc"
        echo "compose: $svc -> container $cname"
    done <"$WORK/compose-names"
    wait_ready "https://127.0.0.1:8080" "$CA_DIR/ca.pem" \
        || { podman logs "${CNAME[service-cpu]}" 2>&1 | tail -30; die "compose: service-cpu not ready over TLS"; }
    echo "compose: service-cpu ready over TLS after $(secs "$t0" "$(now)") s"
    "${CRT6D[@]}" predict --server https://127.0.0.1:8080 --ca "$CA_DIR/ca.pem" --token "$TOKEN" --sample >/dev/null \
        || die "compose: predict (REST, TLS, token)"
    "${CRT6D[@]}" predict --server grpcs://localhost:50051 --ca "$CA_DIR/ca.pem" --token "$TOKEN" --sample >/dev/null \
        || die "compose: predict (gRPC, TLS, token)"
    echo "compose: predict over https:// and grpcs:// with the token ok"
    "$CLIENT_PY" - http://127.0.0.1:9090 <<'PY' || { podman logs "${CNAME[prometheus]}" 2>&1 | tail -20; die "compose: Prometheus"; }
import json, sys, time, urllib.parse, urllib.request

base = sys.argv[1]


def api(path, **params):
    with urllib.request.urlopen(base + path + ("?" + urllib.parse.urlencode(params) if params else ""), timeout=5) as r:
        d = json.load(r)
    assert d["status"] == "success", d
    return d["data"]


def value(expr):
    res = api("/api/v1/query", query=expr)["result"]
    return float(res[0]["value"][1]) if len(res) == 1 else None


def wait(what, probe, timeout):
    deadline, last = time.time() + timeout, None
    while time.time() < deadline:
        try:
            last = probe()
            if last:
                return last
        except (OSError, ValueError, KeyError) as e:  # not up yet
            last = e
        time.sleep(1)
    sys.exit(f"{what}: not within {timeout} s (last: {last!r})")


wait('up{job="crt6d"} == 1', lambda: value('up{job="crt6d"}') == 1, 120)
target = next(t for t in api("/api/v1/targets")["activeTargets"] if t["labels"]["job"] == "crt6d")
print(f'prometheus: up{{job="crt6d"}} = 1 ({target["scrapeUrl"]}, health {target["health"]})')
n = wait("both predictions in crt6d_requests_total",
         lambda: (value('sum(crt6d_requests_total{job="crt6d"})') or 0) >= 2 and value('sum(crt6d_requests_total{job="crt6d"})'), 60)
print(f"prometheus: sum(crt6d_requests_total) = {n:g}")


def rules_ok():
    rules = [r for g in api("/api/v1/rules")["groups"] for r in g["rules"]]
    return rules if rules and all(r["health"] == "ok" and not r["lastEvaluation"].startswith("0001") for r in rules) else None


rules = wait("every rule evaluated with health ok", rules_ok, 90)
print(f"prometheus: {len(rules)} rules of rules.yml evaluated, health ok")
PY
    podman healthcheck run "${CNAME[service-cpu]}" >"$WORK/hc.out" 2>&1 \
        || { cat "$WORK/hc.out"; die "compose: the compose file's healthcheck"; }
    echo "compose: the compose file's healthcheck (https /readyz): exit 0"
    podman stop -t "$STOP_TIMEOUT" "${CNAME[service-cpu]}" "${CNAME[prometheus]}" >/dev/null 2> >(quiet_systemd)
    EXIT=$(podman inspect --format '{{.State.ExitCode}}' "${CNAME[service-cpu]}")
    [ "$EXIT" = 0 ] || die "compose: service-cpu exit code $EXIT after SIGTERM"
    echo "compose: down (service-cpu exit code 0)"
    COMPOSE_UP=1
fi

say "summary"
echo "image $IMAGE ($BASE_IMAGE, offline wheelhouse): $SIZE_H"
echo "build time: $BUILD_S s; time to ready: $READY_S s; SIGTERM -> exit: $STOP_S s"
if [ "${COMPOSE_UP:-0}" = 1 ]; then
    echo "compose: Prometheus ($PROM_IMAGE) scrapes service-cpu over TLS: up{job=\"crt6d\"} = 1"
fi
