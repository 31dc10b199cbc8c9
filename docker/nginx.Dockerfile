# syntax=docker/dockerfile:1
# nginx for docker/compose.yaml where no image registry is reachable: Debian's nginx on the local
# Debian base image that docker/build.sh makes with debootstrap (DTPRO_BASE=local). With a registry,
# compose uses the public nginx:1.27-alpine instead (DTPRO_NGINX_IMAGE unset). Both read the
# config compose mounts at /etc/nginx/nginx.conf (docker/nginx.conf).
ARG BASE_IMAGE=localhost/dtpro-base:bookworm
FROM ${BASE_IMAGE}
# DL3008: Debian's stable release is the pin (a point release only takes security fixes)
# hadolint ignore=DL3008
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends nginx-light \
 && rm -rf /var/lib/apt/lists/* /etc/nginx/sites-enabled/*
EXPOSE 8000
CMD ["nginx", "-g", "daemon off;"]
