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
# SEGMENTER=deeplab: stage 1 runs our own DeepLab (stages.deeplab.yaml, the default drive) instead
# of the oracle; the model is trained and exported first (`make segmenter`) where it is missing.
SEGMENTER ?= oracle
SEGMENTER_MODEL := data/models/deeplab_sim.ts
ifeq ($(SEGMENTER),deeplab)
ifneq ($(DATASET),default)
$(error SEGMENTER=deeplab labels the default drive (stages.deeplab.yaml); for DATASET=$(DATASET) write a config with base: stages.$(DATASET).yaml and stages.deeplab.yaml's stages.segment)
endif
CONFIG ?= stages.deeplab.yaml
MODEL := $(SEGMENTER_MODEL)
else
MODEL :=
endif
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

.PHONY: setup labels simulate segmenter test bench train evaluate status dag verify push pull datasets clean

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

labels: setup $(DRIVES) $(MODEL)
	$(PY) -m pipeline run --config $(CONFIG)

# stage 1's own DeepLab: simulate the reserved drives, train, export data/models/deeplab_sim.ts,
# score it on held-out drives (data/runs/segmenter/); a finished run is not retrained
segmenter: setup
	$(PY) -m model.segmenter all --config stages.deeplab.yaml

$(SEGMENTER_MODEL): | setup
	$(PY) -m model.segmenter all --config stages.deeplab.yaml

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
	rm -rf data/work data/work-deeplab data/shards data/runs
