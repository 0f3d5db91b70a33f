# REST (8080, also /metrics) and gRPC (50051). gRPC keeps long-lived HTTP/2 connections, so a ClusterIP
# balances per connection, not per request: for many replicas put an L7 proxy (Envoy, Linkerd, Istio) in
# front, or let clients balance over the headless service below (grpc "dns:///crt6d-headless:50051"
# with round_robin).
apiVersion: v1
kind: Service
metadata:
  name: crt6d
  labels:
    app.kubernetes.io/name: crt6d
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: crt6d
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
      appProtocol: http
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
---
apiVersion: v1
kind: Service
metadata:
  name: crt6d-headless
  labels:
    app.kubernetes.io/name: crt6d
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: crt6d
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
