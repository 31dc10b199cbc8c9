# Optional: the policy bundles from a volume instead of the one baked into the image. Add to an overlay:
#
#   components:
#     - ../../components/models-volume
#
# It mounts the PersistentVolumeClaim dtpro-models (made by you, holding one folder per bundle, each with
# its manifest.json, as exported_models/) read-only over the image's models folder, /opt/dtpro/models
# (DTPRO_MODELS_DIR). With several replicas on several nodes the claim needs ReadOnlyMany or
# ReadWriteMany storage. Set DTPRO_DEFAULT_MODEL to a bundle that is on it.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: patches.yaml
