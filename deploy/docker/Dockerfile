# fmapflow image: the CLI, `dask scheduler` and `dask worker` (same image for all roles).
#   docker build -f deploy/docker/Dockerfile -t fmapflow:latest .      (from the repo root)
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1

WORKDIR /tmp/build
COPY pyproject.toml README.md ./
COPY fmapflow ./fmapflow
# with its dependencies: dask[diagnostics] (bokeh, the dashboard on 8787) and tqdm, and
# s3fs for s3:// inputs and stores (kubernetes/daskjob-s3.yaml); the build fails if the
# dashboard could not be served
RUN pip install ".[s3]" && rm -rf /tmp/build \
    && python -c "import bokeh, distributed.dashboard.scheduler, tqdm, s3fs"

RUN useradd --create-home --uid 10001 --user-group fmapflow \
    && mkdir -p /data && chown fmapflow:fmapflow /data
USER 10001:10001
WORKDIR /data

EXPOSE 8786 8787
CMD ["fmapflow", "--help"]
