# User commands: `make demo` and `make test`. Both create .venv on a fresh clone.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,plot,bench]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/fdi-hil scenarios/paper_fig16.toml --report demo-report.json --plot demo-fig16.png

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)
