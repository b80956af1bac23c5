# assistlab in production: PostgreSQL, a one-shot migration, the app (several uvicorn
# processes), one trainer and nginx in front. docs/operations.md explains every part.
#
#   cp deploy/env.example deploy/env       # then set every secret in it
#   mkdir -p deploy/certs                  # fullchain.pem and privkey.pem for nginx
#   docker compose up -d --build
#
# tests/deploy/test_compose.py checks this file against the Compose Specification's
# schema, every `assistlab` command against the real CLI, and every variable against
# docs/settings.md.

# What the app, the migration job and the trainer share: one image, built here.
x-assistlab: &assistlab
  build: .
  image: assistlab:latest
  env_file: deploy/env # secrets and settings: deploy/env.example lists every variable

services:
  postgres:
    image: postgres:16.6-bookworm
    # each app process may hold up to 80 connections at peak (two pools of 10 + 30
    # overflow, server/db.py): 4 processes, the trainer and headroom exceed the default 100
    command: ["postgres", "-c", "max_connections=400"]
    env_file: deploy/env # POSTGRES_USER, POSTGRES_PASSWORD, POSTGRES_DB
    volumes:
      - pgdata:/var/lib/postgresql/data
    networks: [back]
    restart: unless-stopped
    stop_grace_period: 60s # a clean shutdown checkpoints instead of recovering at start
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -q -U \"$$POSTGRES_USER\" -d \"$$POSTGRES_DB\""]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 30s

  # Applies the migrations once, before any app process starts (the app's own
  # `serve` would do it too, but one job avoids N processes racing for it at start).
  migrate:
    <<: *assistlab
    command: ["assistlab", "db", "upgrade"]
    environment:
      ASSISTLAB_ENV: production
    networks: [back]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  app:
    <<: *assistlab
    command: ["assistlab", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "4"]
    environment:
      ASSISTLAB_ENV: production
      ASSISTLAB_HOST: 0.0.0.0
      ASSISTLAB_TRAINER: "off" # the trainer service fits; app processes only serve
      # uvicorn honours X-Forwarded-For/-Proto only from these addresses. "*" is safe
      # here because the app publishes no port: only nginx, on the `front` network,
      # can reach it (docs/operations.md, "Behind the proxy").
      FORWARDED_ALLOW_IPS: "*"
    volumes:
      - ./deploy/studies:/srv/studies:ro
    networks: [front, back]
    restart: unless-stopped
    stop_grace_period: 30s # open game sockets close and the keypress writer flushes
    depends_on:
      migrate:
        condition: service_completed_successfully
      postgres:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s

  # One trainer for all app processes (a lease in the database would also stop a
  # second one from fitting at the same time).
  trainer:
    <<: *assistlab
    command: ["assistlab", "trainer"]
    environment:
      ASSISTLAB_ENV: production
    volumes:
      - ./deploy/studies:/srv/studies:ro
    networks: [back]
    restart: unless-stopped
    stop_grace_period: 60s # SIGTERM lets a running fit end
    depends_on:
      app: # the app stores the study at its first start; the trainer needs it there
        condition: service_healthy
    healthcheck: # the trainer's settings reach its database
      test: ["CMD", "assistlab", "db", "current"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 20s

  proxy:
    image: nginx:1.27.3-alpine
    ports:
      - "80:80"
      - "443:443"
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/nginx.conf:ro
      - ./deploy/certs:/etc/nginx/certs:ro
    networks: [front]
    restart: unless-stopped
    depends_on:
      app:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1/nginx-health"]
      interval: 10s
      timeout: 5s
      retries: 3

networks:
  front: {}
  back: {}

volumes:
  pgdata: {}
