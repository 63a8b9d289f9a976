# Deployment topology. Secrets come from the environment or a .env file beside this file
# (never committed): POSTGRES_PASSWORD, TELEMED_ADMIN_PASSWORD. For the hospital's own
# certificate, mount it and set TELEMED_ADMIN_TLS_CERT_FILE / TELEMED_ADMIN_TLS_KEY_FILE.
name: telemed

services:
  db:
    image: postgres:16
    environment:
      POSTGRES_DB: telemed
      POSTGRES_USER: telemed
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U telemed -d telemed"]
      interval: 5s
      timeout: 3s
      retries: 20

  migrate:
    build: .
    command: ["alembic", "-c", "/app/alembic.ini", "upgrade", "head"]
    environment: &db-env
      TELEMED_DATABASE_URL: postgresql+asyncpg://telemed:${POSTGRES_PASSWORD}@db:5432/telemed
    depends_on:
      db:
        condition: service_healthy

  admin:
    build: .
    command:
      - sh
      - -c
      - telemed admin init --workdir /var/lib/telemed && exec telemed admin serve --workdir /var/lib/telemed --host 0.0.0.0 --port 8443
    environment:
      <<: *db-env
      TELEMED_ADMIN_PASSWORD: ${TELEMED_ADMIN_PASSWORD:?set TELEMED_ADMIN_PASSWORD}
    volumes:
      - admin-data:/var/lib/telemed
    ports:
      - "8443:8443"
    depends_on:
      migrate:
        condition: service_completed_successfully

volumes:
  db-data:
  admin-data:
