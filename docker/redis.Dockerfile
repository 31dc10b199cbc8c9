# syntax=docker/dockerfile:1
# Redis for docker/compose.yaml where no image registry is reachable: Debian's redis-server on the
# local Debian base image that docker/build.sh makes with debootstrap (DTPRO_BASE=local). With a
# registry, compose uses the public redis:7.2-alpine instead (DTPRO_REDIS_IMAGE unset); compose
# passes the same command line to both.
ARG BASE_IMAGE=localhost/dtpro-base:bookworm
FROM ${BASE_IMAGE}
# the user first, with a fixed uid (999, as in the public image), so that USER can name it by number.
# DL3008: Debian's stable release is the pin (a point release only takes security fixes)
# hadolint ignore=DL3008
RUN groupadd --system --gid 999 redis \
 && useradd --system --uid 999 --gid redis --home-dir /var/lib/redis --no-create-home --shell /usr/sbin/nologin redis \
 && apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends redis-server redis-tools \
 && rm -rf /var/lib/apt/lists/* \
 && mkdir /data && chown redis:redis /data
USER 999:999
WORKDIR /data
EXPOSE 6379
CMD ["redis-server", "--protected-mode", "no"]
