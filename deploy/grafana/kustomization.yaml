# The Grafana dashboard as a ConfigMap for Kubernetes, generated from dashboard.json itself (the file compose mounts),
# so there is one dashboard. Grafana's dashboard sidecar (kube-prometheus-stack) loads ConfigMaps labelled
# grafana_dashboard=1. Used by deploy/k8s/base.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
configMapGenerator:
  - name: att-grafana-dashboard
    files: [att.json=dashboard.json]
    options:
      disableNameSuffixHash: true
      labels:
        grafana_dashboard: "1"
