# Two commands for a fresh machine: `make demo` (the main job) and `make test` (the suite).
# Both create .venv when it is missing. torch is pinned here, not in pyproject, so users keep
# their own build; 2.13.0 is the CPU wheel this project is developed and tested with.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH_PIN ?= torch==2.13.0
DEMO_OUT ?= quickstart-out
# The exact versions the set-up installs (requirements/lock/, made by .ci/lock.sh); pyproject.toml
# keeps ranges for users. `make test-latest` (or LOCK=) installs the newest releases instead.
LOCK ?= requirements/lock/main.txt
CONSTRAINTS := $(if $(LOCK),-c $(LOCK))

.PHONY: demo test test-fast test-latest install bench clean

$(VENV)/.installed: pyproject.toml $(LOCK)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip $(CONSTRAINTS)
	$(PY) -m pip install -q "$(TORCH_PIN)" $(CONSTRAINTS)
	$(PY) -m pip install -q -e ".[dev]" $(CONSTRAINTS)
	touch $@

install: $(VENV)/.installed

# The portable CPU setting (sambar_artifacts/machine.py): the AVX2 kernels on every x86 machine, so
# the numbers of docs/quickstart.md come out the same on AVX2 and AVX-512 CPUs.
PORTABLE_CPU_ENV := ATEN_CPU_CAPABILITY=avx2 MKL_CBWR=AVX2,STRICT ONEDNN_MAX_CPU_ISA=AVX2

demo: $(VENV)/.installed
	$(PORTABLE_CPU_ENV) $(VENV)/bin/sambar quickstart --out $(DEMO_OUT)

test: $(VENV)/.installed
	$(PY) -m pytest -q

# Not a gate: the suite and the Hub 1.x lane against the newest releases the ranges allow, in a
# venv of its own, so an upgrade is taken on purpose (then .ci/lock.sh, committed on its own).
test-latest:
	bash .ci/test-latest.sh

test-fast: $(VENV)/.installed
	$(PY) -m pytest -q -m "not slow and not sim"

bench: $(VENV)/.installed
	$(PY) benchmarks/bench_bundle.py

clean:
	rm -rf $(DEMO_OUT) build dist *.egg-info .pytest_cache
