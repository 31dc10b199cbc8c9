# Scales the server on CPU (the step cost is onnxruntime's CPU time). Needs metrics-server in the cluster.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dtpro-server
  labels:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: dtpro-server
  minReplicas: 2
  maxReplicas: 6
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      # a pod that leaves loses no episode (they are in Redis), but scaling down slowly avoids flapping
      stabilizationWindowSeconds: 300
