# router: the router MLP; orchestrates Think (CPU). Image and command as in docker-compose.yml (router.Dockerfile's `att serve router`).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router
  labels:
    app.kubernetes.io/name: router
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: router
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: router
        app.kubernetes.io/part-of: att
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: router
          image: att-router
          imagePullPolicy: Always
          args:
            - --server-host=0.0.0.0
            - --server-port=50054
            - --server-metrics-port=9104
            - --server-health-port=8081
            - --server-tls-dir=/run/att/tls
            - --server-auth-tokens=/run/att/tokens/tokens.json
            - --scoring-target=dns:///scoring:50053
            - --no-score-in-process
            - --embedding-target=dns:///embedding:50052
          envFrom:
            - configMapRef:
                name: att-config
          env:
            - name: ATT_SERVICE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: att-service-token
                  key: token
          ports:
            - name: grpc
              containerPort: 50054
            - name: metrics
              containerPort: 9104
            - name: health
              containerPort: 8081
          # the kubelet's gRPC probes speak no TLS: they ask the plaintext health-only port (--server-health-port),
          # which shares the API port's health state (NOT_SERVING until the model or bundle is loaded)
          startupProbe:
            grpc:
              port: 8081
            periodSeconds: 5
            failureThreshold: 24
          readinessProbe:
            grpc:
              port: 8081
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 8081
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          resources:
            requests:
              cpu: "500m"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: cache
              mountPath: /var/cache/att
            - name: tmp
              mountPath: /tmp
            - name: tls
              mountPath: /run/att/tls
              readOnly: true
            - name: tokens
              mountPath: /run/att/tokens
              readOnly: true
      volumes:
        - name: cache
          persistentVolumeClaim:
            claimName: att-cache
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
        - name: tls
          secret:
            secretName: att-tls
            defaultMode: 0440
        - name: tokens
          secret:
            secretName: att-tokens
            defaultMode: 0440
---
apiVersion: v1
kind: Service
metadata:
  name: router
  labels:
    app.kubernetes.io/name: router
spec:
  # headless: its DNS name resolves to every ready pod, which the callers' dns:/// channels balance over
  # (round_robin) and re-resolve when a server's max_connection_age closes a connection
  clusterIP: None
  selector:
    app.kubernetes.io/name: router
  ports:
    - name: grpc
      port: 50054
      targetPort: grpc
    - name: metrics
      port: 9104
      targetPort: metrics
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: router
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: router
