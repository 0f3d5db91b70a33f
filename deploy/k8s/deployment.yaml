# CRT-6D Serve on a GPU node. Readiness/liveness use the server's grpc.health.v1 service (native gRPC
# probes, Kubernetes >= 1.24); the startup probe covers loading the weights and the warm-up batch.
# Shutdown: preStop sleeps 5 s so endpoints drop the pod before SIGTERM; then the server drains for
# CRT6D_GRACE_S (10 s); terminationGracePeriodSeconds (20) = 5 + 10 + 5 s margin.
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
          args:
            - --host=0.0.0.0
            - --http-port=8080
            - --grpc-port=50051
            - --device=$(CRT6D_DEVICE)
            - --precision=$(CRT6D_PRECISION)
            - --max-batch-size=$(CRT6D_MAX_BATCH_SIZE)
            - --max-delay-ms=$(CRT6D_MAX_DELAY_MS)
            - --max-queue=$(CRT6D_MAX_QUEUE)
            - --max-image-bytes=$(CRT6D_MAX_IMAGE_BYTES)
            - --max-detections=$(CRT6D_MAX_DETECTIONS)
            - --grace-s=$(CRT6D_GRACE_S)
            - --log-level=$(CRT6D_LOG_LEVEL)
          envFrom:
            - configMapRef:
                name: crt6d-config
          env:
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
      volumes:
        - name: tmp
          emptyDir: {}
