# CompDiffuser planning server: CPU PyTorch, non-root, the shipped models baked in (a volume may replace them).
#   docker build -f docker/Dockerfile -t compdiffuser-planner .        (the planner: the last stage)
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
# The server's extra only: no MuJoCo, OGBench or matplotlib in the planner image.
RUN pip install '.[server]'

# The episode runner's environment on top (docker compose's `episodes` service builds this stage).
FROM build AS build-episodes
RUN pip install '.[eval]'

FROM python:3.11-slim-bookworm AS runtime-base
RUN groupadd --system --gid 999 planner && useradd --system --uid 999 --gid planner --home-dir /app --shell /usr/sbin/nologin planner
WORKDIR /app
COPY --chown=planner:planner models ./models
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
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

# The episode runner (compose's `episodes` profile): MuJoCo, OGBench and their GL libraries on the same base.
#   docker build -f docker/Dockerfile --target episodes -t compdiffuser-episodes .
FROM runtime-base AS episodes
USER root
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build-episodes /opt/venv /opt/venv
ENV MUJOCO_GL=egl
USER planner
HEALTHCHECK NONE
ENTRYPOINT ["python", "-m", "client.evaluate"]

# The planner (the default target): the server's extra only.
FROM runtime-base AS runtime
COPY --from=build /opt/venv /opt/venv
