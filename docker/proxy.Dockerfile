# rewire-proxy, the man-in-the-middle, with the `rewire` CLI for its health check and the
# Attack control client. Build from the repository root (BuildKit, for the cache mounts):
#   docker build -f docker/proxy.Dockerfile .
# The base images are build args whose defaults are the official images. Without a registry,
# docker/images.sh builds equivalents from Debian's packages and sets ARTIFACTS=host.
ARG RUST_IMAGE=rust:1-slim-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim
# build: compile in the builder stage (it needs crates.io). host: copy the binaries of the
# host's `cargo build --release` from the context (target/release, see .dockerignore).
ARG ARTIFACTS=build

# Builder: the whole workspace (rewire-proto's build.rs compiles proto/ with protox, no protoc).
FROM ${RUST_IMAGE} AS artifacts-build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY proto/ proto/
COPY crates/ crates/
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p rewire-proxy -p rewire \
    && install -D target/release/rewire-proxy /out/rewire-proxy \
    && install -D target/release/rewire /out/rewire

FROM scratch AS artifacts-host
COPY target/release/rewire-proxy target/release/rewire /out/

FROM artifacts-${ARTIFACTS} AS artifacts

# Runtime: the binaries and nothing else (plain-HTTP gRPC, no TLS roots needed).
FROM ${RUNTIME_IMAGE} AS runtime
# /results owned by the runtime user: an empty named volume mounted there takes this owner.
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin rewire \
    && install -d -o rewire -g rewire /results
COPY --from=artifacts /out/rewire-proxy /usr/local/bin/rewire-proxy
COPY --from=artifacts /out/rewire /usr/local/bin/rewire
USER rewire
# 50052: the Env service (what agents connect to). 50053: the Attack control service.
EXPOSE 50052 50053
# A grpc.health.v1 Check of the Env service: SERVING only while the proxy's upstream envserver
# reports SERVING (the proxy asks it every 0.5 s), so an unreachable envserver shows here.
HEALTHCHECK --interval=5s --timeout=5s --start-period=10s --retries=5 \
    CMD ["rewire", "health", "--endpoint", "http://127.0.0.1:50052", "--service", "rewire.v1.Env"]
ENTRYPOINT ["rewire-proxy"]
CMD ["--listen", "0.0.0.0:50052"]
