# Two entry points (README quick start): `make demo` runs the main job, `make test` runs the tests.
# Each creates .venv and installs what it needs, so a fresh machine needs only Python, pip and make.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	$(BIN)/ugv compile
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/ugv demo --out runs/demo

test: $(STAMP)
	$(BIN)/ruff check runtime tests
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/ugv bench paper --out runs/paper

clean:
	rm -rf $(VENV) runs .pytest_cache
