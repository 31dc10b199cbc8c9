# The dtpro policy server on Kubernetes: what every overlay shares (docs/deployment.md, "Kubernetes").
#
#   kubectl apply -k deploy/k8s/overlays/dev     # or overlays/prod; the base alone has no namespace and no Secret
#
# The server Deployment (DTPRO_STORE=redis: any replica serves any step), its Service, a CPU
# HorizontalPodAutoscaler and a PodDisruptionBudget; Redis as a one-pod StatefulSet with its append-only
# file on a PersistentVolumeClaim and a headless Service; NetworkPolicies (ingress controller -> server,
# server -> Redis, nothing else in). The API keys Secret (dtpro-api-keys, key DTPRO_API_KEYS) is made
# by each overlay from its git-ignored api-keys.env. tests/test_k8s.py renders the overlays and checks
# every object against the Kubernetes 1.32 schemas and against each other.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - server-configmap.yaml
  - server-deployment.yaml
  - server-service.yaml
  - server-hpa.yaml
  - server-pdb.yaml
  - redis-service.yaml
  - redis-statefulset.yaml
  - networkpolicies.yaml
