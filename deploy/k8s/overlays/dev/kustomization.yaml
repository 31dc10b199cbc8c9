# dtpro on a laptop cluster (kind, minikube): namespace dtpro-dev, one server replica (the HPA may add
# one), the same Redis store as prod on a small volume, the locally built image (kind load).
#
#   cp deploy/k8s/overlays/dev/api-keys.env.example deploy/k8s/overlays/dev/api-keys.env   # then a real key
#   kubectl apply -k deploy/k8s/overlays/dev
#
# Secure by default, as docker/compose.yaml: without api-keys.env (git-ignored) this does not render.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: dtpro-dev
resources:
  - namespace.yaml
  - ../../base
replicas:
  - name: dtpro-server
    count: 1
secretGenerator:
  - name: dtpro-api-keys
    envs:
      - api-keys.env
    type: Opaque
generatorOptions:
  # a fixed name: after changing a key, `kubectl -n dtpro-dev rollout restart deployment/dtpro-server`
  disableNameSuffixHash: true
patches:
  - path: patches.yaml
