# The two commands of the README:
#   make run    - set up (first time only) and run the main job: render and measure the default scene
#   make test   - set up (first time only) and run the test suite
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup run test bench docs clean

setup:
	@VENV=$(VENV) scripts/setup.sh

run: setup
	$(VENV)/bin/calidea demo --out out

# the suite in TEST_WORKERS processes (pytest-xdist; each has its own Dr.Jit JIT), slowest 15 listed
TEST_WORKERS ?= 2
test: setup
	$(PY) -m pytest -q -p no:cacheprovider -n $(TEST_WORKERS) --durations=15

bench: setup
	$(PY) -m pip install -q -r benchmarks/requirements.txt
	$(PY) benchmarks/run_all.py

# the API reference (docstrings), plugin pages and executed notebooks -> docs/_build/html
# (offline once the docs extra is installed; the notebooks run: ~3 min the first time on two
# shared cores, then cached in docs/_build/.jupyter_cache until a notebook changes)
docs:
	@VENV=$(VENV) EXTRAS=test,docs scripts/setup.sh
	PYTHONPATH=$(CURDIR) $(PY) -m sphinx -b html --keep-going -q docs docs/_build/html
	@echo "docs: open docs/_build/html/index.html"

clean:
	rm -rf out build *.egg-info .pytest_cache docs/_build docs/_autosummary docs/notebooks
