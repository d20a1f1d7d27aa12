# recon_jax: `make demo` runs the main job on an embedded default, `make test` runs lint + tests.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test demo lint format clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e ".[dev]"
	touch $(STAMP)

lint: install
	$(BIN)/ruff check recon_jax tests experiments
	$(BIN)/ruff format --check recon_jax tests experiments

format: install
	$(BIN)/ruff format recon_jax tests experiments
	$(BIN)/ruff check --fix recon_jax tests experiments

# Two workers (the CI machine has 2 cores): most tests are XLA compiles on one thread, so the
# suite runs in ~9 min instead of ~14 (measured on the 2-core machine).
test: lint
	$(BIN)/python -m pytest -q -n 2

demo: install
	$(BIN)/recon demo --out demo_out

clean:
	rm -rf $(VENV) demo_out .pytest_cache
