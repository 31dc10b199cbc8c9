# The replicas behind one cluster address: round robin with no affinity, which the Redis store makes
# possible. An Ingress (overlays/prod/ingress.yaml) or kubectl port-forward reaches it.
apiVersion: v1
kind: Service
metadata:
  name: dtpro-server
  labels:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
