# capsprep: every target installs what it needs first, so each one works on a fresh clone.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DATAROOT ?= data/nuscenes-synth
OUT     ?= data/processed
SPLITS  := train train_val val mini_train mini_val
export CAPSPREP_DATAROOT := $(abspath $(DATAROOT))
export CAPSPREP_OUT := $(abspath $(OUT))

.PHONY: install synth preprocess train eval demo test test-slow bench lint clean

install: $(STAMP)
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --disable-pip-version-check -e '.[dev]'
	touch $(STAMP)

# The embedded nuScenes-format dataset (skipped when it is already there).
synth: $(DATAROOT)/v1.0-mini/scene.json
$(DATAROOT)/v1.0-mini/scene.json: | $(STAMP)
	$(BIN)/capsprep synth $(DATAROOT) --overwrite

preprocess: synth
	@for s in $(SPLITS); do $(BIN)/capsprep tracks --split $$s || exit 1; done
	@for s in $(SPLITS); do $(BIN)/capsprep states --split $$s || exit 1; done
	@for s in $(SPLITS); do $(BIN)/capsprep render --split $$s --workers 2 || exit 1; done
	$(BIN)/capsprep show --split val --index 0

RUN     ?= runs/quick
PROFILE ?= quick
# The same profile without the map encoder: what the map adds is the gap between the two.
STATES_RUN ?= $(RUN)-states

# Trains the quick profile with and without the map (each resumes an unfinished run), then evaluates on val.
train: preprocess
	$(BIN)/capstrain fit --profile $(PROFILE) --run-dir $(RUN) $$( [ -f $(RUN)/last.pt ] && echo --resume )
	$(BIN)/capstrain fit --profile $(PROFILE) --model states --run-dir $(STATES_RUN) \
	  $$( [ -f $(STATES_RUN)/last.pt ] && echo --resume )
	$(MAKE) --no-print-directory eval

eval: preprocess
	$(BIN)/capsprep baselines --split val
	$(BIN)/capstrain eval --run-dir $(RUN) --compare $(STATES_RUN)

# The main job, end to end on the embedded default.
demo: install synth preprocess train

test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow; rc=$$?; [ $$rc -eq 5 ] && exit 0 || exit $$rc

bench: preprocess
	$(BIN)/python -m bench.run

lint: $(STAMP)
	$(BIN)/ruff check pipeline train schemas tests bench

clean:
	rm -rf $(OUT) $(DATAROOT) .pytest_cache .ruff_cache
