# capsprep: every target installs what it needs first, so each one works on a fresh clone.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DEV_STAMP := $(VENV)/.installed-dev
# Where outputs go is chosen on the command line (`make demo DATAROOT=... OUT=...`), never by the
# environment: OUT, RUN, DATAROOT and VERSION are generic names that shells and schedulers already set,
# and `make clean` deletes what OUT names. An environment value of these is dropped here.
PATH_VARS := DATAROOT VERSION OUT PAPER_OUT RUN STATES_RUN TABLES TABLES_RUNS IS_EMBEDDED
$(foreach v,$(PATH_VARS),$(if $(filter environment,$(origin $v)),$(eval undefine $v)))
# The embedded default; `make demo DATAROOT=/data/sets/nuscenes VERSION=v1.0-mini` runs on yours.
EMBEDDED := data/nuscenes-synth
DATAROOT ?= $(EMBEDDED)
VERSION  ?= v1.0-trainval
# Each dataset gets its own outputs and runs, so that two dataroots never meet in one folder.
ifeq ($(abspath $(DATAROOT)),$(abspath $(EMBEDDED)))
  IS_EMBEDDED := 1
  OUT ?= data/processed
  RUN ?= runs/quick
  TABLES ?= tables
  TABLES_RUNS ?= runs/tables
else
  DATASET := $(notdir $(abspath $(DATAROOT)))-$(VERSION)
  OUT ?= data/processed-$(DATASET)
  RUN ?= runs/$(DATASET)/quick
  TABLES ?= tables/$(DATASET)
  TABLES_RUNS ?= runs/$(DATASET)/tables
endif
# The version's own splits and its test split, as the pipeline defines them (`capsprep splits`).
SPLITS = $$($(BIN)/capsprep splits --version $(VERSION))
TEST_SPLIT = $$($(BIN)/capsprep splits --version $(VERSION) --role test)
TRAIN_SPLIT = $$($(BIN)/capsprep splits --version $(VERSION) --role train)
export CAPSPREP_DATAROOT := $(abspath $(DATAROOT))
export CAPSPREP_VERSION := $(VERSION)
# OUT may be an object store's URL (s3://bucket/prefix: docs/object-storage.md), which abspath would mangle.
out_url = $(if $(findstring ://,$(1)),$(1),$(abspath $(1)))
export CAPSPREP_OUT := $(call out_url,$(OUT))
# The tables reproduce the paper's setup, so they read a store rendered at its window (pipeline/config.py's
# PAPER_WINDOW: a 20 m window at 3 px/m; the default is 40 m at 1.5), beside OUT.
PAPER_OUT ?= $(OUT)-paper
PAPER_WINDOW := --extent-m 10 --px-per-m 3

.PHONY: install synth preprocess train eval tables demo test-fast test test-slow bench bench-scale bench-peers ablate lint clean

# The runtime (what `make demo` needs) and, for the tests, benches and lint, the dev extra on top of it.
install: $(STAMP)
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --disable-pip-version-check -e .
	touch $(STAMP)
# Azurite (the Azure Storage emulator, an npm package) for the Azure tests, beside the venv; without npm the
# tests skip them and say why.
AZURITE := 3.37.0
$(DEV_STAMP): $(STAMP)
	$(BIN)/pip install -q --disable-pip-version-check -e '.[dev]'
	-command -v npm >/dev/null && npm install --prefix $(VENV)/azurite-$(AZURITE) --no-audit --no-fund --silent \
		azurite@$(AZURITE)
	touch $(DEV_STAMP)

ifeq ($(IS_EMBEDDED),1)
# The embedded nuScenes-format dataset (skipped when it is there and neither its generator nor its config,
# SynthConfig, has changed since; a new one that keeps every table the stages read keeps their outputs up to
# date, and one that does not, say a new default, makes them run again).
synth: $(DATAROOT)/SYNTH.json
$(DATAROOT)/SYNTH.json: $(wildcard pipeline/synth/*.py) pipeline/config.py | $(STAMP)
	$(BIN)/capsprep synth $(DATAROOT) --overwrite
else
synth: | $(STAMP)
	@echo "dataroot $(DATAROOT) ($(VERSION)): no synth; outputs in $(OUT), runs in $(RUN)"
endif

# `capsprep preprocess`: the plan first (each stage's entries, disk, memory and time, measured on a sample; it
# refuses to start when OUT's disk has less free than the run needs), then every stage of the version's splits.
preprocess: synth
	@$(BIN)/capsprep preprocess --workers 2
	$(BIN)/capsprep show --split $(TEST_SPLIT) --index 0

PROFILE ?= quick
FIT_ARGS ?=
# The same profile without the map encoder: what the map adds is the gap between the two.
STATES_RUN ?= $(RUN)-states

# Trains the quick profile with and without the map (each resumes an unfinished run), then evaluates
# on the version's test split (val; mini_val for v1.0-mini).
train: preprocess
	$(BIN)/capstrain fit --profile $(PROFILE) --run-dir $(RUN) $(FIT_ARGS) $$( [ -f $(RUN)/last.pt ] && echo --resume )
	$(BIN)/capstrain fit --profile $(PROFILE) --model states --run-dir $(STATES_RUN) $(FIT_ARGS) \
	  $$( [ -f $(STATES_RUN)/last.pt ] && echo --resume )
	$(MAKE) --no-print-directory eval

eval: preprocess
	$(BIN)/capsprep baselines --split $(TEST_SPLIT)
	$(BIN)/capstrain eval --run-dir $(RUN) --compare $(STATES_RUN)

# Table I (Capsule_1/rho, ResNet-50_1/rho, states only, the paper's network), Table II (the devkit's
# MTP and CoverNet on its own raster) and the cross-map and low-data tables: every row under one
# budget profile, scored on the test split beside the physics baselines. cpu: 4 epochs each, 36 rows
# in ~2.7 h on 2 cores, then the challenge table; TABLES_PROFILE=paper RASTER_RES=0.1 on a GPU. Resumes.
TABLES_PROFILE ?= cpu
TABLES_ARGS ?=
# The devkit's raster for MTP / CoverNet: 0.5 m/px (100x100) on CPU, the devkit's 0.1 (500x500) on a GPU.
RASTER_RES ?= 0.5
tables: export CAPSPREP_OUT := $(call out_url,$(PAPER_OUT))
tables: synth
	$(BIN)/capsprep preprocess --workers 2 $(PAPER_WINDOW)
	$(BIN)/capsprep baselines --split $(TEST_SPLIT)
	@for s in $(SPLITS); do $(BIN)/capsprep input-representation --split $$s --resolution $(RASTER_RES) --workers 2 || exit 1; done
	$(BIN)/capsprep trajectory-sets --split $(TRAIN_SPLIT)
	$(BIN)/capstrain tables --profile $(TABLES_PROFILE) --runs-dir $(TABLES_RUNS) --tables-dir $(TABLES) $(TABLES_ARGS)
	$(BIN)/capstrain challenge-table --split $(TEST_SPLIT) --runs-dir $(TABLES_RUNS) --tables-dir $(TABLES)

# The main job, end to end on the embedded default.
demo: install synth preprocess train

# Three loops (README, Development): test-fast while editing (the pure maths, no dataset: < 1 min),
# test before a commit (everything but `slow`: < 5 min on 2 cores), test-slow for the heavy proofs
# (whole-split devkit comparisons, kills, overfits, make demo; CI runs both).
test-fast: $(DEV_STAMP)
	$(BIN)/python -m pytest -q -m "fast and not slow" --durations=10

test: $(DEV_STAMP)
	$(BIN)/python -m pytest -q -m "not slow" --durations=25

test-slow: $(DEV_STAMP)
	$(BIN)/python -m pytest -q -m slow --durations=25; rc=$$?; [ $$rc -eq 5 ] && exit 0 || exit $$rc

# Every ratio against its reference in the same run: results/bench/make-bench.json, docs/benchmarks.md's block.
bench: preprocess $(DEV_STAMP)
	$(BIN)/python -m bench.run

# How each stage's time, memory and disk grow with the data (bench/growth.py): synth --full at each size,
# every stage in its own process, the plan checked against the run. Not part of `make test`; ~45 min on 2 cores.
SCALE_SIZES ?= 60,240,850
SCALE_WORK ?= data/bench-scale
bench-scale: $(DEV_STAMP)
	$(BIN)/python -m bench.growth --sizes $(SCALE_SIZES) --work $(SCALE_WORK) --record bench-scale

# capsprep beside trajdata 1.4.0 (bench/peers.py), which lives in its own venv with its own pins
# (numpy < 2, zarr 2): never in the project's. Not part of `make test`.
PEERS := .venv-peers
PEERS_PINS := torch==2.13.0 trajdata==1.4.0 nuscenes-devkit==1.2.0 'numpy<2' 'zarr<3' pandas==2.2.3 pyarrow==18.1.0
$(PEERS)/.installed:
	@$(PY) -m venv $(PEERS) && $(PEERS)/bin/pip install -q --disable-pip-version-check $(PEERS_PINS) \
	  > $(PEERS)/install.log 2>&1 || { echo "bench-peers: trajdata 1.4.0 could not be installed into $(PEERS)" \
	  "(see $(PEERS)/install.log)" >&2; exit 1; }
	@touch $@
bench-peers: synth $(PEERS)/.installed
	$(BIN)/python -m bench.peers --dataroot $(DATAROOT) --version $(VERSION) --peers-python $(PEERS)/bin/python --record bench-peers

# Every [ours] default of the quick profile switched on and off (bench/ablate.py) on this dataset,
# scored on the test split beside the physics baselines: runs/DATASET/ablate/ablation.md. Resumes.
ABLATE_ARGS ?= --epochs 4 --milestones 3 --seeds 0
ablate: preprocess
	$(BIN)/capsprep baselines --split $(TEST_SPLIT)
	$(BIN)/python -m bench.ablate --runs-dir $(dir $(RUN))ablate $(ABLATE_ARGS)

lint: $(DEV_STAMP)
	$(BIN)/ruff check capsprep pipeline train schemas tests bench

# Removes this dataset's outputs (OUT and the tables' PAPER_OUT), and when it is the embedded one the dataroot and
# `make train`'s two runs (made from it: a new embedded dataroot would refuse to resume them): each only when it
# holds our own marker (OUT: dataset.json, which the first stage writes; the embedded dataroot: SYNTH.json; a run:
# config.json, which fit writes first), so a folder that the tool did not make is left alone, whatever OUT, RUN or
# DATAROOT name.
clean:
	@$(call remove_ours,$(OUT),dataset.json)
	@$(call remove_ours,$(PAPER_OUT),dataset.json)
ifeq ($(IS_EMBEDDED),1)
	@$(call remove_ours,$(DATAROOT),SYNTH.json)
	@$(call remove_ours,$(RUN),config.json)
	@$(call remove_ours,$(STATES_RUN),config.json)
endif
	rm -rf .pytest_cache .ruff_cache
remove_ours = if [ -f '$(1)/$(2)' ]; then echo "rm -rf '$(1)'"; rm -rf '$(1)'; \
  elif [ -e '$(1)' ]; then echo "clean: $(1) holds no $(2), so capsprep did not make it: left alone" >&2; fi
