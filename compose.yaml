# hemirad scaled out (README.md, "Scaling out"): PostgreSQL, one API node and two workers.
#   docker compose up --build        (or Debian's docker-compose)
#   curl -X POST -H 'Content-Type: model/gltf+json' --data-binary @scenes/cornell.gltf localhost:8080/v1/jobs
# The database is the only state: API nodes and workers can be added, removed or killed at any
# time. Set HEMIRAD_DB_PASSWORD in the environment (or an .env file) for anything but a trial.

x-hemirad: &hemirad
  build: .
  image: hemirad:latest
  restart: unless-stopped
  depends_on:
    postgres:
      condition: service_healthy
  environment: &hemirad-env
    HEMIRAD_DATABASE_URL: postgres://hemirad:${HEMIRAD_DB_PASSWORD:-hemirad}@postgres:5432/hemirad
    RUST_LOG: info
  # SIGTERM gives running jobs back to the queue within the shutdown budget (8 s).
  stop_grace_period: 10s
  healthcheck:
    test: ["CMD", "/usr/local/bin/hemirad", "healthcheck"]
    interval: 10s
    timeout: 3s
    start_period: 10s
    retries: 3

services:
  postgres:
    image: postgres:15-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: hemirad
      POSTGRES_PASSWORD: ${HEMIRAD_DB_PASSWORD:-hemirad}
      POSTGRES_DB: hemirad
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "hemirad", "-d", "hemirad"]
      interval: 5s
      timeout: 3s
      retries: 10

  # Answers the whole API for every job; solves nothing itself (the workers do).
  api:
    <<: *hemirad
    environment:
      <<: *hemirad-env
      HEMIRAD_NO_SOLVE: "true"
    ports:
      - "8080:8080"

  # One job at a time each, with every core for its solve (two per machine of two cores is
  # already one too many: see the README).
  worker-1:
    <<: *hemirad
    entrypoint: ["/usr/local/bin/hemirad", "worker"]

  worker-2:
    <<: *hemirad
    entrypoint: ["/usr/local/bin/hemirad", "worker"]

volumes:
  pgdata:
