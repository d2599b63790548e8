# CompDiffuser planning server: CPU PyTorch, non-root, the shipped models baked in (a volume may replace them).
#   docker build -f docker/Dockerfile -t compdiffuser-planner .
FROM python:3.11-slim-bookworm AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# The CPU wheel of torch first, so the resolver does not pull a CUDA build.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0
COPY pyproject.toml README.md ./
COPY compdiffuser ./compdiffuser
COPY compdiffuser_api ./compdiffuser_api
COPY server ./server
COPY client ./client
COPY bench ./bench
RUN pip install .

FROM python:3.11-slim-bookworm AS runtime
# libgl1/libglib: MuJoCo's rendering libraries, for the episode runner that shares this image.
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 999 planner && useradd --system --uid 999 --gid planner --home-dir /app --shell /usr/sbin/nologin planner
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
COPY --chown=planner:planner models ./models
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=egl \
    COMPDIFFUSER_MODELS=/app/models \
    COMPDIFFUSER_HOST=0.0.0.0 \
    COMPDIFFUSER_METRICS_HOST=0.0.0.0 \
    COMPDIFFUSER_PORT=50051 \
    COMPDIFFUSER_METRICS_PORT=9100 \
    COMPDIFFUSER_GRACE_SECONDS=20
USER planner
EXPOSE 50051 9100
# Load + verify + warm-up of the three shipped models takes well under a minute on 2 cores.
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-m", "server.probe", "--target", "127.0.0.1:50051"]
# Exec form: the server is the container's main process and receives SIGTERM itself.
ENTRYPOINT ["python", "-m", "server"]
