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
# The compose project: -p NAME / --project-name NAME, else COMPOSE_PROJECT_NAME, else compose.yaml's `name`.
project_name() {
  local name=${COMPOSE_PROJECT_NAME:-dtpro}
  while [ $# -gt 0 ]; do
    case $1 in
      -p|--project-name) name=${2:-$name}; shift ;;
      --project-name=*) name=${1#--project-name=} ;;
    esac
    shift
  done
  printf '%s' "$name"
}
# Is this an `up`? (the first argument that is not an option or an option's value)
is_up() {
  while [ $# -gt 0 ]; do
    case $1 in
      -p|--project-name|-f|--file|--profile|--env-file) shift ;;
      -*) ;;
      up) return 0 ;;
      *) return 1 ;;
    esac
    shift
  done
  return 1
}
# netavark before 1.9 (Debian 12 has 1.4) leaves the Linux bridge's MAC to the kernel, which takes the
# lowest MAC of the containers on it: when a replica restarts, the gateway's MAC can change under the
# other containers' ARP caches, and for up to about a minute nothing they send to the gateway arrives,
# the network's DNS (aardvark-dns) included. nginx's `-s reload` then stalls ~40 s and fails with
# "host not found in upstream". Setting the bridge's MAC explicitly (to the one it has) makes the
# kernel keep it, which is what netavark 1.9 does itself. Needs root (rootful podman) and `ip`.
pin_bridge_macs() {
  local net ifc ipcmd
  ipcmd=$(command -v ip || echo /usr/sbin/ip)
  for net in $(podman network ls --filter "label=io.podman.compose.project=$1" --format '{{.Name}}' 2>/dev/null); do
    ifc=$(podman network inspect "$net" --format '{{.NetworkInterface}}' 2>/dev/null) || continue
    [ -n "$ifc" ] && [ -e "/sys/class/net/$ifc/addr_assign_type" ] || continue
    [ "$(cat "/sys/class/net/$ifc/addr_assign_type")" = 3 ] && continue  # already set explicitly
    "$ipcmd" link set dev "$ifc" address "$(cat "/sys/class/net/$ifc/address")" 2>/dev/null ||
      echo "compose.sh: note: could not pin the MAC of bridge $ifc (network $net; needs root and ip):" \
           "with netavark < 1.9, reload nginx may stall about a minute after a replica restarts" >&2
  done
}
case ${DTPRO_COMPOSE:-} in
  "docker compose") exec docker compose -f docker/compose.yaml "$@" ;;
  podman-compose)
    pc=$(command -v podman-compose || true)
    if [ -z "$pc" ] && [ -x .venv/bin/podman-compose ]; then pc=.venv/bin/podman-compose; fi
    [ -n "$pc" ] || { echo "compose.sh: error: podman-compose is not installed (pip install podman-compose)" >&2; exit 2; }
    rc=0
    "$pc" -f docker/compose.yaml "$@" || rc=$?
    if [ "$rc" -eq 0 ] && is_up "$@"; then pin_bridge_macs "$(project_name "$@")"; fi
    exit "$rc" ;;
  *) echo "compose.sh: error: DTPRO_COMPOSE='${DTPRO_COMPOSE:-}' in $BUILD_ENV: expected 'docker compose' or podman-compose" >&2; exit 2 ;;
esac
