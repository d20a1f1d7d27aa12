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

# Two workers (the CI machine has 2 cores): most tests are XLA compiles on one thread, so two
# run side by side. --dist loadfile keeps
# each test file on one worker: with the default scheduling a worker interleaves files, and
# pytest tears a module-scoped fixture down and builds it again each time it comes back (the
# collected-data fixture of test_sim_collect was built twice, 31-34 s each). 2026-12-23, 2-core
# CPU: 349 passed in 14 min 39 s with loadfile; 26 min 19 s with the default, run next (that
# run's plain tests were also 1.5-3x slower, so the machine was too: not a clean ratio).
test: lint
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

demo: install
	$(BIN)/recon demo --out demo_out

clean:
	rm -rf $(VENV) demo_out .pytest_cache
