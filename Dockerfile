# syntax=docker/dockerfile:1
#
# CRT-6D Serve: REST on :8080, gRPC on :50051, Prometheus metrics on :8080/metrics.
#
# GPU host (default; needs the NVIDIA container toolkit, run with --gpus all). PyPI torch wheels bring their
# own CUDA libraries (torch 2.15 from PyPI: CUDA 13, host driver >= 580); keep BASE_IMAGE's CUDA version at
# the wheel's (python -c "import torch; print(torch.version.cuda)"):
#   docker build -t crt6d:gpu .
#   docker run --gpus all -p 8080:8080 -p 50051:50051 crt6d:gpu
# Older driver (CUDA 12): add --build-arg BASE_IMAGE=nvidia/cuda:12.6.3-runtime-ubuntu24.04
#   --build-arg TORCH_INDEX_URL=<PyTorch's wheel index>/whl/cu126
#
# CPU variant (python:3.11-slim and PyTorch's CPU-only wheels, ~10x smaller than the CUDA wheels):
#   docker build -t crt6d:cpu \
#     --build-arg BASE_IMAGE=python:3.11-slim \
#     --build-arg TORCH_INDEX_URL=<PyTorch's wheel index>/whl/cpu .
# (<PyTorch's wheel index>: the index URL of PyTorch's own install instructions)
#
# Extra flags go after the image name: docker run ... crt6d:gpu crt6d serve --max-batch-size 32
# A trained checkpoint other than the bundled one: mount it and pass --checkpoint /models/x.safetensors.
# Release builds: --build-arg REQUIRE_BUNDLED_MODEL=1 fails the build when model/assets/default.safetensors
# is missing (without it the server falls back to a random-weight model and says so loudly).
#
# Offline build (no network inside the build): a wheelhouse folder in the build context replaces the
# package index, and a base image that already has python3 + venv, libglib2.0-0 and CA certificates skips
# apt-get. Fill the wheelhouse on a host with registry access, for the base image's Python (3.11 here):
#   pip download -d wheels/ --only-binary=:all: --python-version 3.11 --platform manylinux_2_28_x86_64 \
#     --platform manylinux2014_x86_64 pip setuptools wheel "torch>=2.2" ...   (scripts/docker_smoke.sh does it)
#   docker build -t crt6d:offline --network none --build-arg WHEELHOUSE=wheels/ \
#     --build-arg BASE_IMAGE=localhost/debian-base:bookworm .
# scripts/docker_smoke.sh builds it that way with podman (debootstrapped Debian base), runs it and checks it.
#
# scripts/validate_deploy.sh --venv runs this file's pip install lines in a clean virtualenv (no Docker needed).

ARG BASE_IMAGE=nvidia/cuda:13.0.0-runtime-ubuntu24.04

# ------------------------------------------------------------------------------------------ base
FROM ${BASE_IMAGE} AS base
ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH
# Python: the CUDA images have none (Ubuntu 24.04 -> python3.12), python:*-slim has one.
# libglib2.0-0 is needed by OpenCV's headless wheel. apt-get runs only for what the base image lacks
# (an offline build's base has it all: no network needed).
RUN set -eux; \
    need=""; \
    if ! command -v python3 >/dev/null; then \
        need="python3 python3-venv"; \
    elif ! python3 -m venv /tmp/venv-probe >/dev/null 2>&1; then \
        need="python3-venv"; \
    fi; \
    rm -rf /tmp/venv-probe; \
    ldconfig -p | grep -q 'libglib-2\.0\.so\.0' || need="$need libglib2.0-0"; \
    [ -s /etc/ssl/certs/ca-certificates.crt ] || need="$need ca-certificates"; \
    if [ -n "$need" ]; then \
        apt-get update; \
        apt-get install -y --no-install-recommends $need; \
        rm -rf /var/lib/apt/lists/*; \
    fi; \
    groupadd --system --gid 10001 crt6d; \
    useradd --system --uid 10001 --gid crt6d --home-dir /home/crt6d --create-home --shell /usr/sbin/nologin crt6d

# ----------------------------------------------------------------------------------------- build
FROM base AS build
# empty = torch from PyPI (CUDA wheels); PyTorch's CPU wheel index (.../whl/cpu) for the CPU variant
ARG TORCH_INDEX_URL=
ARG REQUIRE_BUNDLED_MODEL=0
# offline mode: a folder of the build context holding every wheel (empty = online, from the index);
# with it pip uses no index at all (TORCH_INDEX_URL is then ignored: the wheelhouse has the torch to use)
ARG WHEELHOUSE=
# online mode copies a placeholder (COPY needs a source); the build stage only, the runtime stage gets /opt/venv
COPY ${WHEELHOUSE:-pyproject.toml} /tmp/wheelhouse/
RUN set -eu; \
    if [ -n "$WHEELHOUSE" ]; then \
        ls /tmp/wheelhouse/*.whl >/dev/null || { echo "WHEELHOUSE=$WHEELHOUSE has no wheels" >&2; exit 1; }; \
        printf '[global]\nno-index = true\nfind-links = /tmp/wheelhouse\n' > /etc/pip.conf; \
        echo "offline build: pip uses $WHEELHOUSE only"; \
    fi
RUN python3 -m venv /opt/venv && pip install --upgrade pip setuptools wheel
# torch first, from the chosen index, so the project's install below finds it satisfied
RUN if [ -n "$TORCH_INDEX_URL" ]; then \
        pip install --index-url "$TORCH_INDEX_URL" torch torchvision; \
    fi
WORKDIR /src
COPY pyproject.toml README.md ./
COPY model/ model/
COPY service/ service/
COPY client/ client/
COPY proto/ proto/
# a regular (non-editable) install: the bundled checkpoint travels as package data of crt6d.model
RUN pip install ".[server]"
RUN set -eu; \
    python -c "import crt6d.service.main, crt6d.client, crt6d.proto.crt6d.v1.pose_service_pb2_grpc"; \
    if python -c "from crt6d.model.checkpoint import default_checkpoint_path as p; raise SystemExit(0 if p().exists() else 1)"; then \
        echo "bundled model: present"; \
    elif [ "$REQUIRE_BUNDLED_MODEL" = "1" ]; then \
        echo "bundled model missing (model/assets/default.safetensors)" >&2; exit 1; \
    else \
        echo "WARNING: no bundled model; the server will serve random weights unless --checkpoint is given" >&2; \
    fi

# --------------------------------------------------------------------------------------- runtime
FROM base AS runtime
COPY --from=build /opt/venv /opt/venv
USER crt6d:crt6d
WORKDIR /home/crt6d
EXPOSE 8080 50051
# ready = weights loaded + warm-up batch ran + not draining (the start period covers loading)
HEALTHCHECK --interval=15s --timeout=3s --start-period=120s --retries=3 \
    CMD python -c "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8080/readyz', timeout=2).status == 200 else 1)"
# SIGTERM drains (readiness off, in-flight work finishes within --grace-s); docker stop waits 10 s by default,
# so stop with: docker stop -t 20 <container>
STOPSIGNAL SIGTERM
CMD ["crt6d", "serve", "--host", "0.0.0.0", "--http-port", "8080", "--grpc-port", "50051"]
