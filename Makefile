# hmt: one command sets up and runs the demo, one sets up and runs the tests.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.hmt-setup

.PHONY: setup system demo test test-slow bench lint zoo-table screenshots clean

$(STAMP): pyproject.toml setup.py plugins/hmt_zoo/pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade "pip>=23" "setuptools>=64" wheel
	# the CPU build of torch first (a bare `torch` requirement would pull a multi-GB CUDA build)
	$(BIN)/python -m pip install -q "torch==2.13.0"
	$(BIN)/python -m pip install -q --no-build-isolation -e ".[sweep,test]" -e plugins/hmt_zoo
	touch $(STAMP)

setup: $(STAMP)

system:                ## the firmware tests' toolchain: avr-gcc, avr-libc, simavr (apt-get as root; else one line)
	@sh scripts/setup-system.sh

demo: setup            ## record, train, evaluate and drive on the simulator (the main job)
	$(BIN)/hmt demo

test: setup system     ## the default suite (< 15 min on 2 cores)
	$(BIN)/python -m pytest -q -n 2

test-slow: setup       ## the slow tests only
	$(BIN)/python -m pytest -q -m slow

bench: setup
	$(BIN)/python -m benchmarks

lint: setup            ## ruff, and the layering contracts of pyproject.toml (also checked by make test)
	$(BIN)/ruff check hmt_core plugins tests benchmarks
	$(BIN)/lint-imports

screenshots: setup system   ## docs/img/view-*.png and monitor.png, taken by the browser tests (docs/view.md)
	HMT_SCREENSHOTS=docs/img $(BIN)/python -m pytest -q tests/test_view.py tests/test_monitor.py

zoo-table: setup       ## the README's model table
	$(BIN)/hmt summary all=true readme=README.md

clean:
	rm -rf $(VENV) outputs multirun .pytest_cache
