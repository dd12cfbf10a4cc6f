# rewire-proxy, the man-in-the-middle. Build from the repository root:
#   docker build -f docker/proxy.Dockerfile .
# Builder: the whole workspace (rewire-proto's build.rs compiles proto/ with protox, no protoc).
FROM rust:1-slim-bookworm AS builder
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY proto/ proto/
COPY crates/ crates/
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p rewire-proxy \
    && install -D target/release/rewire-proxy /out/rewire-proxy

# Runtime: the binary and nothing else (plain-HTTP gRPC, no TLS roots needed).
FROM debian:bookworm-slim AS runtime
# /results owned by the runtime user: an empty named volume mounted there takes this owner.
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin rewire \
    && install -d -o rewire -g rewire /results
COPY --from=builder /out/rewire-proxy /usr/local/bin/rewire-proxy
USER rewire
# 50052: the Env service (what agents connect to). 50053: the Attack control service.
EXPOSE 50052 50053
# A TCP connect to the Env port through bash's /dev/tcp (bash is in debian:bookworm-slim).
# rewire-proxy binds its listeners only after the attack config and the target policy
# checkpoint loaded, so an open port means the attacker is ready.
HEALTHCHECK --interval=5s --timeout=3s --start-period=10s --retries=5 \
    CMD ["bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/50052"]
ENTRYPOINT ["rewire-proxy"]
CMD ["--listen", "0.0.0.0:50052"]
