# Grafana datasource provisioning: the compose Prometheus, with a fixed uid the dashboard refers to.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: crt6d-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s
