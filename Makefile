# The two commands of the README. Each bootstraps .venv first (scripts/bootstrap.sh).
SHELL := /bin/bash
PY := .venv/bin/python
# The import contracts of pyproject.toml [tool.importlinter] (layers, no cycles); no cache file left behind.
LINT_IMPORTS := .venv/bin/lint-imports --no-cache --no-logo
export PYTHONDONTWRITEBYTECODE := 1
# One pytest-xdist worker per core; a test file stays on one worker (its module fixtures are built once).
# `make test WORKERS=0` runs the suite in one process.
WORKERS ?= auto
XDIST := $(if $(filter 0,$(WORKERS)),,-n $(WORKERS) --dist loadfile)

.PHONY: demo test test-full lint bench venv lock clean

venv:
	@bash scripts/bootstrap.sh

demo: venv
	@$(PY) -m console.cli demo

test:
	@bash scripts/bootstrap.sh --test
	@$(PY) -m ruff check --quiet .
	@out=$$($(LINT_IMPORTS) 2>&1) || { echo "$$out"; exit 1; }  # quiet when every contract is kept
	@$(PY) -m pytest -q $(XDIST) 2>&1 | grep -v -E '^nanobind: leaked|^ - leaked|^nanobind: this is likely|^nanobind: ' ; exit $${PIPESTATUS[0]}

# make test plus the full-size versions of the count-sized heavy tests (the fuzz at 2010 actions).
test-full:
	@bash scripts/bootstrap.sh --test
	@$(PY) -m pytest -q --full $(XDIST) 2>&1 | grep -v -E '^nanobind: leaked|^ - leaked|^nanobind: this is likely|^nanobind: ' ; exit $${PIPESTATUS[0]}

# Re-pin every package (requirements.lock) from a clean install, after a dependency changed in pyproject.toml.
lock:
	@bash scripts/lock.sh

lint: venv
	@$(PY) -m ruff check .
	@$(LINT_IMPORTS)

bench: venv
	@$(PY) -m console.cli bench sim

clean:
	rm -rf .venv build *.egg-info
