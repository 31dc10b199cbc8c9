# Strategic-merge patches of the base, matched by kind and name.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dtpro-server
spec:
  minReplicas: 3
  maxReplicas: 10
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dtpro-redis
spec:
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
            storage: 10Gi
