# Strategic-merge patches of the base, matched by kind and name.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dtpro-server
spec:
  minReplicas: 1
  maxReplicas: 2
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: dtpro-server-config
data:
  DTPRO_LOG_LEVEL: info
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dtpro-server
spec:
  template:
    spec:
      containers:
        - name: server
          resources:
            requests:
              cpu: 250m
              memory: 256Mi
