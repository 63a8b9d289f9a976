# The telemed services (one image; the compose file picks the command).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN useradd --system --uid 10001 --home-dir /var/lib/telemed --create-home telemed
WORKDIR /app
COPY pyproject.toml README.md alembic.ini ./
COPY shared ./shared
COPY admin ./admin
COPY robot_client ./robot_client
COPY file_server ./file_server
COPY physician_client ./physician_client
COPY migrations ./migrations
COPY benchmarks ./benchmarks
RUN pip install . && telemed --help >/dev/null

USER telemed
ENV TELEMED_WORKDIR=/var/lib/telemed
VOLUME ["/var/lib/telemed"]
EXPOSE 8443
HEALTHCHECK --interval=10s --timeout=3s --retries=6 \
  CMD python -c "import ssl,urllib.request as u; u.urlopen('https://127.0.0.1:8443/health', context=ssl._create_unverified_context(), timeout=2)"
CMD ["telemed", "admin", "serve", "--host", "0.0.0.0", "--port", "8443"]
