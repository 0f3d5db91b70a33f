# Settings of `crt6d serve` as its own environment variables (CRT6D_<SETTING>; every flag has one, see
# crt6d serve --help); deployment.yaml loads them with envFrom. tests/test_deploy.py validates them with
# the server's settings model.
apiVersion: v1
kind: ConfigMap
metadata:
  name: crt6d-config
  labels:
    app.kubernetes.io/name: crt6d
    app.kubernetes.io/component: pose-service
data:
  CRT6D_DEVICE: "cuda"
  CRT6D_PRECISION: "auto"
  CRT6D_MAX_BATCH_SIZE: "32"
  CRT6D_MAX_DELAY_MS: "4"
  CRT6D_MAX_QUEUE: "512"
  CRT6D_MAX_IMAGE_BYTES: "16777216"
  CRT6D_MAX_DETECTIONS: "64"
  # SIGTERM drain budget; terminationGracePeriodSeconds = preStop sleep (5) + this + 5 s margin
  CRT6D_GRACE_S: "10"
  CRT6D_LOG_LEVEL: "info"
  # concurrency bounds: requests waiting for or in decoding, gRPC calls (streams included), REST estimates
  CRT6D_MAX_DECODE_QUEUE: "32"
  CRT6D_GRPC_MAX_CONCURRENT_RPCS: "64"
  CRT6D_HTTP_MAX_CONCURRENT_REQUESTS: "64"
