# Grafana datasource for docker-compose: the prometheus service on the compose network.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: att-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    jsonData:
      timeInterval: 5s
