# The server's non-secret settings, as DTPRO_* environment variables (serving/settings.py; every key
# must be a ServerSettings field: tests/test_k8s.py checks it). The API keys come from the Secret.
apiVersion: v1
kind: ConfigMap
metadata:
  name: dtpro-server-config
  labels:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: server
data:
  DTPRO_HOST: "0.0.0.0"
  DTPRO_PORT: "8000"
  # replicas share their episodes through Redis: any replica serves any step, a lost pod loses none
  DTPRO_STORE: redis
  # the headless Service of the Redis StatefulSet (redis-service.yaml), in the same namespace
  DTPRO_REDIS_URL: redis://dtpro-redis:6379/0
  DTPRO_REDIS_PREFIX: dtpro
  # the cap and the TTL are enforced in Redis for all replicas: every replica gets the same values
  DTPRO_MAX_EPISODES: "1024"
  DTPRO_EPISODE_TTL_S: "600"
  # onnxruntime's thread pool: as many threads as the container's CPU limit
  DTPRO_WORKER_THREADS: "2"
  DTPRO_LOG_LEVEL: warning
