# clbvh behind an nginx load balancer. From this folder:
#   CLBVH_REPLICAS=3 docker compose up --build
# The balancer listens on ${CLBVH_PUBLISH} (default 127.0.0.1:8080). See README.md.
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
    expose:
      - "8000"
    deploy:
      replicas: ${CLBVH_REPLICAS:-2}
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
