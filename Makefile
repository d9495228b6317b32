# Every target sets up .venv first, so a fresh clone needs nothing installed by hand.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
BENCH_STAMP := $(VENV)/.installed-reference

.PHONY: setup demo test lint typecheck pytest bench clean

$(STAMP): pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip==25.3
	$(BIN)/python -m pip install --quiet -c requirements.lock -e '.[dev,ray]'
	touch $(STAMP)

# The benchmarks also install the optional PyTorch/torchcde reference they compare to.
$(BENCH_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -c requirements.lock -e '.[dev,ray,reference]'
	touch $(BENCH_STAMP)

setup: $(STAMP)

demo: $(STAMP)
	MUJOCO_GL=egl $(BIN)/infuser demo --out runs/demo

lint: $(STAMP)
	$(BIN)/ruff check infuser tests benchmarks
	$(BIN)/ruff format --check infuser tests benchmarks

typecheck: $(STAMP)
	$(BIN)/mypy infuser

pytest: $(STAMP)
	MUJOCO_GL=egl $(BIN)/python -m pytest -q

test: lint typecheck pytest

bench: $(BENCH_STAMP)
	MUJOCO_GL=egl $(BIN)/python -m benchmarks.run
	$(BIN)/python -m benchmarks.controller_soak

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
