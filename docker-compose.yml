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
      - hospital-data:/var/lib/telemed
    ports:
      - "8443:8443"
    depends_on:
      migrate:
        condition: service_completed_successfully

  # The file server shares the hospital workdir (keys, TLS) with the admin service; its media
  # objects go to the RAID volume mounted at /srv/telemed/storage, or to an S3 bucket with
  # TELEMED_SERVER_STORAGE_URL=s3://bucket/prefix?endpoint=https://... (+ AWS_* credentials).
  # Robots reach UDP 50000-50199 at TELEMED_MEDIA_HOST (the host's address on their network).
  file-server:
    build: .
    command:
      - sh
      - -c
      - exec telemed server serve --workdir /var/lib/telemed --host 0.0.0.0 --port 8444 --admin-url https://admin:8443 --media-announce ${TELEMED_MEDIA_HOST:-127.0.0.1}:50000-50199
    environment:
      <<: *db-env
      TELEMED_SERVER_STORAGE_URL: ${TELEMED_SERVER_STORAGE_URL:-/srv/telemed/storage}
    volumes:
      - hospital-data:/var/lib/telemed
      - media-store:/srv/telemed/storage
    ports:
      - "8444:8444"
      - "50000-50199:50000-50199/udp"
    healthcheck:
      test: ["CMD", "python", "-c", "import ssl,urllib.request as u; u.urlopen('https://127.0.0.1:8444/health', context=ssl._create_unverified_context(), timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 6
    depends_on:
      admin:
        condition: service_healthy

volumes:
  db-data:
  hospital-data:
  media-store:
