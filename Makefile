# Two commands for a fresh machine with Python 3.11: `make demo` and `make test`.
# Both create or update .venv/ with the pinned install line; a stamp skips the install
# when pyproject.toml has not changed.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
INSTALL := "torch==2.13.0" -e ".[dev]"

.PHONY: demo test lint bench install clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(INSTALL)
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/rebar demo

test: $(STAMP)
	$(BIN)/ruff check .
	SDL_VIDEODRIVER=dummy $(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_env.py
	$(BIN)/python benchmarks/bench_verify.py

clean:
	rm -rf $(VENV) .pytest_cache
