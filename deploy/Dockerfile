# MonoPair inference service: CPU only, runtime dependencies only (no torch), default model
# inside, non-root. Build from the repository root after filling the wheelhouse:
#
#   bash deploy/build_image.sh            # buildah, offline (see docs/deploy.md)
#   bash deploy/build_image.sh --wheelhouse-only && docker build -f deploy/Dockerfile .
#
# Any Python 3.11 image with python3 -m venv works as the base: python:3.11-slim, or a Debian
# bookworm rootfs with python3 + python3-venv (what build_image.sh makes with debootstrap).
ARG PYTHON_IMAGE=python:3.11-slim

# --- wheels: the host-built wheelhouse plus this project's wheel, built offline ------------
FROM ${PYTHON_IMAGE} AS wheels
WORKDIR /src
COPY deploy/wheelhouse/ /wheels/
COPY . /src/
RUN python3 -m venv /opt/build \
    && /opt/build/bin/pip wheel --no-cache-dir --no-index --find-links /wheels \
        --no-deps --wheel-dir /wheels /src \
    && test -n "$(find /wheels -name 'monopair-*.whl')"

# --- venv: runtime dependencies only, installed with --no-index (nothing is downloaded) ----
FROM ${PYTHON_IMAGE} AS venv
RUN --mount=type=bind,from=wheels,source=/wheels,target=/wheels \
    python3 -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir --no-index --find-links /wheels monopair \
    && /opt/venv/bin/python -c "import models.runtime as r; assert r.DEFAULT_MODEL.is_file(), r.DEFAULT_MODEL" \
    && /opt/venv/bin/pip uninstall --yes pip setuptools \
    && find /opt/venv -name '__pycache__' -prune -exec rm -rf {} +

# --- runtime --------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
ARG UID=10001
LABEL org.opencontainers.image.title="monopair" \
      org.opencontainers.image.description="MonoPair monocular 3D detection, CPU inference service"
RUN groupadd --gid "${UID}" monopair \
    && useradd --uid "${UID}" --gid monopair --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin monopair
COPY --from=venv /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MONOPAIR_HOST=0.0.0.0 \
    MONOPAIR_PORT=8000
USER ${UID}:${UID}
WORKDIR /tmp
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python3", "-c", "import os, urllib.request; urllib.request.urlopen(f\"http://127.0.0.1:{os.environ.get('MONOPAIR_PORT', '8000')}/readyz\", timeout=2)"]
# Exec form, no shell: uvicorn is PID 1, gets SIGTERM itself and drains in-flight requests
# (MONOPAIR_SHUTDOWN_TIMEOUT_S). ORT threads and workers are derived by the service from the
# CPUs it may use: the affinity mask capped by the cgroup quota (/sys/fs/cgroup/cpu.max), so a
# container limited to 2 CPUs runs 2 threads on a 64-core host; MONOPAIR_INTRA_OP_THREADS and
# MONOPAIR_WORKERS override. Flags after the image name go to monopair serve.
STOPSIGNAL SIGTERM
ENTRYPOINT ["monopair", "serve"]
