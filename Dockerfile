# syntax=docker/dockerfile:1
# One image for every telemed service; docker-compose.yml picks the command (admin, file
# server, the one-shot migration, the simulated robot). Two stages: the builder has the
# compilers and installs the project into a virtual environment; the final image copies that
# environment onto a slim base with runtime libraries only (no compiler) and PostgreSQL 15's
# client for `telemed server backup` / `restore` (pg_dump / pg_restore).
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS builder
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      build-essential pkg-config \
 && rm -rf /var/lib/apt/lists/*
RUN python -m venv /opt/telemed
WORKDIR /src
COPY pyproject.toml README.md alembic.ini ./
COPY shared ./shared
COPY admin ./admin
COPY robot_client ./robot_client
COPY file_server ./file_server
COPY physician_client ./physician_client
COPY migrations ./migrations
COPY benchmarks ./benchmarks
# A wheel of the project (not an editable install): the environment stands on its own.
RUN /opt/telemed/bin/pip install --upgrade pip \
 && /opt/telemed/bin/pip install . \
 && /opt/telemed/bin/telemed --help >/dev/null

FROM ${PYTHON_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    PATH=/opt/telemed/bin:$PATH \
    TELEMED_WORKDIR=/var/lib/telemed \
    NUMBA_CACHE_DIR=/opt/telemed-numba
# Runtime libraries the wheels do not bundle (libstdc++, libgcc_s, OpenMP for numba's
# threading layer), CA certificates (S3 over HTTPS), pg_dump/pg_restore 15.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      libstdc++6 libgcc-s1 libgomp1 ca-certificates postgresql-client \
 && rm -rf /var/lib/apt/lists/*
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/telemed --create-home telemed \
 && install -d -o telemed -g telemed -m 0700 /var/lib/telemed-robot \
 && install -d -o telemed -g telemed -m 0755 /opt/telemed-numba
COPY --from=builder /opt/telemed /opt/telemed
WORKDIR /var/lib/telemed
USER telemed

# Warm numba's on-disk cache (NUMBA_CACHE_DIR, owned by the service user) for this machine's
# CPU: every compiled kernel (lossless and composite coders, both lossy layers, the
# de-interlacer) is compiled here once, so no service compiles at its first frame. numba
# keys the cache to the CPU: built where it runs (`docker compose up --build`), it hits.
RUN python - <<'PY'
import numpy as np

from shared.codec import lossless
from shared.codec.composite import CompositeDecoder, CompositeEncoder
from shared.vision.deinterlace import deinterlace

rng = np.random.default_rng(0)
h, w = 96, 128
yy, xx = np.mgrid[:h, :w]
mask = ((yy - 48) / 30) ** 2 + ((xx - 64) / 40) ** 2 < 1
base = rng.integers(0, 256, (h + 16, w + 16), dtype=np.uint8)
pics = []
for i in range(6):
    y = np.ascontiguousarray(base[i : i + h, i : i + w])
    u = np.ascontiguousarray(y[::2, ::2] // 2 + 64)
    pics.append([y, u, 255 - u])
for codec in ("seed", "x264"):
    enc = CompositeEncoder(w, h, codec=codec, qp=30, gop=4)
    units = [u for p in pics for u in enc.encode(p, mask)] + enc.flush()
    dec = CompositeDecoder()
    for u in units:
        dec.decode(u.data)
gray, rgb = pics[0][0], np.dstack([pics[0][0]] * 3)
for image in (gray, rgb):
    for roi in (None, mask):
        assert np.array_equal(lossless.decode(lossless.encode(image, roi)).image[mask], image[mask])
for frames in ([p[0] for p in pics], [np.dstack([p[0]] * 3) for p in pics]):
    assert len(list(deinterlace(frames))) == 2 * len(frames)
print("numba cache warm")
PY

VOLUME ["/var/lib/telemed"]
EXPOSE 8443 8444 50000-50199/udp
# The admin service by default; compose gives each service its own health check (the file
# server on 8444, the robot's plain-HTTP /health on 8090) and this one for admin.
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=6 \
  CMD ["python", "-c", "import ssl, urllib.request as u; u.urlopen('https://127.0.0.1:8443/health', context=ssl._create_unverified_context(), timeout=3)"]
CMD ["telemed", "admin", "serve", "--workdir", "/var/lib/telemed", "--host", "0.0.0.0", "--port", "8443"]
