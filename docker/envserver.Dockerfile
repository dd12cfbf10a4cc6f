# The Python envserver: gymnasium + MuJoCo behind the rewire.v1.Env gRPC service.
# Build from the repository root: docker build -f docker/envserver.Dockerfile .
# The base image is a build arg whose default is the official image. Without a registry,
# docker/images.sh builds an equivalent from Debian's packages and sets ARTIFACTS=host.
ARG PYTHON_IMAGE=python:3.11-slim
# build: pip installs the dependencies from PyPI. host: from the wheels docker/images.sh
# downloaded on the host into target/docker-wheels (no index, see .dockerignore).
ARG ARTIFACTS=build

FROM ${PYTHON_IMAGE} AS base
# A non-editable install cannot find <repo>/proto next to the package: REWIRE_PROTO_DIR points
# at the copy (envserver/rewire_envserver/proto.py).
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    REWIRE_PROTO_DIR=/app/proto
WORKDIR /app
COPY proto/ /app/proto/
COPY envserver/pyproject.toml /app/envserver/pyproject.toml
COPY envserver/rewire_envserver/ /app/envserver/rewire_envserver/

FROM base AS artifacts-build
RUN pip install /app/envserver

FROM base AS artifacts-host
RUN --mount=type=bind,source=target/docker-wheels,target=/wheels \
    pip install --no-index --find-links /wheels /app/envserver

FROM artifacts-${ARTIFACTS} AS runtime
RUN rm -rf /app/envserver \
    && useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin rewire \
    && python -c "import rewire_envserver.proto"
COPY docker/grpc_health_check.py /app/grpc_health_check.py
USER rewire
EXPOSE 50051
HEALTHCHECK --interval=5s --timeout=5s --start-period=30s --retries=5 \
    CMD ["python", "/app/grpc_health_check.py", "127.0.0.1:50051", "rewire.v1.Env"]
ENTRYPOINT ["python", "-m", "rewire_envserver"]
CMD ["--host", "0.0.0.0", "--port", "50051"]
