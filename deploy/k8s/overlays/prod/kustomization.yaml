# dtpro on a real cluster: namespace dtpro, 3 to 10 server replicas on CPU, Redis on a 10 GiB volume,
# an Ingress (ingress-nginx) in front, the image from your registry.
#
#   cp deploy/k8s/overlays/prod/api-keys.env.example deploy/k8s/overlays/prod/api-keys.env   # real keys
#   $EDITOR deploy/k8s/overlays/prod/kustomization.yaml     # images: your registry and tag
#   $EDITOR deploy/k8s/overlays/prod/ingress.yaml           # your host name (and TLS)
#   kubectl apply -k deploy/k8s/overlays/prod
#
# Secure by default, as docker/compose.yaml: without api-keys.env (git-ignored) this does not render.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: dtpro
resources:
  - namespace.yaml
  - ../../base
  - ingress.yaml
images:
  # placeholder: where `docker push` put the image that docker/build.sh built (dtpro-serve)
  - name: dtpro-serve
    newName: registry.example.com/dtpro/dtpro-serve
    newTag: "0.1.0"
replicas:
  - name: dtpro-server
    count: 3
secretGenerator:
  - name: dtpro-api-keys
    envs:
      - api-keys.env
    type: Opaque
generatorOptions:
  # a fixed name: after changing a key, `kubectl -n dtpro rollout restart deployment/dtpro-server`
  disableNameSuffixHash: true
patches:
  - path: patches.yaml
