# rewire-learner, the DQN / PPO learner (train, eval, serve). Build from the repository root
# (BuildKit, for the cache mounts):
#   docker build -f docker/learner.Dockerfile .
# The base images are build args whose defaults are the official images. Without a registry,
# docker/images.sh builds equivalents from Debian's packages and sets ARTIFACTS=host.
ARG RUST_IMAGE=rust:1-slim-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim
# build: compile in the builder stage (it needs crates.io). host: copy the binary of the host's
# `cargo build --release` from the context (target/release, see .dockerignore).
ARG ARTIFACTS=build

FROM ${RUST_IMAGE} AS artifacts-build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY proto/ proto/
COPY crates/ crates/
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p rewire-learner \
    && install -D target/release/rewire-learner /out/rewire-learner

FROM scratch AS artifacts-host
COPY target/release/rewire-learner /out/

FROM artifacts-${ARTIFACTS} AS artifacts

FROM ${RUNTIME_IMAGE} AS runtime
# /results owned by the runtime user: an empty named volume mounted there takes this owner.
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin rewire \
    && install -d -o rewire -g rewire /results
COPY --from=artifacts /out/rewire-learner /usr/local/bin/rewire-learner
USER rewire
# Small candle MLPs run faster on one thread.
ENV RAYON_NUM_THREADS=1
ENTRYPOINT ["rewire-learner"]
CMD ["--help"]
