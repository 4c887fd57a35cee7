# startrack: the two commands a new user needs are `make demo` and `make test`.
# Each creates .venv (with only the system Python) and installs what it needs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.startrack-installed
# pytest-xdist: the suite is sized for 2 cores.
PYTEST_WORKERS ?= 2

.PHONY: demo test test-slow lint format bench clean install

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[test,dist,dev]"
	@touch $@

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/startrack warmup
	$(BIN)/startrack demo

# warmup first: the kernels compile once, not once per test worker.
test: $(STAMP)
	$(BIN)/startrack warmup
	$(BIN)/python -m pytest -n $(PYTEST_WORKERS) --dist loadgroup -q

# Long statistical studies (Monte Carlo runs, paper reproduction at full size).
test-slow: $(STAMP)
	$(BIN)/python -m pytest -n $(PYTEST_WORKERS) -q -m slow

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -e ".[bench]" || echo "tetra3rs unavailable: benchmarks print ours only"
	@for b in benchmarks/[!_]*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done
	$(BIN)/python benchmarks/_collect.py

clean:
	rm -rf $(VENV) demo-output .pytest_cache .ruff_cache build src/*.egg-info
