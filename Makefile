# pcground: set-up, demo and tests on a fresh machine (Debian/Ubuntu, Python >= 3.10, root).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
export NUMBA_CACHE_DIR ?= $(CURDIR)/.numba_cache
# Open3D bundles an old TBB: keep numba off it.
export NUMBA_THREADING_LAYER ?= workqueue

.PHONY: setup demo test lint bench results clean

$(VENV)/.installed: setup.cfg pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
	  if command -v apt-get >/dev/null 2>&1; then \
	    echo "installing libusb-1.0-0 (needed by open3d)"; \
	    (apt-get install -y -qq libusb-1.0-0 || (apt-get update -qq && apt-get install -y -qq libusb-1.0-0)); \
	  else echo "warning: libusb-1.0 missing and no apt-get; open3d may fail to import"; fi; \
	fi
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# the CPU wheel first: an open torch requirement would pull a multi-GB CUDA build
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,peers]'
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(VENV)/bin/pcground demo --out results/demo

test: setup
	$(PY) -m pytest -q -p no:cacheprovider

lint: setup
	$(VENV)/bin/ruff check pcground baselines tests benchmarks examples

bench: setup
	$(PY) -m pip install -q -r benchmarks/requirements.txt
	cd benchmarks && ../$(PY) bench_encoding.py && ../$(PY) bench_baselines.py && ../$(PY) bench_sim.py

# The comparison on the shared real frames shown in docs/results.md
DATA ?= ../shared/data
results: setup
	$(VENV)/bin/pcground compare $(DATA)/semantickitti --methods all --out docs/results/all -q
	$(VENV)/bin/pcground compare $(DATA)/semantickitti --methods all --max-range 60 --out docs/results/near60 -q

clean:
	rm -rf $(VENV) .numba_cache results build *.egg-info
