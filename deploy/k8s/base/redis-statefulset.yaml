# Redis for the episode store: one pod, the append-only file fsynced every second on a PersistentVolumeClaim
# (episodes survive a Redis restart, at most ~1 s lost), the same command line as docker/compose.yaml.
# No password: the NetworkPolicy admits only the server pods (networkpolicies.yaml).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dtpro-redis
  labels:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: redis
spec:
  serviceName: dtpro-redis
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: dtpro
      app.kubernetes.io/component: redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dtpro
        app.kubernetes.io/component: redis
    spec:
      enableServiceLinks: false
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        # uid 999 is redis in the public image and in docker/redis.Dockerfile; fsGroup makes the volume writable
        runAsUser: 999
        runAsGroup: 999
        fsGroup: 999
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          # the image docker/compose.yaml uses; where no registry is reachable, docker/build.sh's dtpro-redis
          image: redis:7.2-alpine
          imagePullPolicy: IfNotPresent
          command: ["redis-server"]
          args: ["--appendonly", "yes", "--appendfsync", "everysec", "--save", "", "--dir", "/data",
                 "--maxmemory", "512mb", "--maxmemory-policy", "volatile-ttl", "--protected-mode", "no"]
          ports:
            - name: redis
              containerPort: 6379
              protocol: TCP
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
            timeoutSeconds: 2
          livenessProbe:
            exec:
              command: ["redis-cli", "ping"]
            initialDelaySeconds: 10
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              # maxmemory 512mb plus room for the AOF rewrite's fork
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: dtpro
          app.kubernetes.io/component: redis
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 1Gi
