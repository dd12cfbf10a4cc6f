#!/usr/bin/env bash
# Builds the three images of docker/docker-compose.yml (rewire-envserver:local,
# rewire-proxy:local, rewire-learner:local) on a machine whose Docker engine has no registry.
#
#   docker/images.sh            # base images if missing, then the three images
#   REBUILD_BASES=1 docker/images.sh
#
# Which path it takes, and why: the host-built one (ARTIFACTS=host). Inside the engine a build
# stage reaches Debian's mirrors, but not crates.io or PyPI, which the host reaches through a
# TLS-intercepting egress whose CA only the host trusts (pip in a build stage:
# CERTIFICATE_VERIFY_FAILED); no Rust toolchain the workspace can use is to be had there
# (rust-version 1.85; Debian bookworm's rustc is 1.63, and the rust image and rustup's
# downloads are not among the machine's sources); and a second release build in the engine
# would cost what the host already did. So:
#   1. base images from Debian's packages: debootstrap bookworm (minbase) into
#      target/docker-base/rootfs and `docker import` it as rewire-local/debian:bookworm-slim;
#      then rewire-local/python:3.11-slim = that + Debian's python3 and pip, built in the engine
#      (apt reaches Debian's mirrors from a build stage);
#   2. on the host: the release binaries (`make build`, expected done) and the envserver's
#      wheels (`pip download` into target/docker-wheels, with the venv's pip);
#   3. the standard Dockerfiles with --build-arg ARTIFACTS=host and the local bases: their
#      runtime stages copy the host's binaries and install the wheels with no index.
# The same Dockerfiles with their defaults (official bases, ARTIFACTS=build) are the path for
# machines with a registry: `docker compose -f docker/docker-compose.yml build`.
#
# Needs: root (debootstrap), Docker with BuildKit (the buildx plugin, or a client older than 23
# with DOCKER_BUILDKIT=1), the venv's Python 3.11 (its wheels go into the python:3.11 image).
# Installs debootstrap with apt-get when it is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

DEBIAN_SUITE=bookworm
DEBIAN_BASE=rewire-local/debian:bookworm-slim
PYTHON_BASE=rewire-local/python:3.11-slim
BASE_DIR=target/docker-base
WHEELS=target/docker-wheels
PY=${REWIRE_PYTHON:-$PWD/.venv/bin/python}
# On every image built here, so that the ones a rebuild replaced can be pruned, and only those.
LABEL=rewire.built-by=docker/images.sh
# Empty: debootstrap's default mirror.
DEBIAN_MIRROR=${DEBIAN_MIRROR:-}

log() { echo "images: $*" >&2; }
fail() { echo "images: FAIL: $*" >&2; exit 1; }
has_image() { docker image inspect "$1" >/dev/null 2>&1; }

# A docker build command with BuildKit: the Dockerfiles use RUN --mount and skip unused stages.
buildkit_build() {
  if docker buildx version >/dev/null 2>&1; then
    BUILD=(docker buildx build --load)
    return
  fi
  local client major
  while read -r client; do
    major=$("$client" version --format '{{.Client.Version}}' 2>/dev/null | cut -d. -f1)
    # Clients before 23 have BuildKit built in; later ones need the buildx plugin.
    if [[ $major =~ ^[0-9]+$ ]] && (( major < 23 )); then
      BUILD=(env DOCKER_BUILDKIT=1 "$client" build)
      return
    fi
  done < <(type -ap docker | awk '!seen[$0]++')
  fail "no docker client with BuildKit: install the buildx plugin"
}

debian_base() {
  if has_image "$DEBIAN_BASE" && [[ -z ${REBUILD_BASES:-} ]]; then
    log "$DEBIAN_BASE exists"
    return
  fi
  [[ $(id -u) == 0 ]] || fail "debootstrap needs root"
  if ! command -v debootstrap >/dev/null; then
    log "installing debootstrap"
    apt-get update -qq && apt-get install -y -qq debootstrap >/dev/null
  fi
  rm -rf "$BASE_DIR/rootfs"
  mkdir -p "$BASE_DIR"
  log "debootstrap $DEBIAN_SUITE (minbase) into $BASE_DIR/rootfs"
  # shellcheck disable=SC2086 # an empty mirror is no argument
  debootstrap --variant=minbase "$DEBIAN_SUITE" "$BASE_DIR/rootfs" $DEBIAN_MIRROR >"$BASE_DIR/debootstrap.log" 2>&1 \
    || { tail -20 "$BASE_DIR/debootstrap.log" >&2; fail "debootstrap"; }
  # What the slim images leave out: package caches and lists, docs, man pages, locales.
  (cd "$BASE_DIR/rootfs" && rm -rf var/cache/apt/archives/*.deb var/cache/apt/*.bin var/lib/apt/lists/* \
    usr/share/doc/* usr/share/man/* usr/share/info/* usr/share/locale/* var/log/*.log tmp/*)
  tar -C "$BASE_DIR/rootfs" --numeric-owner -c . \
    | docker import --change "LABEL $LABEL" --change 'CMD ["bash"]' --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
      - "$DEBIAN_BASE" >/dev/null
  rm -rf "$BASE_DIR/rootfs"
  log "imported $DEBIAN_BASE"
}

python_base() {
  if has_image "$PYTHON_BASE" && [[ -z ${REBUILD_BASES:-} ]]; then
    log "$PYTHON_BASE exists"
    return
  fi
  log "building $PYTHON_BASE"
  "${BUILD[@]}" --quiet --build-arg "BASE=$DEBIAN_BASE" --label "$LABEL" -t "$PYTHON_BASE" - <docker/local/python.Dockerfile >/dev/null
}

host_artifacts() {
  local bin
  for bin in rewire-proxy rewire rewire-learner; do
    [[ -x target/release/$bin ]] || fail "target/release/$bin is missing: run make build"
  done
  [[ -x $PY ]] || fail "$PY is missing: run make venv"
  "$PY" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' \
    || fail "$PY is not Python 3.11, the images' Python: its wheels would not fit"
  if [[ $WHEELS/.downloaded -nt envserver/pyproject.toml ]]; then
    log "$WHEELS is up to date"
    return
  fi
  rm -rf "$WHEELS"
  log "pip download the envserver's wheels into $WHEELS"
  # setuptools: the build backend pip needs to install envserver/ with no index.
  "$PY" -m pip download --quiet --only-binary=:all: --dest "$WHEELS" ./envserver 'setuptools>=68' wheel
  touch "$WHEELS/.downloaded"
}

image() {
  local name=$1 dockerfile=$2
  log "building $name"
  "${BUILD[@]}" --quiet -f "docker/$dockerfile" --build-arg ARTIFACTS=host \
    --build-arg "RUNTIME_IMAGE=$DEBIAN_BASE" --build-arg "PYTHON_IMAGE=$PYTHON_BASE" \
    --label "$LABEL" -t "$name" . >/dev/null
}

buildkit_build
log "building with: ${BUILD[*]}"
debian_base
python_base
host_artifacts
image rewire-envserver:local envserver.Dockerfile
image rewire-proxy:local proxy.Dockerfile
image rewire-learner:local learner.Dockerfile
docker image prune -f --filter "label=$LABEL" >/dev/null

# Each image runs its program (a host binary that does not fit the base fails here).
docker run --rm rewire-learner:local --help >/dev/null || fail "rewire-learner:local does not run"
docker run --rm rewire-proxy:local --help >/dev/null || fail "rewire-proxy:local does not run"
docker run --rm --entrypoint rewire rewire-proxy:local health --help >/dev/null || fail "rewire in rewire-proxy:local does not run"
docker run --rm rewire-envserver:local --help >/dev/null || fail "rewire-envserver:local does not run"
docker image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep -E '^rewire' >&2
