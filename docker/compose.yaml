# A Tessera render farm: Redis (AOF, on a volume), one API, N workers.
#   docker compose -f docker/compose.yaml up -d                    # 2 workers (deploy.replicas)
#   docker compose -f docker/compose.yaml up -d --scale worker=8   # more workers on this box
# Workers on other machines need only the broker URL:
#   tessera worker --broker redis://<this host>:6379/0 --workers <cores>
# (publish Redis' port for that, and protect it: requirepass + redis://:PASSWORD@host:6379/0)
name: tessera

services:
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--save", ""]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: tessera:latest
    command: ["serve", "--workers", "0", "--broker", "redis://redis:6379/0", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      TESSERA_BROKER_WAIT: "30"
      # TESSERA_API_TOKEN: change-me
    ports:
      - "8000:8000"
    volumes:
      - api-data:/data          # final images live here
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  worker:
    image: tessera:latest
    command: ["worker", "--broker", "redis://redis:6379/0", "--workers", "1"]
    environment:
      TESSERA_BROKER_WAIT: "30"
    healthcheck:
      disable: true             # a worker serves no HTTP; the image's /healthz check is for the API
    depends_on:
      redis:
        condition: service_healthy
      api:
        condition: service_started
    deploy:
      replicas: 2
    restart: unless-stopped

volumes:
  redis-data:
  api-data:
