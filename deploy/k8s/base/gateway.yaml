# gateway: the robots' API: StartEpisode, Step, EndEpisode (CPU). Image and command as in docker-compose.yml (gateway.Dockerfile's `att serve gateway`).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gateway
  labels:
    app.kubernetes.io/name: gateway
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: gateway
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: gateway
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
        - name: gateway
          image: att-gateway
          imagePullPolicy: Always
          args:
            - --server-host=0.0.0.0
            - --server-port=50051
            - --server-metrics-port=9101
            - --server-health-port=8081
            - --server-tls-dir=/run/att/tls
            - --server-auth-tokens=/run/att/tokens/tokens.json
            - --embedding-target=dns:///embedding:50052
            - --scoring-target=dns:///scoring:50053
            - --router-target=dns:///router:50054
            - --policy-target=dns:///policy:50055
            - --episode-store=/var/lib/att/episodes
            - --replica-name=$(POD_NAME)
            # from the att-config ConfigMap (envFrom): the run-time monitor, off while ATT_MONITOR_BUNDLE is empty
            - --monitor-bundle=$(ATT_MONITOR_BUNDLE)
            - --on-alarm=$(ATT_ON_ALARM)
          envFrom:
            - configMapRef:
                name: att-config
          env:
            - name: ATT_SERVICE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: att-service-token
                  key: token
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9101
            - name: health
              containerPort: 8081
          # the kubelet's gRPC probes speak no TLS: they ask the plaintext health-only port (--server-health-port),
          # which shares the API port's health state (NOT_SERVING until the model or bundle is loaded)
          startupProbe:
            grpc:
              port: 8081
            periodSeconds: 5
            failureThreshold: 36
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
            - name: episodes
              mountPath: /var/lib/att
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
        - name: episodes
          persistentVolumeClaim:
            claimName: att-episodes
---
apiVersion: v1
kind: Service
metadata:
  name: gateway
  labels:
    app.kubernetes.io/name: gateway
spec:
  # ClientIP: a robot's reconnects (after the server's max_connection_age) reach the gateway replica that holds
  # its episodes; an episode's Step on another replica gets NOT_FOUND (README "Scaling out")
  sessionAffinity: ClientIP
  sessionAffinityConfig:
    clientIP:
      timeoutSeconds: 10800
  selector:
    app.kubernetes.io/name: gateway
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9101
      targetPort: metrics
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: gateway
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: gateway
