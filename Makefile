# pcground: set-up, demo and tests on a fresh machine (Debian/Ubuntu, Python >= 3.10, root).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
export NUMBA_CACHE_DIR ?= $(CURDIR)/.numba_cache
# Open3D bundles an old TBB: keep numba off it.
export NUMBA_THREADING_LAYER ?= workqueue

.PHONY: setup browser demo test lint fuzz bench results weights anybeam-weights onnx-weights int8-weights clean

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
	$(PY) -m pip install -q -e '.[test,peers,onnx,io]'
	touch $@

# The numba kernels compiled ahead of time into the per-user cache (~/.cache/pcground/aot, or
# PCGROUND_AOT_DIR): later processes start without compiling or importing numba. Rebuilt when a
# kernel source changes; without a C compiler the JIT is used (a warning, not a failure).
$(VENV)/.aot-kernels: $(VENV)/.installed $(wildcard pcground/_kernels/*.py) pcground/warmup.py
	@if $(VENV)/bin/pcground warmup --aot; then touch $@; else \
	  echo "warning: kernels not compiled ahead (no C compiler?); numba's JIT is used"; fi

setup: $(VENV)/.installed $(VENV)/.aot-kernels

demo: setup
	$(VENV)/bin/pcground demo --out results/demo

# headless Chromium for the annotation tool's end-to-end test (Debian's packages)
browser:
	@if ! command -v chromedriver >/dev/null 2>&1; then \
	  if command -v apt-get >/dev/null 2>&1; then \
	    echo "installing chromium + chromium-driver (browser test)"; \
	    (DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null || \
	     (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null)) || \
	    echo "warning: could not install chromium; the browser test will be skipped"; \
	  fi; \
	fi

test: setup browser
	$(PY) -m pytest -q -p no:cacheprovider

# The property-based suite with many more examples than the test run (docs/reliability.md)
FUZZ_EXAMPLES ?= 2000
fuzz: setup
	HYPOTHESIS_PROFILE=fuzz PCGROUND_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) $(PY) -m pytest -q \
	  -p no:cacheprovider tests/test_fuzz.py --hypothesis-show-statistics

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

# The shipped CNN weights of all four topologies: the leave-one-source-out recipe of
# benchmarks/bench_cv.py (heuristic labels from Patchwork++ AND LineFit, one pre-training per
# net, fine-tuning on the human labels of all three sources, the post-network settings chosen
# as in each fold), which also prints the CV table (results/weights/cv/cv.md). See docs/cnn.md.
WORK ?= results/weights
KU := $(DATA)/kitti_unlabeled
CV_MODELS := L05+deconv,L04-conv-dec,L03+deconv-inc,L03+deconv-inc-multich
weights: setup
	cd benchmarks && PCGROUND_DATA=$(abspath $(DATA)) ../$(PY) bench_cv.py --train --install \
	  --models $(CV_MODELS) --threads 2 --out $(abspath $(WORK))/cv

# The any-beam-count weights (L05+deconv-anybeam.pt, opt-in anybeam="shipped"): pre-trained
# from the weights target's L05+deconv pre-training on every beam count, cross-validated over
# the three SemanticKITTI sources and the labelled OS1-64 frame (results/weights/anybeam/
# results.md), then fine-tuned on all four. See docs/sensors.md.
anybeam-weights: setup
	cd benchmarks && PCGROUND_DATA=$(abspath $(DATA)) ../$(PY) train_anybeam.py --install \
	  --threads 2 --out $(abspath $(WORK))/anybeam --cv-out $(abspath $(WORK))/cv

# ONNX exports of the shipped weights (metadata included), for backend="onnxruntime" without
# torch; the 2.9M-parameter multich net is exported in memory when asked for instead.
ONNX_MODELS := L05+deconv L04-conv-dec L03+deconv-inc
onnx-weights: setup
	for m in $(ONNX_MODELS); do \
	  $(VENV)/bin/pcground export-onnx --model $$m -o pcground/cnn/weights/$$m.onnx || exit 1; \
	done

# int8 calibrations of the shipped weights (<model>.int8.json beside each; precision="auto"
# runs int8 with them, docs/cnn.md): the unlabelled KITTI frames with intensity that the
# pre-training uses (not the seq00 ones beside the labelled frames). bench_cv.py --install
# writes them too.
INT8_MODELS := L05+deconv L04-conv-dec L03+deconv-inc L03+deconv-inc-multich
INT8_FRAMES = $(filter-out $(KU)/seq00%,$(wildcard $(KU)/*.bin)) $(KU)/raw_bin $(KU)/raw_pcd
int8-weights: setup
	for m in $(INT8_MODELS); do \
	  $(VENV)/bin/pcground calibrate-int8 --weights pcground/cnn/weights/$$m.pt -q \
	    --frames $(INT8_FRAMES) || exit 1; \
	done

clean:
	rm -rf $(VENV) .numba_cache results build *.egg-info
