# Everything on one node with one GPU: the shared topology (one backbone per GPU). The embedding pods also serve
# att.v1.Policy from the same model (--serve-policy: one vision pass per observation), and the `policy` Service
# points at them, so the gateway's --policy-target stays policy:50055 and the API keeps four services. The other
# pods must run on the embedding pod's node; the volumes are ReadWriteOnce.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - target: {kind: Deployment, name: embedding}
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: --serve-policy
      - op: add
        path: /spec/template/spec/containers/0/resources/limits/nvidia.com~1gpu
        value: 1
  - target: {kind: Deployment, name: policy}
    patch: |-
      $patch: delete
      apiVersion: apps/v1
      kind: Deployment
      metadata:
        name: policy
  - target: {kind: PodDisruptionBudget, name: policy}
    patch: |-
      $patch: delete
      apiVersion: policy/v1
      kind: PodDisruptionBudget
      metadata:
        name: policy
  - target: {kind: Deployment, name: gateway}
    patch: |-
      - op: test
        path: /spec/template/spec/containers/0/args/9
        value: --policy-target=dns:///policy:50055
      - op: replace
        path: /spec/template/spec/containers/0/args/9
        value: --policy-target=dns:///embedding:50052
  # the policy Service answers from the embedding pods (not headless: a headless Service maps no ports); no metrics
  # port (they are scraped as embedding)
  - target: {kind: Service, name: policy}
    patch: |-
      - op: remove
        path: /spec/clusterIP
      - op: replace
        path: /spec/selector
        value: {app.kubernetes.io/name: embedding}
      - op: replace
        path: /spec/ports
        value: [{name: grpc, port: 50055, targetPort: grpc}]
  - target: {kind: Deployment, name: "scoring|router|gateway"}
    patch: |-
      - op: add
        path: /spec/template/spec/affinity
        value:
          podAffinity:
            requiredDuringSchedulingIgnoredDuringExecution:
              - topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels: {app.kubernetes.io/name: embedding}
  - target: {kind: PersistentVolumeClaim}
    patch: |-
      - op: replace
        path: /spec/accessModes
        value: [ReadWriteOnce]
