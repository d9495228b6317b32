# Every target sets up .venv first, so a fresh clone needs nothing installed by hand.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
BENCH_STAMP := $(VENV)/.installed-reference

.PHONY: setup demo test test-slow test-all lint typecheck pytest docs bench lerobot test-lerobot clean

$(STAMP): pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip==25.3
	$(BIN)/python -m pip install --quiet -c requirements.lock -e '.[dev,ray,docs]'
	touch $(STAMP)

# The benchmarks also install the optional PyTorch/torchcde reference they compare to.
$(BENCH_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -c requirements.lock -e '.[dev,ray,docs,reference]'
	touch $(BENCH_STAMP)

# LeRobot's pins (torch < 2.11, numpy < 2.3) exclude the main environment's, so the
# [lerobot] extra has an environment and a lock of its own (about 9 GB: PyPI's torch
# 2.9.1 is a CUDA build).
LEROBOT_VENV := .venv-lerobot
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed

$(LEROBOT_STAMP): pyproject.toml requirements-lerobot.lock
	test -x $(LEROBOT_VENV)/bin/python || $(PYTHON) -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/python -m pip install --quiet --upgrade pip==25.3
	$(LEROBOT_VENV)/bin/python -m pip install --quiet -c requirements-lerobot.lock -e '.[dev,lerobot]'
	touch $(LEROBOT_STAMP)

setup: $(STAMP)

lerobot: $(LEROBOT_STAMP)

# The round trips through the real lerobot package; here a missing lerobot fails
# rather than skips.
test-lerobot: $(LEROBOT_STAMP)
	INFUSER_REQUIRE_LEROBOT=1 MUJOCO_GL=egl $(LEROBOT_VENV)/bin/python -m pytest -q tests/test_lerobot.py

demo: $(STAMP)
	MUJOCO_GL=egl $(BIN)/infuser demo --out runs/demo

lint: $(STAMP)
	$(BIN)/ruff check infuser tests benchmarks
	$(BIN)/ruff format --check infuser tests benchmarks

typecheck: $(STAMP)
	$(BIN)/mypy infuser

# Two workers, one per core of the 2-core machines the suite is sized for; whole
# files to a worker, as several share a module-scoped grid or dataset fixture.
TEST_WORKERS ?= 2
PYTEST := MUJOCO_GL=egl $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# The quick tier: everything not marked slow (pyproject.toml's markers). pytest
# exits 5 when a marker selects nothing, and make fails on it.
pytest: $(STAMP)
	$(PYTEST) -m "not slow" --durations=15

# The slow tier: training runs, grids, real processes killed, Ray, soaks.
test-slow: $(STAMP)
	$(PYTEST) -m slow --durations=25

# README: `make test` after every change, `make test-all` before a push.
test: lint typecheck pytest

test-all: test test-slow test-lerobot docs

# The documentation site, warnings as errors (mkdocs.yml: strict).
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet

bench: $(BENCH_STAMP)
	MUJOCO_GL=egl $(BIN)/python -m benchmarks.run
	$(BIN)/python -m benchmarks.controller_soak

clean:
	rm -rf $(VENV) $(LEROBOT_VENV) runs site .pytest_cache .mypy_cache .ruff_cache
