# A fleet: embedding and policy as separate GPU Deployments (one GPU each, on GPU nodes), scoring and router on
# CPU nodes, three gateway replicas spread over nodes. The gateway balances Embed over the embedding pods and keeps
# each episode on the policy pod that served its first chunk (README "Scaling out"). Scale with
# `kubectl -n att scale deployment/policy --replicas N`: the headless Services' DNS names follow.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
replicas:
  - name: embedding
    count: 2
  - name: policy
    count: 2
  - name: gateway
    count: 3
patches:
  - target: {kind: Deployment, name: "embedding|policy"}
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/resources/limits/nvidia.com~1gpu
        value: 1
      - op: add
        path: /spec/template/spec/nodeSelector
        value: {nvidia.com/gpu.present: "true"}
      - op: add
        path: /spec/template/spec/tolerations
        value: [{key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}]
  - target: {kind: Deployment, name: "scoring|router|gateway"}
    patch: |-
      - op: add
        path: /spec/template/spec/affinity
        value:
          nodeAffinity:
            requiredDuringSchedulingIgnoredDuringExecution:
              nodeSelectorTerms:
                - matchExpressions:
                    - {key: nvidia.com/gpu.present, operator: DoesNotExist}
  - target: {kind: Deployment, name: gateway}
    patch: |-
      - op: add
        path: /spec/template/spec/topologySpreadConstraints
        value:
          - maxSkew: 1
            topologyKey: kubernetes.io/hostname
            whenUnsatisfiable: ScheduleAnyway
            labelSelector:
              matchLabels: {app.kubernetes.io/name: gateway}
  - target: {kind: PodDisruptionBudget, name: "embedding|policy"}
    patch: |-
      - op: remove
        path: /spec/maxUnavailable
      - op: add
        path: /spec/minAvailable
        value: 1
