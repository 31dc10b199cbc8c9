# dtpro behind a load balancer: Redis, 3 server replicas sharing it, nginx in front, and a client.
#
#   bash docker/build.sh                                  # the images (Docker or podman; see the script)
#   cp docker/.env.example docker/.env                    # then put real keys in it (git-ignored)
#   bash docker/compose.sh up -d                          # redis + 3 replicas + lb on :8000
#   bash docker/compose.sh --profile loadtest run --rm loadtest   # 10 episodes through the lb
#   bash docker/compose.sh up -d --scale server=5         # then: restart lb (see nginx.conf)
#
# docker/compose.sh runs `docker compose` or `podman-compose` on this file with what build.sh chose;
# plain `docker compose -f docker/compose.yaml ...` works too on a Docker host (every variable below
# defaults to the public images). Relative paths are relative to this folder (docker/), hence the
# build context "..".
#
# Secure by default: the replicas require API keys, from DTPRO_API_KEYS in docker/.env (compose's
# env file, or --env-file FILE) or the environment; without it compose refuses to start the stack.
name: dtpro

services:
  redis:
    # where no registry is reachable, docker/build.sh makes this image from Debian's redis-server
    image: ${DTPRO_REDIS_IMAGE:-redis:7.2-alpine}
    # append-only file, fsync every second: episodes survive a Redis restart too (at most ~1 s lost);
    # the memory limit with volatile-ttl eviction only drops keys that expire anyway (episodes).
    # Protected mode off: Redis is reachable only on the stack's network (no ports published).
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--save", "",
              "--maxmemory", "512mb", "--maxmemory-policy", "volatile-ttl", "--protected-mode", "no"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 2s
      retries: 10
    restart: unless-stopped

  server:
    build:
      context: ..
      dockerfile: docker/serve.Dockerfile
      args:
        PYTHON_IMAGE: ${DTPRO_PYTHON_IMAGE:-python:3.11-slim}
    image: ${DTPRO_SERVE_IMAGE:-dtpro-serve:latest}
    environment:
      DTPRO_STORE: redis
      DTPRO_REDIS_URL: redis://redis:6379/0
      DTPRO_REDIS_PREFIX: dtpro
      # the cap and the TTL are enforced in Redis for all replicas: give every replica the same values
      DTPRO_MAX_EPISODES: "1024"
      DTPRO_EPISODE_TTL_S: "600"
      DTPRO_WORKER_THREADS: "2"
      DTPRO_LOG_LEVEL: warning
      # /v1/* needs 'Authorization: Bearer <key>' or 'X-API-Key: <key>' (comma-separated keys)
      DTPRO_API_KEYS: ${DTPRO_API_KEYS:?set DTPRO_API_KEYS (comma-separated API keys) in docker/.env or the environment; see docker/.env.example}
    expose:
      - "8000"
    deploy:
      mode: replicated  # Docker's default; podman-compose honours replicas only when it is spelled out
      replicas: ${DTPRO_REPLICAS:-3}
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  lb:
    # where no registry is reachable, docker/build.sh makes this image from Debian's nginx
    image: ${DTPRO_NGINX_IMAGE:-nginx:1.27-alpine}
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      # DTPRO_LB_BIND=127.0.0.1 keeps the load balancer local
      - "${DTPRO_LB_BIND:-0.0.0.0}:${DTPRO_LB_PORT:-8000}:8000"
    depends_on:
      server:
        condition: service_healthy
    restart: unless-stopped

  # `dtpro drive` runs gymnasium episodes against the lb (the training image has the env and the
  # clients); `run --rm loadtest loadtest --url http://lb:8000` runs `dtpro loadtest` instead.
  # Only with `--profile loadtest` (podman-compose needs it for `run` too).
  loadtest:
    build:
      context: ..
      dockerfile: docker/train.Dockerfile
      args:
        PYTHON_IMAGE: ${DTPRO_PYTHON_IMAGE:-python:3.11-slim}
    image: ${DTPRO_TRAIN_IMAGE:-dtpro-train:latest}
    command: ["drive", "--url", "http://lb:8000", "--episodes", "10"]
    environment:
      DTPRO_API_KEY: ${DTPRO_CLIENT_API_KEY:-}   # one of DTPRO_API_KEYS (docker/.env)
    depends_on:
      lb:
        condition: service_started
    profiles: ["loadtest"]

volumes:
  redis-data:
