# dtpro behind a load balancer: Redis, 3 server replicas sharing it, nginx in front, and a client.
#
#   docker compose -f docker/compose.yaml up --build -d            # redis + 3 replicas + lb on :8000
#   docker compose -f docker/compose.yaml run --rm loadtest        # 10 episodes through the lb
#   docker compose -f docker/compose.yaml up -d --scale server=5   # then: restart lb (see nginx.conf)
#
# Relative paths are relative to this folder (docker/), hence the build context "..".
name: dtpro

services:
  redis:
    image: redis:7.2-alpine
    # append-only file, fsync every second: episodes survive a Redis restart too (at most ~1 s lost);
    # the memory limit with volatile-ttl eviction only drops keys that expire anyway (episodes)
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--save", "",
              "--maxmemory", "512mb", "--maxmemory-policy", "volatile-ttl"]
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
    image: dtpro-serve:latest
    environment:
      DTPRO_STORE: redis
      DTPRO_REDIS_URL: redis://redis:6379/0
      DTPRO_REDIS_PREFIX: dtpro
      # the cap and the TTL are enforced in Redis for all replicas: give every replica the same values
      DTPRO_MAX_EPISODES: "1024"
      DTPRO_EPISODE_TTL_S: "600"
      DTPRO_WORKER_THREADS: "2"
      DTPRO_LOG_LEVEL: warning
      # DTPRO_API_KEYS: "key1,key2"    # to require a key on /v1/*
    expose:
      - "8000"
    deploy:
      replicas: 3
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  lb:
    image: nginx:1.27-alpine
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8000:8000"
    depends_on:
      server:
        condition: service_healthy
    restart: unless-stopped

  # `dtpro drive` runs gymnasium episodes against the lb (the training image has the env and the
  # clients); `run --rm loadtest loadtest --url http://lb:8000` runs `dtpro loadtest` instead.
  # Only with `run` or `--profile loadtest`.
  loadtest:
    build:
      context: ..
      dockerfile: docker/train.Dockerfile
    image: dtpro-train:latest
    command: ["drive", "--url", "http://lb:8000", "--episodes", "10"]
    depends_on:
      lb:
        condition: service_started
    profiles: ["loadtest"]

volumes:
  redis-data:
