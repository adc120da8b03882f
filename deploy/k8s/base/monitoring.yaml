# Prometheus Operator: scrape every att Service's `metrics` port (the Prometheus must select this ServiceMonitor,
# e.g. kube-prometheus-stack's serviceMonitorSelector). The metrics ports are plain HTTP (docs/deployment.md):
# the NetworkPolicy below admits them from the monitoring namespace only.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: att
  labels:
    app.kubernetes.io/name: att
spec:
  selector:
    matchLabels:
      app.kubernetes.io/part-of: att
  namespaceSelector:
    matchNames: [att]
  endpoints:
    - port: metrics
      interval: 15s
      scrapeTimeout: 5s
      relabelings:
        - sourceLabels: [__meta_kubernetes_service_label_app_kubernetes_io_name]
          targetLabel: service
---
# Who may reach what: robots reach the gateway's gRPC port; the services reach each other; Prometheus (the
# monitoring namespace) reaches the metrics ports; the kubelet's probes are not subject to NetworkPolicy.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: att-internal
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/part-of: att
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/part-of: att
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - port: metrics
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: att-gateway-robots
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: gateway
  policyTypes: [Ingress]
  ingress:
    - ports:
        - port: grpc
