# One-command set-up: every target creates .venv when missing and installs what it needs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP_RUN := $(VENV)/.stamp-run
STAMP_ALL := $(VENV)/.stamp-all

.PHONY: demo test test-demos lint bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# Runtime + simulator: enough for the demo.
$(STAMP_RUN): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[sim]'
	touch $@

# Everything the whole test suite needs (sim, train with CPU torch, dev tools).
$(STAMP_ALL): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[sim,train,dev,hw,viz,physics,zenoh]'
	touch $@ $(STAMP_RUN)

demo: $(STAMP_RUN)
	$(BIN)/freesn swarm --scenario fig9

test: $(STAMP_ALL)
	$(BIN)/python -m pytest

# The whole demonstrations through the real swarm (fig18's four rolls: ~6 min on one core);
# marked `demo`, deselected by `make test` (pyproject.toml addopts) for CI's time budget.
test-demos: $(STAMP_ALL)
	$(BIN)/python -m pytest -m demo

lint: $(STAMP_ALL)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy protocol freesn_agent freesn_coordinator freesn_sim freesn_lab

# Benchmarks also install the `bench` extra (GTSAM, the fusion anchor).
$(VENV)/.stamp-bench: $(STAMP_ALL)
	$(BIN)/pip install --quiet -e '.[sim,train,dev,hw,bench]'
	touch $@

bench: $(VENV)/.stamp-bench
	$(BIN)/python -m bench

clean:
	rm -rf $(VENV) build *.egg-info
