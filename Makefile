# Two commands do all the set-up on a fresh machine:
#   make demo   train CSRL on CSRL/PickupPlace-v0 and show the result
#   make test   run the test suite (fast by default; `make test-all` adds the slow ones)
#   make docs   build the documentation site into docs/_build/html (warnings are errors)
# Each target installs only what its job needs (an extra of pyproject.toml) into the one .venv:
# `make demo` the package and matplotlib, `make test` the test extra, `make docs` the docs extra,
# `make benchmark` the benchmark extra, `make dev` every extra.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# Where the first install takes torch from. Empty: the machine's usual index (on this
# project's machines a local CPU wheel of this version). PyPI's Linux wheel is the CUDA
# build, several GB: elsewhere create .venv with PyTorch's CPU index,
#   make demo TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
TORCH_INDEX_URL ?=

.PHONY: demo test test-all docs benchmark bench-speed bench-speed-check dev clean

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	# torch first, pinned, so that the project's install below finds it in place.
	$(BIN)/pip install torch==2.13.0 $(if $(TORCH_INDEX_URL),--index-url $(TORCH_INDEX_URL))

# One stamp per extra, remade when pyproject.toml changes; installing one extra keeps the others.
$(VENV)/.installed-%: $(BIN)/activate pyproject.toml
	$(BIN)/pip install -e ".[$*]"
	touch $@

demo: $(VENV)/.installed-plot
	$(BIN)/csrl-train --env CSRL/PickupPlace-v0 --timesteps 50000 --tensorboard-log runs --out results

# -n auto: one pytest worker per core (pytest-xdist), handed one test at a time (--maxschedchunk 1:
# the slow tests come first, see tests/conftest.py); a bare `pytest` runs in one process.
test: $(VENV)/.installed-test
	$(BIN)/python -m pytest -n auto --maxschedchunk 1

test-all: $(VENV)/.installed-test
	$(BIN)/python -m pytest -n auto --maxschedchunk 1 -m "slow or not slow" --durations=25

docs: $(VENV)/.installed-docs
	$(BIN)/sphinx-build -W --keep-going -b html docs docs/_build/html

benchmark: $(VENV)/.installed-benchmark
	$(BIN)/csrl-benchmark --suite fig6 --seeds 10 --workers 2

# CSRL's learn against stepping the env with random actions (make_vec_env), CPU time per step
bench-speed: $(VENV)/.installed-plot
	$(BIN)/python -m sb3_csrl.benchmark.speed

# CI's guard: the median ratio of two seeds at most MAX_SPEED_RATIO (measured in one run: see the README).
# The ratio moves with the machine: the same commit measured 3.8 and 5.3-5.7 on two days here
# (docs/RESULTS.md, Speed), so the limit is about 1.4 times the highest of today's code
# (2.4-2.6 on 2026-12-24, evening).
MAX_SPEED_RATIO ?= 3.6
bench-speed-check: $(VENV)/.installed-plot
	$(BIN)/python -m sb3_csrl.benchmark.speed --seeds 1,2 --max-ratio $(MAX_SPEED_RATIO)

# every extra: the tests, the docs, the benchmark, rl-zoo and Ray
dev: $(VENV)/.installed-dev

clean:
	rm -rf $(VENV) runs results .pytest_cache *.egg-info docs/_build docs/_generated
