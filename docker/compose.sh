#!/usr/bin/env bash
# `docker compose` or `podman-compose` on docker/compose.yaml, with the engine and images that
# docker/build.sh chose (its DTPRO_BUILD_ENV file, default docker/.build.env). Arguments go to compose:
#
#   bash docker/compose.sh up -d
#   bash docker/compose.sh ps
#   bash docker/compose.sh down -v
#
# podman-compose is the PyPI package (in the dev extra: .venv/bin/podman-compose, or pip install
# podman-compose); `docker compose` is Docker's compose plugin.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD_ENV=${DTPRO_BUILD_ENV:-docker/.build.env}
[ -f "$BUILD_ENV" ] || { echo "compose.sh: error: $BUILD_ENV not found: run bash docker/build.sh first" >&2; exit 2; }
while IFS='=' read -r key value; do
  case $key in ''|'#'*) continue ;; esac
  # the environment wins over the build's choices (e.g. DTPRO_SERVE_IMAGE=registry/dtpro-serve:1.0)
  [ -n "${!key:-}" ] || export "$key=$value"
done < "$BUILD_ENV"
case ${DTPRO_COMPOSE:-} in
  "docker compose") exec docker compose -f docker/compose.yaml "$@" ;;
  podman-compose)
    pc=$(command -v podman-compose || true)
    if [ -z "$pc" ] && [ -x .venv/bin/podman-compose ]; then pc=.venv/bin/podman-compose; fi
    [ -n "$pc" ] || { echo "compose.sh: error: podman-compose is not installed (pip install podman-compose)" >&2; exit 2; }
    exec "$pc" -f docker/compose.yaml "$@" ;;
  *) echo "compose.sh: error: DTPRO_COMPOSE='${DTPRO_COMPOSE:-}' in $BUILD_ENV: expected 'docker compose' or podman-compose" >&2; exit 2 ;;
esac
