# The two commands of the README: `make demo` and `make test`. Everything they need is
# installed from here (Python venv with the envserver, a release build of the Rust workspace).

PYTHON ?= python3
VENV := .venv
VENV_PY := $(abspath $(VENV))/bin/python
CARGO ?= cargo
export REWIRE_PYTHON := $(VENV_PY)
export REWIRE_PROXY_BIN := $(abspath target/release/rewire-proxy)
# Small candle MLPs run faster on one thread.
export RAYON_NUM_THREADS ?= 1

.PHONY: demo test venv venv-ray ray-test build cargo-test pytest integration lint bench clean docker-images compose-demo compose-test

demo: venv build
	target/release/rewire run configs/cartpole-cancel.toml --seeds 1 --out runs/demo

test: venv build lint cargo-test pytest integration

venv: $(VENV)/.installed

$(VENV)/.installed: envserver/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV_PY) -m pip install --quiet --upgrade pip
	$(VENV_PY) -m pip install --quiet -e 'envserver[test]'
	touch $@

# The optional Ray backend of `rewire run --ray ADDRESS` (docs/ray.md): Ray and rewire-ray's
# driver in the same venv.
venv-ray: $(VENV)/.installed-ray

$(VENV)/.installed-ray: $(VENV)/.installed rewire-ray/pyproject.toml
	$(VENV_PY) -m pip install --quiet -e 'rewire-ray[test]'
	touch $@

build:
	$(CARGO) build --release --workspace --bins

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --release --workspace --all-targets -- -D warnings

cargo-test:
	$(CARGO) test --release --workspace

pytest: venv
	$(VENV_PY) -m pytest -q envserver/tests tests/test_docker.py

integration: venv build
	bash tests/integration.sh

# A Ray cluster of two nodes on this machine: a sweep on it against the local backend's, a worker
# node killed mid-run, no process left behind (tests/test_ray.py).
ray-test: venv-ray build
	$(VENV_PY) -m pytest -q -s tests/test_ray.py

# The compose demo's images without a registry: base images from Debian's packages, the host's
# release binaries and wheels (docker/images.sh says why). With a registry, `docker compose -f
# docker/docker-compose.yml build` builds the same Dockerfiles from the official images.
docker-images: venv build
	bash docker/images.sh

compose-demo: docker-images
	bash docker/compose-demo.sh

# The Docker tests (real containers): the demo end to end, and faults across containers.
compose-test: docker-images
	REWIRE_REQUIRE_DOCKER=1 $(VENV_PY) -m pytest -q -s tests/test_compose.py

bench: venv build
	target/release/rewire bench throughput --json docs/bench/throughput.json

clean:
	rm -rf $(VENV) target runs
