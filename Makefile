# Two commands do everything on a fresh machine:
#   make reproduce   creates .venv, installs the package and reproduces Table II
#   make test        creates .venv, installs the package and runs the test suite
#   make test-torch TORCH=torch==2.14.1   the suite under another torch (its own venv)
#   make test-torchrl                      the suite under torchrl 0.14 (its own venv)
# Bring your own torch: `make TORCH_SPEC= VENV=/path/to/venv-with-torch test`.
PYTHON ?= python3
VENV ?= .venv
# A pinned CPU build (on this machine's disk); a bare `torch` would pull a multi-GB CUDA build.
TORCH_SPEC ?= torch==2.13.0
# The newest torchrl and tensordict tested (pyproject.toml admits 0.14 and 0.15; empty: pip's choice).
TORCHRL_SPEC ?= torchrl==0.15.0 tensordict==0.15.7
OUT ?= results
BIN := $(VENV)/bin

.PHONY: install test test-torch test-torchrl test-slow reproduce bench lint clean

$(BIN)/hysteretic-torchrl: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q $(TORCH_SPEC) $(TORCHRL_SPEC) -e ".[test]"
	touch $@

install: $(BIN)/hysteretic-torchrl

# The suite on every core (pytest-xdist): about half the time of one process on 2 cores; an
# idle worker takes tests queued for the other (worksteal), so no long test ends the run alone.
test: install
	$(BIN)/python -m pytest -n auto --dist worksteal

# The suite under another torch, in a venv of its own: `make test-torch TORCH=torch==2.14.1`.
TORCH ?= torch==2.14.1
test-torch:
	$(MAKE) VENV=.venv-$(subst ==,-,$(TORCH)) TORCH_SPEC="$(TORCH)" test

# The suite under the other tested torchrl and tensordict, in a venv of its own.
TORCHRL ?= torchrl==0.14.1 tensordict==0.14.3
test-torchrl:
	$(MAKE) VENV=.venv-$(subst ==,-,$(firstword $(TORCHRL))) TORCHRL_SPEC="$(TORCHRL)" test

test-slow: install
	$(BIN)/python -m pytest -m slow

reproduce: install
	$(BIN)/hysteretic-torchrl reproduce table2 --out $(OUT)

bench: install
	$(BIN)/python benchmarks/table2_throughput.py

lint: install
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
