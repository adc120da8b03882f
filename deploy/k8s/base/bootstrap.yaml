# One-shot: builds the offline tiny SmolVLA and the bootstrap bundle into the att-cache volume unless ATT_BUNDLE names
# a bundle (docker-compose's `bootstrap` service). Until it has finished, the model pods fail their startup probes
# and are restarted, then come up on what it wrote.
apiVersion: batch/v1
kind: Job
metadata:
  name: att-bootstrap
spec:
  backoffLimit: 3
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: att-bootstrap
        app.kubernetes.io/part-of: att
    spec:
      restartPolicy: OnFailure
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: bootstrap
          image: att-embedding
          imagePullPolicy: Always
          command: ["python", "-m", "tools.bootstrap", "--unless-configured"]
          envFrom:
            - configMapRef:
                name: att-config
          resources:
            requests:
              cpu: "1"
              memory: 4Gi
            limits:
              cpu: "2"
              memory: 8Gi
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
      volumes:
        - name: cache
          persistentVolumeClaim:
            claimName: att-cache
        - name: tmp
          emptyDir:
            sizeLimit: 4Gi
