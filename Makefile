# The two commands of the README. Both create or update .venv and are idempotent.
PYTHON ?= python3
VENV ?= .venv
# Override for GPU machines, e.g. make test TORCH_SPEC='torch>=2.4'
TORCH_SPEC ?= torch==2.13.0
DEMO_PRESET ?= quick
DEMO_OUT ?= runs/demo
BIN := $(VENV)/bin

.PHONY: setup test demo lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -e ".[dev]"
	touch $@

setup: $(VENV)/.installed

test: setup
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup

demo: setup
	$(BIN)/handuq demo --preset $(DEMO_PRESET) --out $(DEMO_OUT)

lint: setup
	$(BIN)/ruff check src tests benchmarks

clean:
	rm -rf $(VENV) build src/*.egg-info
