# hexcut: `make` prints this menu.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export WARP_CACHE_PATH := $(CURDIR)/.warp-cache
export PYTHONPATH := $(CURDIR)

.PHONY: help demo test lint bench bench-gpu bench-coupling mni152 armadillo scenes clean distclean FORCE
.PHONY: sweep sweep-cases
.PHONY: test-paraview
.DEFAULT_GOAL := help

help:
	@echo "hexcut targets:"
	@echo "  make demo       run the built-in steak scene end to end (mesh -> simulate -> post) and say where results are"
	@echo "  make test       lint (ruff), then unit, physics and end-to-end tests on the CPU (pytest)"
	@echo "  make test-paraview  ParaView's own readers open the demo, octree, hybrid and cut outputs (PVD, XDMF,"
	@echo "                  VTKHDF) under xvfb-run; installs Debian's ParaView first if pvpython is missing (root)"
	@echo "  make lint       ruff over the code and tests"
	@echo "  make bench      speed vs error benchmarks on this machine; appends benchmarks/results.jsonl"
	@echo "  make bench-gpu  the same on a CUDA device (run it on the GPU machine)"
	@echo "  make bench-coupling  hybrid vs monolithic (error, time), 5,000-step stability, overlap set-up (CPU, ~1 h)"
	@echo "  make mni152     real segmentation: MNI152 tissue templates (from nilearn) -> labels -> indentation run"
	@echo "  make armadillo  the Stanford Armadillo (Debian libcgal-demo, apt-get download) in 3 materials -> a cutting run"
	@echo "  make scenes     run every scene in workflows/scenes into runs/<file name>/ (make -j for a batch)"
	@echo "  make sweep SWEEP=workflows/sweeps/steak_study.yaml  plan a sweep, run its out-of-date cases (-j N at a"
	@echo "                  time, -k to go on past a failure, GPUS=\"0 1\" one device per job), then its report"
	@echo "  make clean      remove runs/ and caches;  make distclean also removes the venv"
	@echo "The first target that needs it creates $(VENV) from requirements-test.txt (pinned)."

$(STAMP): requirements.txt requirements-test.txt requirements-workflows.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements-test.txt
	$(PY) -m pip install --quiet --no-deps -r requirements-workflows.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m pipeline run workflows/scenes/steak.yaml

lint: $(STAMP)
	$(VENV)/bin/ruff check pipeline preprocess simulate postprocess workflows benchmarks tests

test: lint
	$(PY) -m pytest -q tests

# tests/test_paraview.py with ParaView required (a missing pvpython fails instead of skipping); the runs and the
# screenshots stay in runs/test-paraview
test-paraview: $(STAMP)
	@command -v pvpython >/dev/null || { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q \
		--no-install-recommends paraview python3-paraview xvfb xauth; }
	rm -rf runs/test-paraview
	HEXCUT_REQUIRE_PARAVIEW=1 HEXCUT_PARAVIEW_OUT=$(CURDIR)/runs/test-paraview $(PY) -m pytest -q tests/test_paraview.py

bench: $(STAMP)
	$(PY) -m benchmarks.bench_step --device cpu --sweep-n 16
	$(PY) -m benchmarks.bench_preprocess --n 512
	$(PY) -m benchmarks.bench_octree --device cpu
	$(PY) -m benchmarks.bench_cut --sizes 22 46 --faces 100 1000
	$(PY) -m benchmarks.bench_cut_parts --sizes 46 100 --faces 100 1000
	$(PY) -m benchmarks.plot

workflows/data/mni152_tissues.nii.gz: workflows/mni152.py $(STAMP)
	$(PY) -m workflows.mni152 --out $@

mni152: workflows/data/mni152_tissues.nii.gz
	$(PY) -m pipeline run workflows/scenes/mni152.yaml

# the Stanford Armadillo (Figure 12) from Debian's libcgal-demo: downloaded with apt (no root), voxelised with VTK
workflows/data/libcgal-demo.deb:
	mkdir -p workflows/data && cd workflows/data && apt-get download libcgal-demo && mv libcgal-demo_*.deb libcgal-demo.deb

workflows/data/armadillo_labels.nii.gz: workflows/armadillo.py workflows/data/libcgal-demo.deb $(STAMP)
	$(PY) -m workflows.armadillo --deb workflows/data/libcgal-demo.deb --out $@

workflows/data/armadillo_regions.nii.gz: workflows/armadillo.py workflows/data/libcgal-demo.deb $(STAMP)
	$(PY) -m workflows.armadillo --deb workflows/data/libcgal-demo.deb --layout regions --out $@

armadillo: workflows/data/armadillo_labels.nii.gz workflows/data/armadillo_regions.nii.gz
	$(PY) -m pipeline run workflows/scenes/armadillo_cut.yaml
	$(PY) -m pipeline run workflows/scenes/armadillo_single_cut.yaml

bench-coupling: $(STAMP)
	$(PY) -m benchmarks.bench_hybrid --steps 20
	$(PY) -m benchmarks.bench_stability --steps 5000
	$(PY) -m benchmarks.bench_overlap
	$(PY) -m benchmarks.plot_kernels

bench-gpu:
	$(PYTHON) -m benchmarks.bench_step --device cuda --sweep-n 64
	$(PYTHON) -m benchmarks.bench_cut --device cuda --sizes 46 100 --faces 100 1000

SCENES  := $(wildcard workflows/scenes/*.yaml)
runs/mni152/report.json: workflows/data/mni152_tissues.nii.gz
runs/armadillo_cut/report.json runs/armadillo/report.json: workflows/data/armadillo_labels.nii.gz
runs/armadillo_single_cut/report.json runs/armadillo_single/report.json: workflows/data/armadillo_regions.nii.gz
REPORTS := $(patsubst workflows/scenes/%.yaml,runs/%/report.json,$(SCENES))

scenes: $(REPORTS)   ## `make -j2 scenes` runs two at a time; hexcut itself skips stages that are up to date

runs/%/report.json: workflows/scenes/%.yaml $(STAMP) FORCE
	$(PY) -m pipeline run $< --out runs/$* --no-progress

FORCE:

# Sweeps (pipeline/sweep.py): `hexcut sweep plan` writes runs/<sweep>/<case>/scene.yaml, manifest.json and
# cases.mk (each only when it changes), and prints where cases.mk is; a second make includes it and runs, through
# the pattern rule below, each case whose report.json is missing or older than its scene.yaml (-j and -k reach it
# through MAKEFLAGS); the report is written whatever happened. SWEEP_OUT: another folder than runs/<sweep>.
# make -n or -q sweep: plans (it writes nothing new when the sweep is unchanged) but writes no report
SWEEP_DRY = $(findstring n,$(firstword -$(MAKEFLAGS)))$(findstring q,$(firstword -$(MAKEFLAGS)))
sweep: $(STAMP)
	@test -n "$(SWEEP)" || { echo "make sweep: name the sweep file, e.g. make sweep SWEEP=workflows/sweeps/steak_study.yaml" >&2; exit 2; }
	+@cases_mk=$$($(PY) -m pipeline sweep plan "$(SWEEP)" $(if $(SWEEP_OUT),--out "$(SWEEP_OUT)") --print-cases-mk) || exit $$?; \
	$(MAKE) --no-print-directory -f $(firstword $(MAKEFILE_LIST)) sweep-cases SWEEP_CASES_MK="$$cases_mk"; status=$$?; \
	$(if $(SWEEP_DRY),,$(PY) -m pipeline sweep report "$(SWEEP)" $(if $(SWEEP_OUT),--out "$(SWEEP_OUT)") || [ $$status -ne 0 ] || status=1;) \
	exit $$status

ifdef SWEEP_CASES_MK
include $(SWEEP_CASES_MK)
sweep-cases: $(SWEEP_CASES:%=$(SWEEP_DIR)/%/report.json)

# one case: `hexcut run` in a child (failed.json keeps its exit code and error line; no report.json is left, so
# the next make runs it again); GPUS="0 1" sets CUDA_VISIBLE_DEVICES round-robin by the case's index
$(SWEEP_DIR)/%/report.json: $(SWEEP_DIR)/%/scene.yaml
	$(PY) -m pipeline sweep case $(@D) $(if $(GPUS),--gpus "$(GPUS)")
endif

clean:
	rm -rf runs workflows/data .warp-cache .pytest_cache .hypothesis
	find . -name __pycache__ -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV)
