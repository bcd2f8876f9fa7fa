# Two commands do all the set-up: `make demo` (the simulated cell) and `make test`.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
PY := $(VENV)/bin/python

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cellctl demo

test: $(STAMP)
	$(VENV)/bin/ruff check cellctl sim_backend tests benchmarks
	$(PY) -m pytest -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check cellctl sim_backend tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info
