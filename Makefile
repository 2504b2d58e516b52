# Two entry points (see README): `make run` (main job) and `make test` (test suite).
# Both create .venv if missing and install the project into it.  torch is pinned first so that
# the CPU wheel is used instead of a multi-GB CUDA build.
#
# The project needs Python 3.11: PY names the interpreter (default: the first of python3.11,
# python3 that is 3.11).  `make test PY=/path/to/python3.11` picks another one.
PY ?= $(shell for p in python3.11 python3; do \
	  if $$p -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' >/dev/null 2>&1; then \
	    command -v $$p; break; fi; done)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# pip's progress: one line per package (-q hid a ~10 min install)
PIP_FLAGS ?= --progress-bar off

PYVER := $(if $(PY),$(shell $(PY) -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null))

.PHONY: setup run test bench report clean

# $(error) stops make with one line, and only when the venv has to be made
$(BIN)/python:
	$(if $(filter 3.11,$(PYVER)),,$(error Python 3.11 is needed to create $(VENV): $(if $(PY),PY=$(PY) is $(if $(PYVER),Python $(PYVER),not a working interpreter),neither python3.11 nor python3 is Python 3.11); install Python 3.11 with its venv module, or pass PY=/path/to/python3.11))
	@echo "creating $(VENV) with $(PY) (Python $(PYVER))"
	$(PY) -m venv $(VENV)
	$(BIN)/pip install $(PIP_FLAGS) --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	@echo "installing torch (CPU) and the project with its dev and export extras: about 10 min on a fresh machine"
	$(BIN)/pip install $(PIP_FLAGS) torch==2.13.0
	$(BIN)/pip install $(PIP_FLAGS) -e '.[dev,export]'
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(BIN)/python scripts/train.py algo=dagger

# one pytest worker per core (pytest-xdist), whole files per worker (their module fixtures
# built once): the suite is ~20 min on one core of the 2-core machines
test: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist loadfile

bench: $(STAMP)
	$(BIN)/python scripts/bench_env.py arm=n3 batch=4096

# every generated table of README.md, models/README.md and docs/results.md from its JSON, and
# every registered figure redrawn and stamped (tests/test_report.py checks both)
report: $(STAMP)
	$(BIN)/python scripts/report.py figures=true

clean:
	rm -rf $(VENV) .pytest_cache
