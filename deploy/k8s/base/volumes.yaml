# What is stateful (README "Scaling out"): att-cache holds the checkpoint, the bundles and the bootstrap cache
# (written by the bootstrap Job and by bundle promotion, read by embedding, policy, scoring, router);
# att-episodes holds the gateway's append-only episode store (every gateway replica appends to it).
# ReadWriteMany so pods on several nodes share them (an NFS / CephFS / EFS class); single-gpu makes them RWO.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: att-cache
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 50Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: att-episodes
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 20Gi
