# The policy server: the serving image (docker/serve.Dockerfile, built by docker/build.sh), one uvicorn
# process per pod, the bundle baked into the image at /opt/dtpro/models (components/models-volume
# mounts a volume there instead).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dtpro-server
  labels:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: server
spec:
  # the HPA (server-hpa.yaml) owns the count from here; kubectl apply leaves its value alone as long as
  # this number is unchanged
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: dtpro
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dtpro
        app.kubernetes.io/component: server
    spec:
      # no Service environment variables: a Service named e.g. "dtpro" would inject DTPRO_PORT=tcp://...
      # and DTPRO_SERVICE_HOST into the pod, which pydantic-settings reads as the server's settings
      enableServiceLinks: false
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        # the image's user (docker/serve.Dockerfile: useradd --uid 10001); code and bundle stay root-owned
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: dtpro
              app.kubernetes.io/component: server
      containers:
        - name: server
          image: dtpro-serve:latest
          # kind load / a local build: use the node's copy; a registry tag (overlays/prod) is immutable
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          envFrom:
            - configMapRef:
                name: dtpro-server-config
          env:
            # comma-separated keys; /v1/* then needs 'Authorization: Bearer <key>' or 'X-API-Key: <key>'.
            # Without keys the server refuses to start on 0.0.0.0 (docs/deployment.md, "Secure by default").
            - name: DTPRO_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: dtpro-api-keys
                  key: DTPRO_API_KEYS
          # uvicorn answers only once the bundles are loaded and warmed, so /healthz is "started";
          # /readyz also needs Redis, and a Redis outage must take pods out of the Service, not restart them
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            # SIGTERM turns /readyz 503 and lets in-flight steps finish; the sleep first gives the endpoints
            # controller time to take this pod out of the Service
            preStop:
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        # the only writable path (the root filesystem is read-only); the server writes nothing there itself
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
