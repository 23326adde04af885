# The two commands of the README:
#   make run    - set up (first time only) and run the main job: render and measure the default scene
#   make test   - set up (first time only) and run the test suite
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup run test bench clean

setup:
	@VENV=$(VENV) scripts/setup.sh

run: setup
	$(VENV)/bin/calidea demo --out out

test: setup
	$(PY) -m pytest -q -p no:cacheprovider

bench: setup
	$(PY) -m pip install -q -r benchmarks/requirements.txt
	$(PY) benchmarks/run_all.py

clean:
	rm -rf out build *.egg-info .pytest_cache
