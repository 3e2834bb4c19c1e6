# One-command set-up: every target creates .venv and installs the pinned tree when missing or
# when pyproject.toml / constraints.txt changed. pip only (it finds this machine's local torch).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.hoe_train-installed

# Warp's kernel cache and matplotlib's config stay inside the checkout.
export WARP_CACHE_PATH := $(CURDIR)/.cache/warp
export MPLCONFIGDIR    := $(CURDIR)/.cache/matplotlib

.PHONY: venv train test test-fast lint bench constraints clean

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev]'
	@touch $(STAMP)

venv: $(STAMP)

## The main job: stage-1 training on the built-in synthetic data (short default run).
train: $(STAMP)
	$(PY) train.py stage=1 $(ARGS)

## The whole test suite (what CI runs).
test: $(STAMP)
	$(PY) -m pytest $(ARGS)

test-fast: $(STAMP)
	$(PY) -m pytest -m "not slow" $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check hoe_train tests bench train.py

bench: $(STAMP)
	$(PY) bench/hand_model.py

## Re-pin the whole dependency tree after changing pyproject.toml.
constraints: $(STAMP)
	$(PY) -m pip freeze --exclude-editable | grep -v '^-e ' > constraints.txt

clean:
	rm -rf $(VENV) .cache .pytest_cache
