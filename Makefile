# Two entry points (see README): `make demo` and `make test`. Both create .venv and install on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint bench compile clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest

demo: $(STAMP)
	$(BIN)/python -m client.demo

bench: $(STAMP)
	$(BIN)/python -m bench.train_throughput

# This machine's ahead-of-time compiled trunks for the newest version of every shipped model (a few minutes
# each on two cores; docs/BENCHMARKS.md). Plans use them from then on; without them the trunks run eager.
compile: $(STAMP)
	$(BIN)/python -m compdiffuser.compiled build models

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
