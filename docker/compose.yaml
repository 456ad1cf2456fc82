# clbvh behind an nginx load balancer. From this folder:
#   CLBVH_REPLICAS=3 docker compose up --build
# The balancer listens on ${CLBVH_PUBLISH} (default 127.0.0.1:8080). The replicas share
# one Redis (the response cache and the tree store); to use a Redis of your own, set
# CLBVH_REDIS_URL and add --scale redis=0. See README.md.
name: clbvh

services:
  clbvh:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: clbvh:latest
    environment:
      CLBVH_DEVICES: "${CLBVH_DEVICES:-all}"
      CLBVH_API_KEYS: "${CLBVH_API_KEYS:-}"
      CLBVH_MAX_BODY_BYTES: "${CLBVH_MAX_BODY_BYTES:-536870912}"
      CLBVH_MAX_TRIANGLES: "${CLBVH_MAX_TRIANGLES:-20000000}"
      CLBVH_QUEUE_SIZE: "${CLBVH_QUEUE_SIZE:-8}"
      CLBVH_RETRY_AFTER_SECONDS: "${CLBVH_RETRY_AFTER_SECONDS:-2}"
      CLBVH_LOG_LEVEL: "${CLBVH_LOG_LEVEL:-info}"
      CLBVH_REDIS_URL: "${CLBVH_REDIS_URL:-redis://redis:6379/0}"
      CLBVH_REDIS_TIMEOUT_SECONDS: "${CLBVH_REDIS_TIMEOUT_SECONDS:-0.5}"
      CLBVH_TREE_TTL_SECONDS: "${CLBVH_TREE_TTL_SECONDS:-3600}"
      CLBVH_WORKERS: "${CLBVH_WORKERS:-1}"
    expose:
      - "8000"
    depends_on:
      redis:
        condition: service_healthy
        # Not started (--scale redis=0) when CLBVH_REDIS_URL names a Redis of your own.
        required: false
    deploy:
      replicas: ${CLBVH_REPLICAS:-2}
    restart: unless-stopped

  # The shared cache and tree store: no persistence (a lost answer is built again, a lost
  # tree is a 404 for its refit), LRU eviction within maxmemory, below the memory limit.
  redis:
    image: redis:7-alpine
    command:
      - redis-server
      - --save
      - ""
      - --appendonly
      - "no"
      - --maxmemory
      - "${CLBVH_REDIS_MAXMEMORY:-1gb}"
      - --maxmemory-policy
      - allkeys-lru
    healthcheck:
      test:
        - CMD
        - redis-cli
        - ping
      interval: 5s
      timeout: 3s
      retries: 5
    deploy:
      resources:
        limits:
          memory: "${CLBVH_REDIS_MEMORY_LIMIT:-1280m}"
    restart: unless-stopped

  lb:
    image: nginx:1.27-alpine
    depends_on:
      clbvh:
        condition: service_healthy
    ports:
      - "${CLBVH_PUBLISH:-127.0.0.1:8080}:80"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    restart: unless-stopped
