# make train: TATD3 on BipedalWalker-v3, the paper's protocol with TD3's defaults (+experiment=paper_normal).  make test: the test suite (make test-fast: its unit tier, about a minute).
# Both create .venv if it is missing and install everything, torch's CPU build first.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH := torch==2.13.0

.PHONY: install train test test-fast lint bench clean

# torch's CPU wheel: where this machine keeps it on disk (pip's find-links already names it).
WHEELS := $(if $(wildcard /opt/wheels),--find-links /opt/wheels)

$(BIN)/python:
	$(PY) -m venv $(VENV) || python3 -m venv $(VENV)

# uv resolves and unpacks in parallel (about half of pip's minute and a half here) and writes
# the bytecode pip would; pip, torch first, where uv cannot be had.
$(STAMP): pyproject.toml | $(BIN)/python
	( $(BIN)/pip install -q uv && $(BIN)/uv pip install -q --python $(BIN)/python \
	    --compile-bytecode $(WHEELS) $(TORCH) -e ".[dev,ray]" ) || \
	( $(BIN)/pip install -q $(TORCH) && $(BIN)/pip install -q -e ".[dev,ray]" )
	touch $(STAMP)

install: $(STAMP)

train: $(STAMP)
	$(BIN)/tatd3 train +experiment=paper_normal $(ARGS)

# compileall: bytecode for the package every test process imports (with
# PYTHONDONTWRITEBYTECODE=1, as here, each of them would compile it anew: 0.12 s of a core,
# a few hundred times a suite).
test: $(STAMP)
	$(BIN)/ruff check tatd3 tests experiments
	$(BIN)/python -m compileall -q tatd3
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

# The unit tier: every test not marked slow (no training past a few hundred steps, no
# servers, no sweeps), for the edit-test loop; `make test` runs it too.
test-fast: $(STAMP)
	$(BIN)/ruff check tatd3 tests experiments
	$(BIN)/python -m compileall -q tatd3
	$(BIN)/python -m pytest -q -m "not slow" $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check tatd3 tests experiments
	$(BIN)/ruff format --check tatd3 tests experiments

bench: $(STAMP)
	$(BIN)/pip install -q -e ".[bench]"
	$(BIN)/tatd3 bench $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache
