# castigliano — two commands set everything up: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	@touch $(STAMP)

demo: $(STAMP)  ## install, then run the main job on the built-in exoskeleton
	$(VENV)/bin/castigliano demo

test: $(STAMP)  ## install, then run the test suite
	$(PY) -m pytest -q

bench: $(STAMP)  ## speed benchmarks (prints its figures)
	$(PY) benchmarks/speed.py
	$(PY) benchmarks/long_log.py
	$(PY) benchmarks/validate_long.py
	$(PY) benchmarks/bag_read.py
	$(PY) benchmarks/export_mcap.py --minutes 6

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info .pytest_cache
