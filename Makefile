# User commands: `make demo`, `make test` (ruff, then pytest), `make test-vcan`, `make bench`, `make fuzz`,
# `make kill-test`, `make golden` and `make lint`. All create .venv on a fresh clone.
# `make test-vcan` runs only the tests marked vcan, on a real SocketCAN vcan0, through the
# gate of tests/vcan_gate.py as `make test` does: natively where vcan0 exists (or can be
# created as root), else inside the emulated kernel of tools/vcan_vm.py (prepare it once:
# python3 tools/vcan_vm.py prepare), where only the selected tests are collected; it fails,
# rather than skips, where neither is possible. PYTEST_ARGS="--vcan-timeout S" bounds the VM.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-vcan bench golden lint fuzz kill-test

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[jit,plant,bench,plot,mdf,cluster,peers,test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/fdi-hil scenarios/paper_fig16.toml --report demo-report.json --plot demo-fig16.png

test: $(STAMP)
	$(BIN)/ruff check ecu_fdi plant_sim tests tools
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# The house style: ruff's linter and formatter (120 columns), as `make test` checks it.
lint: $(STAMP)
	$(BIN)/ruff check ecu_fdi plant_sim tests tools
	$(BIN)/ruff format --check ecu_fdi plant_sim tests tools

test-vcan: $(STAMP)
	$(BIN)/python -m pytest -m vcan --vcan-required $(PYTEST_ARGS)

# Every benchmark figure, each as a ratio against its peer measured in the same run.
bench: $(STAMP)
	$(BIN)/python tools/bench_all.py $(BENCH_ARGS)

# Rewrite the golden references of tests/test_golden.py (after a change meant to move them).
golden: $(STAMP)
	$(BIN)/python tools/golden.py regenerate

# Mutated frames through the receive path and the core (10^6 by default; FUZZ_ARGS="--frames N --seed S").
fuzz: $(STAMP)
	$(BIN)/python tools/fuzz.py $(FUZZ_ARGS)

# SIGKILL the ECU at 1,000 points of its NvM writes, then check what it restarts with (KILL_ARGS="--points N --seed S").
kill-test: $(STAMP)
	$(BIN)/python tools/nvm_kill.py $(KILL_ARGS)
