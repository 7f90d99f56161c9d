# quadguard: two commands do everything on a fresh machine with Python 3.11.
#   make run   - virtual environment, install, paper scenario, figures + summary.json
#   make test  - install the test extras, run the test suite (make test-studies: the long studies)
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
OUT    ?= results/paper

.PHONY: run test test-studies bench compare clean venv

$(BIN)/python:
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; install Python 3.11 or run 'make PYTHON=python3 ...'"; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml $(VENV)/.installed
	$(BIN)/python -m pip install --quiet -e '.[test,sweep,rotorpy]'
	touch $@

venv: $(VENV)/.installed

run: $(VENV)/.installed
	$(BIN)/quadguard run --scenario paper --out $(OUT)

compare: $(VENV)/.installed-test
	$(BIN)/quadguard compare --scenario paper --out results/compare

# the suite runs in WORKERS processes (pytest-xdist), each test module whole on one of
# them (an xdist group per module, tests/conftest.py); the 2-core machine it is sized
# for takes about 2x less than with one
WORKERS ?= 2

test: $(VENV)/.installed-test
	MPLBACKEND=Agg $(BIN)/python -m pytest -q -n $(WORKERS) --dist loadgroup

# the long closed-loop studies (marked `study`) that the default suite leaves out
test-studies: $(VENV)/.installed-test
	MPLBACKEND=Agg $(BIN)/python -m pytest -q -n $(WORKERS) --dist loadgroup -m study

bench: $(VENV)/.installed-test
	$(BIN)/python benchmarks/bench.py --out bench.json

clean:
	rm -rf $(VENV) results .pytest_cache
