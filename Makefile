# One entry point for people and CI.  `make help` lists the targets.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: help venv build browser demo test test-rust test-py test-deep bench lint fmt clean

help:  ## list targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed 's/:.*## /\t/'

$(VPY):
	$(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip

$(STAMP): $(VPY) pyproject.toml
	$(VPY) -m pip install -q maturin
	$(VPY) -m pip install -q -e '.[test,bench,dev]'
	touch $(STAMP)

venv: $(STAMP)  ## create .venv and install opsim with everything it needs

build: $(STAMP)  ## rebuild the Rust extension in place (release)
	$(VENV)/bin/maturin develop --release -q

demo: build  ## run the default built-in scene, write results into out/
	$(VENV)/bin/opsim run --out out

test-rust:  ## Rust unit and integration tests
	cargo test --release -p opsim-core -q

browser:  ## headless Chromium for the viewer's end-to-end test (Debian package)
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq chromium >/dev/null; \
	  else echo "make browser: install Debian's chromium (sudo apt-get install chromium)"; exit 1; fi; }

test-py: build browser  ## Python tests
	$(VPY) -m pytest -q

test: test-rust test-py  ## the whole test suite (what CI runs, with make lint)

test-deep: build  ## property tests with hypothesis's slow profile (2,000 examples each)
	HYPOTHESIS_PROFILE=slow $(VPY) -m pytest -q tests/test_properties.py tests/test_robustness.py

bench: build  ## benchmarks: print tables, write benchmarks/results/*.json
	$(VPY) benchmarks/bench_step.py
	$(VPY) benchmarks/bench_fem.py
	$(VPY) benchmarks/bench_physical.py
	$(VPY) benchmarks/bench_calibration.py
	$(VPY) benchmarks/bench_materials.py
	$(VPY) benchmarks/bench_contact.py

lint: $(STAMP)  ## clippy -D warnings, cargo fmt --check, ruff
	cargo clippy --workspace --all-targets -q -- -D warnings
	cargo fmt --all -- --check
	$(VENV)/bin/ruff check python tests benchmarks examples
	$(VENV)/bin/ruff format --check python tests benchmarks examples

fmt:  ## format Rust and Python sources
	cargo fmt --all
	$(VENV)/bin/ruff format python tests benchmarks examples
	$(VENV)/bin/ruff check --fix python tests benchmarks examples

clean:  ## remove build outputs and the venv
	rm -rf target $(VENV) out
