# The headless Service of the Redis StatefulSet: the name in DTPRO_REDIS_URL (server-configmap.yaml).
apiVersion: v1
kind: Service
metadata:
  name: dtpro-redis
  labels:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: redis
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
      protocol: TCP
