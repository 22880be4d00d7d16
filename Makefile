# wsr-gtsam: everything runs inside the project's own .venv, made from pyproject.toml.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
RESULT ?= results/paper_900x1800

.PHONY: setup demo test bench lint recordings clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev,cluster]'
	touch $(STAMP)

demo: setup
	$(BIN)/wsr optimize recordings/paper_900x1800.mcap --out $(RESULT)

test: setup
	$(BIN)/pytest

bench: setup
	$(BIN)/python -m benchmarks.run $(if $(QUICK),--quick,)

recordings: setup
	$(BIN)/python -m wsr_gtsam.sim.recordings

lint: setup
	$(BIN)/ruff format --check wsr_gtsam drivers tests benchmarks tools
	$(BIN)/ruff check wsr_gtsam drivers tests benchmarks tools
	$(BIN)/mypy
	$(BIN)/python tools/check_imports.py wsr_gtsam drivers

clean:
	rm -rf $(VENV) results .pytest_cache .mypy_cache .ruff_cache build *.egg-info
