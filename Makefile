# Both targets bootstrap .venv on a machine that has only Python 3.11.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: reproduce test lint bench-deps clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

reproduce: $(STAMP)
	$(BIN)/koopman-uq reproduce --out runs/paper

# the suite on two processes, a test file per process at a time (its module fixtures, e.g. the quick
# reproduction, run once): 270 -> 211 s on 2 cores
TEST_PROCESSES ?= 2

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest -n $(TEST_PROCESSES) --dist loadfile

lint: $(STAMP)
	$(BIN)/ruff check .

# Baselines for benchmarks/ (never dependencies of the package): pykoopman pins old numpy, scipy,
# scikit-learn and torch, so it and pydmd go in without their pins, plus what they import at run time
# (pkg_resources comes from setuptools < 81).
bench-deps: $(STAMP)
	$(BIN)/pip install --quiet -c constraints.txt scikit-learn derivative optht prettytable "setuptools<81"
	$(BIN)/pip install --quiet --no-deps "pykoopman==1.2.1" "pydmd>0.4,<=0.4.1"

clean:
	rm -rf $(VENV) runs
