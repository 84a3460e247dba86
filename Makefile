# Two commands for a fresh machine: `make demo` (the main job) and `make test` (the suite).
# Both create .venv when it is missing. torch is pinned here, not in pyproject, so users keep
# their own build; 2.13.0 is the CPU wheel this project is developed and tested with.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH_PIN ?= torch==2.13.0
DEMO_OUT ?= quickstart-out

.PHONY: demo test test-fast install bench clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH_PIN)"
	$(PY) -m pip install -q -e ".[dev]"
	touch $@

install: $(VENV)/.installed

demo: $(VENV)/.installed
	$(VENV)/bin/sambar quickstart --out $(DEMO_OUT)

test: $(VENV)/.installed
	$(PY) -m pytest -q

test-fast: $(VENV)/.installed
	$(PY) -m pytest -q -m "not slow and not sim"

bench: $(VENV)/.installed
	$(PY) benchmarks/bench_bundle.py

clean:
	rm -rf $(DEMO_OUT) build dist *.egg-info .pytest_cache
