# bpda-slam in one image: the HTTP service (API and index page on 8000) and the browser viewer
# (8080), with a demo run log made at build time (docs/service.md).
#
#   docker build -t bpda-slam . && docker run -p 8000:8000 -p 8080:8080 bpda-slam
#   then open http://localhost:8000
#
# Wheels in wheels/ (scripts/docker-test.sh puts them there) are installed offline; without
# them pip uses the package index. `make docker-test` builds and checks this image with podman.

# ---------------------------------------------------------------------------- build stage
FROM python:3.11-slim-bookworm AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

WORKDIR /src
COPY wheels/ /wheels/
COPY pyproject.toml README.md ./
COPY core/ core/
COPY datasets/ datasets/
COPY viewer/ viewer/
COPY app/ app/

# The package from the build context (not editable) into its own virtual environment.
RUN python -m venv /opt/bpda \
    && if ls /wheels/*.whl >/dev/null 2>&1; then set -- --no-index --find-links /wheels; fi \
    && /opt/bpda/bin/pip install --no-cache-dir "$@" /src \
    && /opt/bpda/bin/bpda-slam --help >/dev/null

# ---------------------------------------------------------------------------- runtime stage
FROM python:3.11-slim-bookworm

ENV PATH=/opt/bpda/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MPLCONFIGDIR=/tmp/matplotlib

RUN groupadd --gid 10001 bpda \
    && useradd --uid 10001 --gid bpda --home-dir /home/bpda --create-home \
        --shell /usr/sbin/nologin bpda \
    && mkdir -p /data/logs \
    && chown bpda:bpda /data/logs

COPY --from=build /opt/bpda /opt/bpda

USER 10001:10001
WORKDIR /home/bpda

# The demo: a BPDA-GMM run over 300 frames of the office world, opened in the viewer at start.
RUN bpda-slam run "sim:office?frames=300" --log /data/logs/demo-office.mcap --quiet \
    && bpda-slam inspect /data/logs/demo-office.mcap --json >/dev/null

EXPOSE 8000 8080

HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=4)"]

ENTRYPOINT ["bpda-slam", "serve", "--host", "0.0.0.0", "--port", "8000", "--viewer-port", "8080", "--logs", "/data/logs"]
