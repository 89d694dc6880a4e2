# Two commands for a newcomer: `make labels` (set up, simulate the default drive if missing,
# run the four stages, write and verify shards) and `make test`. Every target sets up first;
# setup is idempotent (re-runs only when pyproject.toml changes).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
# DATASET=default: stages.yaml and the one default drive; DATASET=<name>: stages.<name>.yaml,
# whose dataset.simulate drives `pipeline run` simulates itself, on its Dask cluster
# (e.g. `make labels DATASET=town`: 16 drives labelled as one dataset).
DATASET ?= default
SIM    ?= data/raw/sim-default
SIM_SECONDS ?= 40
SIM_SEED    ?= 0
ifeq ($(DATASET),default)
CONFIG ?= stages.yaml
DRIVES := $(SIM)/radar.timestamps
else
CONFIG ?= stages.$(DATASET).yaml
DRIVES :=
endif

.PHONY: setup labels simulate test bench train evaluate status dag verify push pull datasets clean

setup: $(VENV)/.installed

# torch first, pinned: 2.13.0 is the CPU build on this disk; an open range would pull CUDA.
$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e '.[dev]'
	touch $@

# The simulator writes into a temporary folder and renames it into place when complete,
# so the presence of radar.timestamps means a whole drive.
$(SIM)/radar.timestamps: | setup
	$(PY) -m pipeline simulate --out $(SIM) --preset default --seconds $(SIM_SECONDS) --seed $(SIM_SEED)

simulate: setup $(DRIVES)
ifneq ($(DATASET),default)
	$(PY) -m pipeline simulate --config $(CONFIG)
endif

labels: setup $(DRIVES)
	$(PY) -m pipeline run --config $(CONFIG)

# verbs that take only the config: `make status` is `python -m pipeline status --config $(CONFIG)`
CONFIG_VERBS := status dag push pull datasets
$(CONFIG_VERBS): setup
	$(PY) -m pipeline $@ --config $(CONFIG)

verify: setup
	$(PY) -m pipeline verify $$($(PY) -c "from pipeline.config import load_config;print(load_config('$(CONFIG)', check_paths=False).dataset_dir)")

test: setup
	$(PY) -m pytest

bench: setup
	$(PY) tests/bench/run.py

train: labels
	$(PY) -m model.train --config $(CONFIG)

evaluate: setup
	$(PY) -m model.evaluate --config $(CONFIG)

clean:
	rm -rf data/work data/shards data/runs
