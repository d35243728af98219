# Two commands do all the set-up on a fresh machine:
#   make run    create .venv if missing, then run the main job (the default sweep)
#   make test   create .venv if missing, then run the test suite (the fast tier; make test-slow: the rest)
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test test-slow demo bench clean-results

$(STAMP): requirements.lock pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check --upgrade pip
	$(BIN)/python -m pip install -q --disable-pip-version-check -r requirements.lock
	$(BIN)/python -m pip install -q --disable-pip-version-check --no-deps -e .
	@# the package's bytecode, as a wheel install writes it (an editable install does not, and
	@# with PYTHONDONTWRITEBYTECODE set, as in many containers, every start compiles it: 0.1 s)
	$(BIN)/python -m compileall -q crabgait_jax
	@touch $(STAMP)

run: $(STAMP)
	$(BIN)/crabgait sweep default --out results/default

# `make test` runs the fast tier: unit tests and in-process integration tests (the README's test
# command); `make test-slow` the slow tier: end-to-end runs in fresh interpreters (the CLI, whole
# sweeps, replays, several processes); `make test TIER=ci` both but the slow tier's heavy runs
# (the benchmark, several processes and devices, MJX, every program variant: what .ci/run runs,
# in one session, where the tiers share their compiled programs); `make test TIER=all` everything
TIER ?= fast
MARK_fast := -m "not slow"
MARK_slow := -m slow
MARK_ci := -m "not heavy"
MARK_all :=
test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist worksteal --durations=15 $(MARK_$(TIER))

test-slow:
	$(MAKE) test TIER=slow

demo: $(STAMP)
	$(BIN)/crabgait demo --out results/demo

bench: $(STAMP)
	$(BIN)/crabgait bench --out results/bench

clean-results:
	rm -rf results
