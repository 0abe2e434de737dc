# One environment for everything: .venv in the repo root.
PY ?= python3.11
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean vendor

$(VPY):
	$(PY) -m venv $(VENV)

# torch==2.13.0 first: it is the CPU wheel on this machine's disk; installing the package
# with nothing there would resolve torch>=2.13 to a multi-GB CUDA build.
$(STAMP): $(VPY) pyproject.toml
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q torch==2.13.0
	$(VPY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(VPY) jobs/run_all.py --out runs/demo

test: $(STAMP)
	$(VPY) -m pytest -q

bench: $(STAMP)
	$(VPY) benchmarks/bench_compile.py
	$(VPY) benchmarks/bench_prepare.py
	$(VPY) benchmarks/bench_metrics.py

clean:
	rm -rf $(VENV) runs

# the page's 3D viewer (three.js) from the npm registry into serve/static/vendor/ (committed)
vendor:
	serve/static/vendor/fetch.sh
