# Scale on the batcher's queue depth (the service's own saturation signal) and on CPU (decode + crops
# run on the CPU). crt6d_queue_depth as a Pods metric needs a custom-metrics adapter such as
# prometheus-adapter exposing it; without one the HPA still acts on CPU (and will not scale down while
# a metric is missing).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: crt6d
  labels:
    app.kubernetes.io/name: crt6d
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: crt6d
  minReplicas: 1
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: crt6d_queue_depth
        target:
          type: AverageValue
          averageValue: "64"
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 75
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - {type: Pods, value: 2, periodSeconds: 60}
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - {type: Pods, value: 1, periodSeconds: 120}
