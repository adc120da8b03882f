apiVersion: v1
kind: Namespace
metadata:
  name: att
  labels:
    # the pods need nothing beyond the restricted Pod Security Standard
    pod-security.kubernetes.io/enforce: restricted
