# ssp-serve: the HTTP service on CPU.
#   docker build -t ssp-serve .
#   docker run --rm -p 8000:8000 ssp-serve
#   docker run --rm -p 8000:8000 -e SSP_WORKERS=2 ssp-serve     # 2 worker processes
# Settings are SSP_* environment variables (docs/service.md); the image serves model_store/ as
# copied at build time (mount another store and set SSP_MODEL_STORE to serve other models).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /srv/ssp

# Dependencies first (cached layer). torch comes from the CPU wheel index, pinned by
# constraints.txt; a bare PyPI `torch` would pull the multi-GB CUDA build.
COPY pyproject.toml constraints.txt README.md ./
COPY ssp ./ssp
COPY app ./app
RUN pip install --index-url https://download.pytorch.org/whl/cpu -c constraints.txt torch \
 && pip install -c constraints.txt . \
 && python -c "import torch; assert not torch.version.cuda, 'CUDA torch installed'"

COPY model_store ./model_store

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin ssp
USER ssp

# PROMETHEUS_MULTIPROC_DIR: python -m app empties it at start; the workers' metrics add up there
# (deploy/k8s mounts an emptyDir on it, the root filesystem being read-only).
ENV SSP_MODEL_STORE=/srv/ssp/model_store \
    HOST=0.0.0.0 \
    PORT=8000 \
    SSP_WORKERS=1 \
    SSP_ACCESS_LOG=false \
    PROMETHEUS_MULTIPROC_DIR=/tmp/ssp-metrics
EXPOSE 8000 8001

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('PORT', '8000'), timeout=4)"

# python -m app (HOST, PORT, SSP_WORKERS) is PID 1 and gets SIGTERM for a graceful shutdown.
CMD ["python", "-m", "app"]
