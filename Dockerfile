# ssp-serve: the HTTP + gRPC service on CPU.
#   docker build -t ssp-serve .
#   docker run --rm -p 8000:8000 -p 8001:8001 ssp-serve
#   docker run --rm -p 8000:8000 -e SSP_WORKERS=2 ssp-serve     # 2 worker processes
# Settings are SSP_* environment variables (docs/service.md); the image serves model_store/ as
# copied at build time (mount another store and set SSP_MODEL_STORE to serve other models).
#
# With internet the defaults are all it needs. Without (no registry for base images, torch from
# a local wheel), `make image` (tools/image/build.py) passes a local Debian base (BASE, made by
# scripts/image_base.sh) and pip's settings as build arguments (docs/operations.md, "The image").
ARG BASE=python:3.11-slim

# ---- build: a virtual environment with the service and its runtime dependencies only ------
FROM ${BASE} AS build
# torch from the CPU wheel index, pinned by constraints.txt (a bare PyPI `torch` would pull the
# multi-GB CUDA build); empty: from pip's own settings below (e.g. a wheel in PIP_FIND_LINKS).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# pip's settings for this build only (none are left in the image); unset by default.
ARG PIP_INDEX_URL
ARG PIP_EXTRA_INDEX_URL
ARG PIP_FIND_LINKS
ARG PIP_CERT
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src

# Dependencies first (a cached layer while pyproject.toml and constraints.txt are unchanged).
COPY pyproject.toml constraints.txt README.md ./
RUN pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} -c constraints.txt torch \
 && python -c "import torch; assert not torch.version.cuda, 'CUDA torch installed: ' + torch.__version__"
# The other runtime dependencies (pyproject.toml's, no extra), then what the service never
# loads: torch's C++ headers, test binaries and test libraries, the packages' tests.
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" >/tmp/requirements.txt \
 && pip install -c constraints.txt -r /tmp/requirements.txt \
 && python -c "import torch; assert not torch.version.cuda, 'CUDA torch installed: ' + torch.__version__" \
 && SITE=$(python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
 && rm -rf "$SITE/torch/include" "$SITE/torch/test" "$SITE/torch/share/cmake" \
           "$SITE"/torch/lib/lib*test*.so "$SITE/torch/lib/libbackend_with_compiler.so" \
           "$SITE/torch/lib/libaoti_custom_ops.so" \
 && find "$SITE/torch/bin" -mindepth 1 ! -name torch_shm_manager -exec rm -rf {} + \
 && find "$SITE" -depth -type d -name tests -exec rm -rf {} +
# The project itself (not editable; a code change rebuilds from here), then pip and setuptools.
COPY ssp ./ssp
COPY app ./app
COPY ssp_client ./ssp_client
RUN pip install --no-deps -c constraints.txt . \
 && pip uninstall -y -q pip setuptools wheel

# ---- the image: the virtual environment, the models, a non-root user ---------------------
FROM ${BASE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/venv/bin:$PATH
COPY --from=build /opt/venv /opt/venv
WORKDIR /srv/ssp
COPY model_store ./model_store

RUN useradd --create-home --uid 10001 --user-group --shell /usr/sbin/nologin ssp
USER 10001:10001

# PROMETHEUS_MULTIPROC_DIR: python -m app empties it at start; the workers' metrics add up there
# (deploy/k8s mounts an emptyDir on it, the root filesystem being read-only).
ENV SSP_MODEL_STORE=/srv/ssp/model_store \
    HOST=0.0.0.0 \
    PORT=8000 \
    SSP_GRPC_PORT=8001 \
    SSP_WORKERS=1 \
    SSP_ACCESS_LOG=false \
    PROMETHEUS_MULTIPROC_DIR=/tmp/ssp-metrics
EXPOSE 8000 8001

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('PORT', '8000'), timeout=4)"]

# python -m app (HOST, PORT, SSP_WORKERS) is PID 1: it handles SIGTERM itself (uvicorn's
# handler; the models still loading stop after the current one) and exits 0.
CMD ["python", "-m", "app"]
