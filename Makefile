# Two entry points (see README): `make run` (main job) and `make test` (test suite).
# Both create .venv if missing and install the project into it.  torch is pinned first so that
# the CPU wheel available on this machine is used instead of a multi-GB CUDA build.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup run test bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,export]'
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(BIN)/python scripts/train.py algo=dagger

# one pytest worker per core (pytest-xdist), whole files per worker (their module fixtures
# built once): the suite is ~20 min on one core of the 2-core machines
test: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist loadfile

bench: $(STAMP)
	$(BIN)/python scripts/bench_env.py --n 3 --batch 4096

clean:
	rm -rf $(VENV) .pytest_cache
