# rewire-learner, the DQN / PPO learner (train, eval, serve). Build from the repository root:
#   docker build -f docker/learner.Dockerfile .
FROM rust:1-slim-bookworm AS builder
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY proto/ proto/
COPY crates/ crates/
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p rewire-learner \
    && install -D target/release/rewire-learner /out/rewire-learner

FROM debian:bookworm-slim AS runtime
# /results owned by the runtime user: an empty named volume mounted there takes this owner.
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin rewire \
    && install -d -o rewire -g rewire /results
COPY --from=builder /out/rewire-learner /usr/local/bin/rewire-learner
USER rewire
# Small candle MLPs run faster on one thread.
ENV RAYON_NUM_THREADS=1
ENTRYPOINT ["rewire-learner"]
CMD ["--help"]
