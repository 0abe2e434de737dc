# One environment for everything: .venv in the repo root.
PY ?= python3.11
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean vendor shipped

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

# a shipped-model candidate, trained, evaluated and compared with the shipped one (docs/shipped-model.md;
# many hours on 2 CPUs). Export it (jobs/export_model.py --run runs/shipped/cpu) only if SHIP/eval/change.md
# says it is better. The default steps are the shipped v3's; v2's were diffusion=300.
SHIP := runs/shipped/cpu
SHIPPED := img2cadseq/pretrained/cpu
SHIP_DATA := runs/shipped/datasets
SHIP_STEPS ?= vqvae=1000,image2points_base=800,image2points=120,align=300,diffusion=2500
EVAL := $(VPY) -m img2cadseq evaluate --run $(SHIP) --candidates 4 --steps 10
shipped: $(STAMP)
	$(VPY) jobs/train_shipped.py --out $(SHIP) --datasets $(SHIP_DATA) --stage-steps $(SHIP_STEPS)
	$(EVAL) --data $(SHIP_DATA)/gen --split heldout --max-models 150 --setting image --fit 0 \
		--baselines retrieval,flat_codebook -o $(SHIP)/eval
	$(EVAL) --data $(SHIP_DATA)/gen --split heldout --max-models 150 --setting points --fit 2 \
		--baselines retrieval,flat_codebook -o $(SHIP)/eval_points
	$(EVAL) --data $(SHIP_DATA)/cadprompt --split test --setting image --fit 0 --baselines retrieval \
		-o $(SHIP)/eval_cadprompt
	$(VPY) jobs/part_table.py $(SHIP)/eval_cadprompt/per_model.json -o $(SHIP)/eval_cadprompt/parts.md
	$(VPY) benchmarks/bench_serve.py --run $(SHIP) --data $(SHIP_DATA)/gen --skip-steps --skip-load \
		--candidates 4 --repeats 10 --heldout 10 -o $(SHIP)/eval/latency.json
	$(VPY) jobs/eval_scans.py --run $(SHIP) --out $(SHIP)/eval_scans --candidates 8 --steps 10 --fit 2
	$(VPY) -m img2cadseq evaluate --run $(SHIP) --data $(SHIP_DATA)/gen --split heldout --setting unconditional \
		--samples 200 --steps 100 --baselines flat_codebook -o $(SHIP)/eval_unconditional
	$(VPY) benchmarks/cov_ceiling.py --metrics $(SHIP)/eval_unconditional/metrics.json \
		--json $(SHIP)/eval_unconditional/ceiling.json
	$(VPY) jobs/diagnose.py --run $(SHIP) --data $(SHIP_DATA)/gen --split heldout --max-models 30 \
		--guidance-models 0 --out $(SHIP)/diagnostics
	$(VPY) jobs/eval_real_parts.py --run $(SHIP) --out $(SHIP)/eval_real_parts --steps 10
	$(VPY) jobs/compare_reports.py $(SHIPPED)/eval/metrics.json,$(SHIPPED)/eval_points/metrics.json,$(SHIPPED)/eval_unconditional/metrics.json \
		$(SHIP)/eval/metrics.json,$(SHIP)/eval_points/metrics.json,$(SHIP)/eval_unconditional/metrics.json \
		--labels "shipped,$(SHIP)" -o $(SHIP)/eval/change.md
	$(VPY) jobs/compare_reports.py $(SHIPPED)/eval_cadprompt/metrics.json $(SHIP)/eval_cadprompt/metrics.json \
		--labels "shipped,$(SHIP)" -o $(SHIP)/eval_cadprompt/change.md

# one process by default: two pytest-xdist workers (TEST_WORKERS=2; tests/conftest.py keeps
# each module and every demo-run test on one worker) took 31:50 against 35:21, and under the
# other worker's load the serving load test once got Ray Serve's own 503 (docs/testing.md)
TEST_WORKERS ?= 0
test: $(STAMP)
	$(VPY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

bench: $(STAMP)
	$(VPY) benchmarks/bench_compile.py
	$(VPY) benchmarks/bench_prepare.py
	$(VPY) benchmarks/bench_metrics.py

clean:
	rm -rf $(VENV) runs

# the page's 3D viewer (three.js) from the npm registry into serve/static/vendor/ (committed)
vendor:
	serve/static/vendor/fetch.sh
