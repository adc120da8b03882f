# embedding: the frozen VLM backbone: Embed, EmbedText, Think (GPU). Image and command as in docker-compose.yml (embedding.Dockerfile's `att serve embedding`).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: embedding
  labels:
    app.kubernetes.io/name: embedding
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: embedding
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: embedding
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
        - name: embedding
          image: att-embedding
          imagePullPolicy: Always
          args:
            - --server-host=0.0.0.0
            - --server-port=50052
            - --server-metrics-port=9102
            - --server-health-port=8081
            - --server-tls-dir=/run/att/tls
            - --server-auth-tokens=/run/att/tokens/tokens.json
            - --backbone-device=cuda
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
              containerPort: 50052
            - name: metrics
              containerPort: 9102
            - name: health
              containerPort: 8081
          # the kubelet's gRPC probes speak no TLS: they ask the plaintext health-only port (--server-health-port),
          # which shares the API port's health state (NOT_SERVING until the model or bundle is loaded)
          startupProbe:
            grpc:
              port: 8081
            periodSeconds: 5
            failureThreshold: 60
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
              cpu: "2"
              memory: 8Gi
            limits:
              cpu: "4"
              memory: 16Gi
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
  name: embedding
  labels:
    app.kubernetes.io/name: embedding
spec:
  # headless: its DNS name resolves to every ready pod, which the callers' dns:/// channels balance over
  # (round_robin) and re-resolve when a server's max_connection_age closes a connection
  clusterIP: None
  selector:
    app.kubernetes.io/name: embedding
  ports:
    - name: grpc
      port: 50052
      targetPort: grpc
    - name: metrics
      port: 9102
      targetPort: metrics
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: embedding
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: embedding
