# The PORA server image: REST on 8000, gRPC on 50051.
#
# The install steps are the README's (scripts/setup): a venv in the repository root, then
# `pip install -c constraints.txt -e .`, then the gRPC stubs generated from proto/. CI runs
# those same steps outside Docker, so the image cannot drift from what the tests exercise.
# Build from the repository root:  docker build -f docker/Dockerfile -t pora .
#
# torch is pinned by constraints.txt; set PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
# (a build arg) to take the CPU-only wheel instead of PyPI's larger default build.

ARG PYTHON=python:3.11-slim

# ----------------------------------------------------------------------------- build
FROM ${PYTHON} AS build
ARG PIP_EXTRA_INDEX_URL=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL}
WORKDIR /app
# Dependencies first (a layer that survives source edits), then the source.
COPY pyproject.toml constraints.txt README.md ./
COPY service/__init__.py service/__init__.py
COPY model_store/__init__.py model_store/__init__.py
COPY sim_client/__init__.py sim_client/__init__.py
COPY bench/__init__.py bench/__init__.py
RUN python -m venv .venv && .venv/bin/pip install -c constraints.txt -e .
COPY proto proto
COPY service service
COPY model_store model_store
COPY sim_client sim_client
COPY bench bench
COPY docs/examples docs/examples
RUN .venv/bin/pip install --no-deps -c constraints.txt -e . \
 && .venv/bin/python -m service.contract.protogen
# Score the example once: numba compiles PORA's CPU kernels into service/risk/__pycache__, so a
# container is ready in seconds instead of compiling them on its first start.
RUN .venv/bin/pora score docs/examples/pora_request.json > /dev/null

# ----------------------------------------------------------------------------- run
FROM ${PYTHON} AS run
RUN groupadd --system pora && useradd --system --gid pora --home-dir /app --shell /usr/sbin/nologin pora
WORKDIR /app
COPY --from=build --chown=pora:pora /app /app
USER pora
ENV PATH=/app/.venv/bin:$PATH PYTHONUNBUFFERED=1 PORA_HOST=0.0.0.0
EXPOSE 8000 50051
# Ready, not merely alive: /readyz answers 200 only after the model loaded and a warm-up pass.
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"]
# SIGTERM (docker stop): health turns NOT_SERVING, in-flight requests finish, exit 0.
STOPSIGNAL SIGTERM
CMD ["pora", "serve", "--host", "0.0.0.0"]
