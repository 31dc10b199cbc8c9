# A voluntary disruption (node drain, upgrade) takes at most one server pod at a time.
# maxUnavailable, not minAvailable: with one replica (overlays/dev) a drain can still proceed.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: dtpro-server
  labels:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: server
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: dtpro
      app.kubernetes.io/component: server
