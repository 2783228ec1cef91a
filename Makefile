# endo-drake: `make test` and `make demo` work on a fresh clone (they create .venv/ first).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.endo_drake_installed
TORCH := torch==2.13.0

.PHONY: test demo demo-servo lint bench venv clean

venv: $(STAMP)

# torch goes first, pinned: a bare `torch` requirement would pull a multi-GB CUDA build.
$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH)
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[test]'
	@touch $@

test: $(STAMP)
	MPLBACKEND=Agg $(BIN)/python -m pytest -q

# The main job: the closed loop with the full vision pipeline in the simulated trainer.
demo: $(STAMP)
	MPLBACKEND=Agg $(BIN)/endo-drake simulate --out analysis/out/simulate
	@echo "open analysis/out/simulate/index.html (the run: its view, plots, replay); report: analysis/out/simulate/report.json"

# The paper's comparison of the servo laws (the first demo).
demo-servo: $(STAMP)
	MPLBACKEND=Agg $(BIN)/endo-drake analyze vs-methods --out analysis/out/vs_methods

bench: $(STAMP)
	$(BIN)/endo-drake bench --json analysis/out/bench.json

lint: $(STAMP)
	$(BIN)/ruff check endo_drake tests analysis

clean:
	rm -rf $(VENV) analysis/out .pytest_cache .ruff_cache
