apiVersion: apps/v1
kind: Deployment
metadata:
  name: dtpro-server
spec:
  template:
    spec:
      containers:
        - name: server
          volumeMounts:
            - name: models
              mountPath: /opt/dtpro/models
              readOnly: true
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: dtpro-models
            readOnly: true
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: dtpro-server-config
data:
  DTPRO_MODELS_DIR: /opt/dtpro/models
  # the bundle served when a request names none: one of the folders on the volume
  DTPRO_DEFAULT_MODEL: maze2d-umaze-dense
