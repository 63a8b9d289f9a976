# The hospital's services on one Docker host: `docker compose up -d` (the simulated robot too:
# `docker compose --profile sim up -d`). Validated without an engine by tests/test_deployment.py.
#
# Secrets come from the environment or a .env file beside this file (never committed; see
# .env.example); a missing one stops compose with its name, and none has a default here:
#   POSTGRES_PASSWORD      the database role's password (URL-safe: `openssl rand -hex 24`)
#   TELEMED_ADMIN_PASSWORD the first admin account's password (>= 12 characters)
#   MINIO_ROOT_PASSWORD    the S3 store's root secret (also the file server's S3 key here)
#   PUBLIC_HOST            the address robots and physicians reach this host at: announced
#                          for the UDP media, and named in the local CA's server certificate
#
# One image for every service (Dockerfile); the command picks the service. The file server's
# media go to the MinIO bucket (sealed per object); keys, TLS material and the audit head log
# live in the hospital-data volume: back it up with the database and the bucket
# (`telemed server backup`). The hospital's own certificate: mount it and set
# TELEMED_ADMIN_TLS_CERT_FILE / _KEY_FILE and TELEMED_SERVER_TLS_CERT_FILE / _KEY_FILE.

x-telemed: &telemed
  build: .
  image: telemed:local
  init: true
  restart: unless-stopped

x-database: &database
  TELEMED_WORKDIR: /var/lib/telemed
  TELEMED_DATABASE_URL: postgresql+asyncpg://telemed:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (the database password)}@db:5432/telemed

services:
  # PostgreSQL 15: the image's pg_dump (Debian bookworm's postgresql-client 15) backs it up.
  db:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_DB: telemed
      POSTGRES_USER: telemed
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (the database password)}
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U telemed -d telemed"]
      interval: 5s
      timeout: 3s
      retries: 20

  # The S3-compatible object store of the media (any S3 store will do: point
  # TELEMED_SERVER_STORAGE_URL and the AWS_* credentials at it and drop these two services).
  minio:
    image: minio/minio:RELEASE.2025-09-07T16-13-09Z
    restart: unless-stopped
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-telemed}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (the S3 store's secret, 8+ characters)}
    volumes:
      - s3-data:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 3s
      retries: 20

  # One-shot: the media bucket, created when missing.
  bucket:
    image: minio/mc:RELEASE.2025-08-13T08-35-41Z
    restart: "no"
    depends_on:
      minio:
        condition: service_healthy
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-telemed}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (the S3 store's secret, 8+ characters)}
    entrypoint: ["/bin/sh", "-ec"]
    command:
      - mc alias set store http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" >/dev/null && mc mb --ignore-existing store/telemed-media

  # One-shot, before admin and file server: `telemed admin init` is the migration (alembic
  # upgrade head) plus what the services share (keys, the local CA, the first admin); safe
  # to run again. The local CA's server certificate is made first, naming the services as
  # robots and physicians reach them (made once: delete tls/ in hospital-data to re-issue).
  migrate:
    <<: *telemed
    restart: "no"
    command:
      - sh
      - -ec
      - |
        python -c 'import pathlib, sys; from shared.security.tls import ensure_local_tls; ensure_local_tls(pathlib.Path(sys.argv[1]), tuple(sys.argv[2:]))' /var/lib/telemed/tls admin file-server "${PUBLIC_HOST:?set PUBLIC_HOST (the address robots and physicians reach this host at)}"
        exec telemed admin init --workdir /var/lib/telemed
    environment:
      <<: *database
      TELEMED_ADMIN_PASSWORD: ${TELEMED_ADMIN_PASSWORD:?set TELEMED_ADMIN_PASSWORD (the first admin's password)}
    volumes:
      - hospital-data:/var/lib/telemed
    depends_on:
      db:
        condition: service_healthy

  admin:
    <<: *telemed
    command: ["telemed", "admin", "serve", "--workdir", "/var/lib/telemed"]
    environment:
      <<: *database
      TELEMED_ADMIN_HOST: 0.0.0.0
      TELEMED_ADMIN_PORT: "8443"
    volumes:
      - hospital-data:/var/lib/telemed
    ports:
      - "8443:8443"
    healthcheck:
      test: ["CMD", "python", "-c", "import ssl, urllib.request as u; u.urlopen('https://127.0.0.1:8443/health', context=ssl._create_unverified_context(), timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s
    depends_on:
      migrate:
        condition: service_completed_successfully

  # Robots reach UDP 50000-50199 (an RTP/RTCP port pair per stream) at PUBLIC_HOST; the
  # bound range, the announced range and the published range are the same. Several file
  # servers: give each its own range (and published ports) and PUBLIC_HOST.
  file-server:
    <<: *telemed
    command:
      - telemed
      - server
      - serve
      - --workdir
      - /var/lib/telemed
      - --admin-url
      - https://${PUBLIC_HOST:?set PUBLIC_HOST (the address robots and physicians reach this host at)}:8443
    environment:
      <<: *database
      TELEMED_SERVER_HOST: 0.0.0.0
      TELEMED_SERVER_PORT: "8444"
      TELEMED_SERVER_MEDIA_HOST: 0.0.0.0
      TELEMED_SERVER_MEDIA_FIRST_PORT: "50000"
      TELEMED_SERVER_MEDIA_LAST_PORT: "50199"
      TELEMED_SERVER_MEDIA_ANNOUNCE: ${PUBLIC_HOST:?set PUBLIC_HOST (the address robots and physicians reach this host at)}:50000-50199
      TELEMED_SERVER_STORAGE_URL: s3://telemed-media/media?endpoint=http://minio:9000&region=us-east-1
      AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-telemed}
      AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (the S3 store's secret, 8+ characters)}
    volumes:
      - hospital-data:/var/lib/telemed
    ports:
      - "8444:8444"
      - "50000-50199:50000-50199/udp"
    healthcheck:
      test: ["CMD", "python", "-c", "import ssl, urllib.request as u; u.urlopen('https://127.0.0.1:8444/health', context=ssl._create_unverified_context(), timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s
    depends_on:
      migrate:
        condition: service_completed_successfully
      bucket:
        condition: service_completed_successfully

  # The simulated robot (`--profile sim`): enrolled once (its credentials file kept in
  # robot-data), then following its agenda like a real one; book visits for it with
  # `telemed admin schedule add` (the robot's id is in `telemed admin robot list`).
  robot-enrol:
    <<: *telemed
    profiles: [sim]
    restart: "no"
    command:
      - sh
      - -ec
      - |
        [ -f /var/lib/telemed-robot/credentials.json ] && exit 0
        exec telemed admin robot add SIM-0001 --name "Simulated robot" --workdir /var/lib/telemed \
          --credentials-out /var/lib/telemed-robot/credentials.json \
          --admin-url https://admin:8443 --server-url https://file-server:8444
    environment:
      <<: *database
      TELEMED_ADMIN_PASSWORD: ${TELEMED_ADMIN_PASSWORD:?set TELEMED_ADMIN_PASSWORD (the first admin's password)}
    volumes:
      - hospital-data:/var/lib/telemed
      - robot-data:/var/lib/telemed-robot
    depends_on:
      migrate:
        condition: service_completed_successfully

  robot:
    <<: *telemed
    profiles: [sim]
    command:
      - telemed
      - robot
      - run
      - --workdir
      - /var/lib/telemed-robot
      - --credentials
      - /var/lib/telemed-robot/credentials.json
      - --cameras
      - sim
    environment:
      TELEMED_ROBOT_HEALTH: 127.0.0.1:8090
    volumes:
      - robot-data:/var/lib/telemed-robot
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8090/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 30s
    depends_on:
      robot-enrol:
        condition: service_completed_successfully
      admin:
        condition: service_healthy
      file-server:
        condition: service_healthy

volumes:
  db-data:
  s3-data:
  hospital-data:
  robot-data:
