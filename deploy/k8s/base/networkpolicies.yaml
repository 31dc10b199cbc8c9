# Who may connect to what (the cluster's CNI must enforce NetworkPolicy: Calico, Cilium, kind's kindnet
# >= v0.24, ...). kubelet probes and kubectl port-forward are not subject to these.
#
# Nothing in by default, for every pod of the namespace.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: dtpro-default-deny-ingress
  labels:
    app.kubernetes.io/name: dtpro
spec:
  podSelector: {}
  policyTypes: ["Ingress"]
---
# The server: only the ingress controller's pods, only on the HTTP port. Another ingress or load
# balancer: change the namespace and pod labels here in an overlay (overlays/*/kustomization.yaml).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: dtpro-server-ingress
  labels:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: server
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: dtpro
      app.kubernetes.io/component: server
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: ingress-nginx
          podSelector:
            matchLabels:
              app.kubernetes.io/name: ingress-nginx
      ports:
        - port: 8000
          protocol: TCP
---
# Redis: only the server pods of this namespace, only on the Redis port.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: dtpro-redis-ingress
  labels:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: redis
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: dtpro
      app.kubernetes.io/component: redis
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: dtpro
              app.kubernetes.io/component: server
      ports:
        - port: 6379
          protocol: TCP
