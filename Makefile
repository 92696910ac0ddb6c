# Quick start: `make demo` (the main job) and `make test` (the test suite), on a fresh
# machine with Python 3.11 and pip. Both create .venv and install what they need.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch is pinned to the CPU build that lies on our machines' disk (an unpinned torch pulls
# a multi-GB CUDA build); elsewhere any torch >= 2.4 works.
TORCH ?= torch==2.13.0

.PHONY: demo test lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip "setuptools>=77" wheel

$(VENV)/.dev: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q "$(TORCH)"
	$(BIN)/python -m pip install -q -e ".[dev]"
	touch $@

$(VENV)/.demo: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q "$(TORCH)"
	$(BIN)/python -m pip install -q -e ".[train,viz]"
	touch $@

# the demo exports the shipped checkpoint once (PyTorch), then runs the torch-free runtime
demo: $(VENV)/.demo
	$(BIN)/sparseworld demo

# the linter (ruff: pycodestyle, pyflakes, bugbear; settings in pyproject.toml), then the tests
test: lint
	$(BIN)/python -m pytest -q

lint: $(VENV)/.dev
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info out
