# The five att services for Kubernetes: docs/deployment.md ("Kubernetes") says how to use the overlays.
# The base is what both share: TLS and tokens from Secrets on every hop, non-root, read-only root
# filesystems, gRPC probes on each server's plaintext health-only port, the bundle/checkpoint and the episode store
# on PersistentVolumeClaims, a ServiceMonitor and the Grafana dashboard.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: att
labels:
  - pairs:
      app.kubernetes.io/part-of: att
    includeSelectors: false
resources:
  - namespace.yaml
  - config.yaml
  - volumes.yaml
  - bootstrap.yaml
  - embedding.yaml
  - policy.yaml
  - scoring.yaml
  - router.yaml
  - gateway.yaml
  - monitoring.yaml
  - ../../grafana
images:
  - name: att-embedding
    newTag: "0.1.0"
  - name: att-policy
    newTag: "0.1.0"
  - name: att-scoring
    newTag: "0.1.0"
  - name: att-router
    newTag: "0.1.0"
  - name: att-gateway
    newTag: "0.1.0"
