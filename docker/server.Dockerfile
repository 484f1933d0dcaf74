# syntax=docker/dockerfile:1
# occdiff prediction server: `occdiff serve` (FastAPI/uvicorn + Zenoh) over one batched diffusion engine.
#
#   docker build -f docker/server.Dockerfile -t occdiff-server .                        # CUDA (default)
#   docker build -f docker/server.Dockerfile --build-arg VARIANT=cpu -t occdiff-server:cpu .
#
# The model is baked in from models/ (OCCDIFF_MODEL points at it); mount another model directory
# read-only over /models and set OCCDIFF_MODEL=/models/NAME to serve it instead. Every setting of
# `occdiff serve` comes from OCCDIFF_* variables (see docs/deployment.md).

ARG VARIANT=cuda

# --- bases: both Ubuntu 24.04 (Python 3.12), so the venv built below runs on either ---
# torch's CUDA wheels bring their own CUDA libraries; the CUDA runtime base adds the driver glue
# (NVIDIA_* variables, compat libs) the NVIDIA container toolkit expects.
FROM nvidia/cuda:12.8.1-runtime-ubuntu24.04 AS base-cuda
FROM ubuntu:24.04 AS base-cpu

# hadolint cannot resolve a stage name built from an ARG; both stages above are tagged.
# hadolint ignore=DL3006
FROM base-${VARIANT} AS base
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# The base image tag is the pin; apt packages follow the security updates of that release.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 \
    && rm -rf /var/lib/apt/lists/*

# --- build: a venv with torch first (the big, rarely changing layer), then occdiff[server] ---
FROM base AS build
ARG VARIANT
ARG TORCH_VERSION=2.13.0
ARG TORCH_CPU_INDEX=https://download.pytorch.org/whl/cpu
# python3-venv only in this stage; unpinned for the reason given above
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3-venv \
    && rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH PIP_DISABLE_PIP_VERSION_CHECK=1
# An unpinned torch, or the PyPI build on a CPU image, pulls gigabytes of CUDA libraries.
RUN if [ "$VARIANT" = cpu ]; then \
        pip install --no-cache-dir --index-url "$TORCH_CPU_INDEX" "torch==${TORCH_VERSION}"; \
    else \
        pip install --no-cache-dir "torch==${TORCH_VERSION}"; \
    fi
WORKDIR /src
COPY pyproject.toml README.md ./
COPY occdiff/ occdiff/
COPY shared/ shared/
COPY model/ model/
COPY server/ server/
COPY train/ train/
COPY client/ client/
COPY sim/ sim/
COPY eval/ eval/
COPY testing/ testing/
COPY bench/ bench/
# a regular (not editable) install: the image holds no source tree at run time
RUN pip install --no-cache-dir "./[server]" && occdiff --version

# --- runtime: the venv, the model, a non-root user ---
FROM base AS runtime
ARG MODEL=occdiff-cpu
RUN groupadd --system occdiff \
    && useradd --system --gid occdiff --uid 10001 --create-home --home-dir /home/occdiff occdiff \
    && mkdir -p /data /models \
    && chown occdiff:occdiff /data
COPY --from=build /opt/venv /opt/venv
COPY models/ /opt/occdiff/models/
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    HF_HUB_OFFLINE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    OCCDIFF_MODEL=/opt/occdiff/models/${MODEL} \
    OCCDIFF_DEVICE=auto \
    OCCDIFF_HTTP=0.0.0.0:8000 \
    OCCDIFF_ZENOH=tcp/0.0.0.0:7447 \
    OCCDIFF_ZENOH_MODE=router
USER 10001:10001
WORKDIR /data
EXPOSE 8000 7447
# /healthz answers once the process serves HTTP; the start period covers loading and warming the model.
HEALTHCHECK --interval=15s --timeout=5s --start-period=180s --retries=3 \
    CMD ["python3", "-c", "import os, urllib.request as u; port = os.environ.get('OCCDIFF_HTTP', '0.0.0.0:8000').rsplit(':', 1)[1]; u.urlopen(f'http://127.0.0.1:{port}/healthz', timeout=4)"]
ENTRYPOINT ["occdiff"]
CMD ["serve"]
