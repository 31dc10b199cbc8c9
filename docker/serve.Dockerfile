# syntax=docker/dockerfile:1
# The serving image: FastAPI/uvicorn + onnxruntime, exactly the `serve` extra (no torch), with the
# default policy bundle baked in. Configured only by DTPRO_* environment variables (see
# docs/deployment.md; `dtpro serve --help` lists them all).
#
#   bash docker/build.sh serve                                         # Docker or podman (see the script)
#   docker build -f docker/serve.Dockerfile -t dtpro-serve .          # or by hand, from the repository root
#   docker run --rm -p 8000:8000 -e DTPRO_API_KEYS=a-long-random-key dtpro-serve
#   docker run --rm -p 8000:8000 -e DTPRO_API_KEYS=... -e DTPRO_STORE=redis -e DTPRO_REDIS_URL=redis://redis:6379/0 dtpro-serve
#
# Secure by default: the server binds 0.0.0.0 here, and without DTPRO_API_KEYS it refuses to start
# (exit 2, one line naming the fix) unless DTPRO_ALLOW_OPEN=true says to run open on purpose (it then
# prints a WARNING line).
#
# tests/test_containers.py builds and runs this image (docker/build.sh); tests/test_serving_image_install.py
# replays its pip install in a fresh venv, for machines without a container engine.
#
# PYTHON_IMAGE is the base: python:3.11-slim from a registry, or the Debian base image that
# docker/build.sh makes with debootstrap where there is none.
ARG PYTHON_IMAGE=python:3.11-slim

# ---------------------------------------------------------------- build: a venv with the package
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
WORKDIR /src
# only what the server is built from: the server runtime, the contract it shares with training
# (bundle format) and the `dtpro` command; no training/ or clients/ code (the import-layer test,
# tests/test_import_layers.py, keeps serving/ from needing them), no tests, datasets or runs
COPY pyproject.toml README.md constraints.txt ./
COPY dtpro_core/ dtpro_core/
COPY serving/ serving/
COPY dtpro_cli/ dtpro_cli/
# the `serve` extra only; torch is in `train`, so the check after it fails the build if torch ever
# creeps in through a dependency
RUN /opt/venv/bin/pip install --no-cache-dir -c constraints.txt ".[serve]" \
 && /opt/venv/bin/python -c "import importlib.util, sys; sys.exit('torch is installed' if importlib.util.find_spec('torch') else 0)"

# ------------------------------------------------------------------------------------- runtime
FROM ${PYTHON_IMAGE}
# the bundle copied from exported_models/ and served by default; another one: --build-arg MODEL=name,
# or mount a models folder over /opt/dtpro/models and set DTPRO_DEFAULT_MODEL
ARG MODEL=maze2d-umaze-dense
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    DTPRO_HOST=0.0.0.0 \
    DTPRO_PORT=8000 \
    DTPRO_MODELS_DIR=/opt/dtpro/models \
    DTPRO_DEFAULT_MODEL=${MODEL} \
    DTPRO_STORE=memory \
    DTPRO_LOG_LEVEL=info
# an unprivileged user; the code and the bundle stay root-owned, so the server cannot change them
RUN useradd --system --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin dtpro
COPY --from=build /opt/venv /opt/venv
COPY exported_models/${MODEL}/ /opt/dtpro/models/${MODEL}/
USER 10001:10001
WORKDIR /opt/dtpro
EXPOSE 8000
# ready = models loaded and warmed and the episode store reachable; slim has no curl, python has urllib
# (urlopen raises on a 503, so the exit status is the probe's answer)
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('DTPRO_PORT', '8000') + '/readyz', timeout=2)"]
# one uvicorn process per container (the in-process store must not be split across workers); scale
# with replicas on DTPRO_STORE=redis. SIGTERM: /readyz turns 503 first, in-flight steps finish.
CMD ["dtpro", "serve"]
