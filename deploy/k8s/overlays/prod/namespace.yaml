# Pod Security "restricted" is enforced: the server and Redis pods meet it (non-root, no privilege
# escalation, every capability dropped, RuntimeDefault seccomp).
apiVersion: v1
kind: Namespace
metadata:
  name: dtpro
  labels:
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
