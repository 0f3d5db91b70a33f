# CRT-6D Serve + Prometheus + Grafana.
#
#   GPU host (NVIDIA container toolkit):  docker compose -f deploy/docker-compose.yml --profile gpu up --build
#   CPU only:                             docker compose -f deploy/docker-compose.yml --profile cpu up --build
#     (with TORCH_INDEX_URL set to PyTorch's CPU wheel index, .../whl/cpu, the image gets the ~10x smaller
#     CPU-only torch; unset, PyPI's torch with its CUDA libraries, which runs on CPU too)
#
# REST http://localhost:8080 (OpenAPI at /docs), gRPC localhost:50051, Prometheus http://localhost:9090,
# Grafana http://localhost:3000 (admin / admin; dashboard "CRT-6D Serve" is provisioned).
# Both service variants answer as `service` on the compose network, the name Prometheus scrapes.
# Server settings: the CRT6D_* variables in `environment` below (every `crt6d serve` flag has one, see
# `crt6d serve --help`); a trained checkpoint: mount it and add CRT6D_CHECKPOINT: /models/<file>.safetensors.
# Security: the token file (one bearer token per line) and the TLS certificate come in as compose secrets
# (files next to this one, never committed): create ./secrets/tokens.txt, ./secrets/server.pem and
# ./secrets/server.key (and ./secrets/ca.pem for mutual TLS, with CRT6D_TLS_CLIENT_CA: /run/secrets/crt6d_client_ca).
# Clients then use https:// and grpcs:// with --ca and --token (or CRT6D_TOKEN). The health check stays
# open (/readyz needs no token).

name: crt6d

x-service: &service
  image: crt6d:${CRT6D_TAG:-latest}
  restart: unless-stopped
  ports:
    - "8080:8080"
    - "50051:50051"
  # SIGTERM drains: readiness off, in-flight requests finish within CRT6D_GRACE_S (10 s), then exit
  stop_signal: SIGTERM
  stop_grace_period: 20s
  command: ["crt6d", "serve"]
  environment:
    CRT6D_HOST: 0.0.0.0
    CRT6D_HTTP_PORT: "8080"
    CRT6D_GRPC_PORT: "50051"
    CRT6D_MAX_BATCH_SIZE: "16"
    CRT6D_MAX_DELAY_MS: "5"
    CRT6D_MAX_QUEUE: "256"
    CRT6D_GRACE_S: "10"
    CRT6D_AUTH_TOKEN_FILE: /run/secrets/crt6d_tokens
    CRT6D_TLS_CERT: /run/secrets/crt6d_tls_cert
    CRT6D_TLS_KEY: /run/secrets/crt6d_tls_key
  secrets: [crt6d_tokens, crt6d_tls_cert, crt6d_tls_key]
  tmpfs:
    - /tmp:size=256m
  healthcheck:
    test: ["CMD", "python", "-c", "import ssl, sys, urllib.request; sys.exit(0 if urllib.request.urlopen('https://127.0.0.1:8080/readyz', timeout=2, context=ssl._create_unverified_context()).status == 200 else 1)"]
    interval: 15s
    timeout: 3s
    start_period: 120s
    retries: 3

services:
  service:
    <<: *service
    profiles: ["gpu"]
    image: crt6d:${CRT6D_TAG:-gpu}
    build:
      context: ..
      dockerfile: Dockerfile
      args:
        BASE_IMAGE: nvidia/cuda:13.0.0-runtime-ubuntu24.04
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  service-cpu:
    <<: *service
    profiles: ["cpu"]
    image: crt6d:${CRT6D_TAG:-cpu}
    build:
      context: ..
      dockerfile: Dockerfile
      args:
        BASE_IMAGE: python:3.11-slim
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
    networks:
      default:
        aliases: [service]

  prometheus:
    image: prom/prometheus:v2.53.0
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
      - --web.enable-lifecycle
    ports:
      - "9090:9090"
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/rules.yml:/etc/prometheus/rules.yml:ro
      - prometheus-data:/prometheus

  grafana:
    image: grafana/grafana:11.1.0
    restart: unless-stopped
    depends_on: [prometheus]
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/crt6d.json
    ports:
      - "3000:3000"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana

secrets:
  crt6d_tokens:
    file: ./secrets/tokens.txt
  crt6d_tls_cert:
    file: ./secrets/server.pem
  crt6d_tls_key:
    file: ./secrets/server.key

volumes:
  prometheus-data:
  grafana-data:
