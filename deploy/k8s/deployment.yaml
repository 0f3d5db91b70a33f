# CRT-6D Serve on a GPU node. Readiness/liveness use the server's grpc.health.v1 service (native gRPC
# probes, Kubernetes >= 1.24); the startup probe covers loading the weights and the warm-up batch.
# Shutdown: preStop sleeps 5 s so endpoints drop the pod before SIGTERM; then the server drains for
# CRT6D_GRACE_S (10 s); terminationGracePeriodSeconds (20) = 5 + 10 + 5 s margin.
#
# Secrets (create them before applying; never commit them):
#   kubectl create secret generic crt6d-auth --from-file=tokens=./tokens.txt    # bearer tokens, one per line
#   kubectl create secret tls crt6d-tls --cert=server.pem --key=server.key      # optional, see below
#   kubectl create secret generic crt6d-client-ca --from-file=ca.pem=./ca.pem   # optional: mutual TLS
# The token file is required (CRT6D_AUTH_TOKEN_FILE): every call but /healthz, /readyz, /metrics and the gRPC
# health service needs "Authorization: Bearer <token>" (gRPC: authorization metadata).
# TLS: the kubelet's native gRPC probes speak plaintext, so with the probes below TLS is terminated in
# front of the pod (ingress / mesh). To serve TLS from the pod itself, uncomment the CRT6D_TLS_* variables and
# switch the probes to httpGet {path: /readyz, port: http, scheme: HTTPS} (the kubelet does not verify
# certificates; with CRT6D_TLS_CLIENT_CA, i.e. mutual TLS, use an exec probe that presents a client cert).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: crt6d
  labels:
    app.kubernetes.io/name: crt6d
    app.kubernetes.io/component: pose-service
spec:
  replicas: 1
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  selector:
    matchLabels:
      app.kubernetes.io/name: crt6d
  template:
    metadata:
      labels:
        app.kubernetes.io/name: crt6d
        app.kubernetes.io/component: pose-service
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 20
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: crt6d
          image: crt6d:gpu   # push the image built from ../../Dockerfile and set its registry path here
          imagePullPolicy: IfNotPresent
          command: ["crt6d", "serve"]
          # settings: every CRT6D_* variable is a `crt6d serve` setting (crt6d serve --help); the tunables
          # come from the ConfigMap, the ones this manifest depends on are set here
          envFrom:
            - configMapRef:
                name: crt6d-config
          env:
            - {name: CRT6D_HOST, value: 0.0.0.0}
            - {name: CRT6D_HTTP_PORT, value: "8080"}
            - {name: CRT6D_GRPC_PORT, value: "50051"}
            - {name: CRT6D_AUTH_TOKEN_FILE, value: /etc/crt6d/auth/tokens}
            # - {name: CRT6D_TLS_CERT, value: /etc/crt6d/tls/tls.crt}
            # - {name: CRT6D_TLS_KEY, value: /etc/crt6d/tls/tls.key}
            # - {name: CRT6D_TLS_CLIENT_CA, value: /etc/crt6d/client-ca/ca.pem}
            # the root filesystem is read-only: caches go to the /tmp emptyDir
            - {name: HOME, value: /tmp}
            - {name: XDG_CACHE_HOME, value: /tmp/.cache}
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
              nvidia.com/gpu: 1
            limits:
              memory: 8Gi
              nvidia.com/gpu: 1
          startupProbe:
            grpc: {port: 50051}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 60   # up to 5 minutes to load and warm up
          readinessProbe:
            grpc: {port: 50051}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 1
            successThreshold: 1
          livenessProbe:
            grpc: {port: 50051}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: auth
              mountPath: /etc/crt6d/auth
              readOnly: true
            - name: tls
              mountPath: /etc/crt6d/tls
              readOnly: true
            - name: client-ca
              mountPath: /etc/crt6d/client-ca
              readOnly: true
      volumes:
        # caches only: request bodies are held in memory (bounded by --max-image-bytes), never spooled here
        - name: tmp
          emptyDir: {sizeLimit: 1Gi}
        - name: auth
          secret: {secretName: crt6d-auth, defaultMode: 0440}
        - name: tls
          secret: {secretName: crt6d-tls, defaultMode: 0440, optional: true}
        - name: client-ca
          secret: {secretName: crt6d-client-ca, defaultMode: 0440, optional: true}
