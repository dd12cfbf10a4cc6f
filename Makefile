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

.PHONY: demo test venv build cargo-test pytest integration lint bench clean

demo: venv build
	target/release/rewire run configs/cartpole.toml --seeds 1 --eps 0.5,4 --methods bilevel --out runs/demo

test: venv build lint cargo-test pytest integration

venv: $(VENV)/.installed

$(VENV)/.installed: envserver/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV_PY) -m pip install --quiet --upgrade pip
	$(VENV_PY) -m pip install --quiet -e 'envserver[test]'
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

bench: venv build
	target/release/rewire bench throughput --json docs/bench/throughput.json

clean:
	rm -rf $(VENV) target runs
