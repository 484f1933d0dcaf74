# syntax=docker/dockerfile:1
# occdiff robot side: `occdiff robot` (simulated robot loop) and `occdiff router` (the Zenoh router).
# Slim and torch-free: occdiff[client,sim] only.
#
#   docker build -f docker/client.Dockerfile -t occdiff-client .

FROM python:3.12-slim-bookworm AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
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
# the robot image must never carry torch (checked here, at build time)
RUN pip install --no-cache-dir "./[client,sim]" \
    && occdiff --version \
    && python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)"

FROM python:3.12-slim-bookworm AS runtime
RUN groupadd --system occdiff \
    && useradd --system --gid occdiff --uid 10001 --create-home --home-dir /home/occdiff occdiff \
    && mkdir -p /reports \
    && chown occdiff:occdiff /reports
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/tmp/numba
USER 10001:10001
WORKDIR /reports
ENTRYPOINT ["occdiff"]
CMD ["--help"]
