# The way in: ingress-nginx (the NetworkPolicy dtpro-server-ingress admits its pods and nothing else).
# Replace the host; add tls with a certificate Secret (or cert-manager) for HTTPS.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: dtpro-server
  labels:
    app.kubernetes.io/name: dtpro
    app.kubernetes.io/component: server
  annotations:
    # WebSocket step streams (/v1/episodes/{id}/stream) stay open between steps
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-body-size: 64k
spec:
  ingressClassName: nginx
  rules:
    - host: dtpro.example.com
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: dtpro-server
                port:
                  name: http
