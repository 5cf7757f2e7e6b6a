# sah: SAH-Drive re-implementation toolkit. `make help` lists the targets.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
PYTEST_ARGS ?=

.DEFAULT_GOAL := help

help: ## list the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN{FS=":.*## "}{printf "  \033[36m%-12s\033[0m %s\n", $$1, $$2}'

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP) ## create .venv and install sah with its dev tools

RAY_STAMP := $(VENV)/.ray-installed-stamp
$(RAY_STAMP): $(STAMP)
	$(BIN)/pip install --quiet -e '.[dev,ray]'
	touch $(RAY_STAMP)

demo: $(STAMP) ## the main job on the embedded benchmark: PDM-Closed and SAH-Drive on 2 interplan scenarios per type, one scene render per type
	$(BIN)/sah scenarios --split interplan --render outputs/demo/render --per-type 1
	$(BIN)/sah simulate --split interplan split.per_type=2 planner=pdm_closed --out outputs/demo/interplan_pdm_closed
	$(BIN)/sah simulate --split interplan split.per_type=2 planner=sah_drive --out outputs/demo/interplan_sah_drive
	@echo "results: outputs/demo/interplan_{pdm_closed,sah_drive}/summary.md, scenes: outputs/demo/render"

PAPER ?= outputs/paper
PAPER_PLANNERS ?= idm pdm_closed sah_drive diffusion_es_fast
paper: $(STAMP) ## every experiment of the paper into outputs/paper/ (resumable: rerun to continue), then sah report over all of it
	for p in $(PAPER_PLANNERS); do $(BIN)/sah simulate --split interplan planner=$$p --out $(PAPER)/interplan/$$p || exit 1; done
	$(BIN)/sah ablate --split interplan --out $(PAPER)/ablate
	for s in val14 test14-random; do for o in nonreactive reactive; do for p in $(PAPER_PLANNERS); do \
	  $(BIN)/sah simulate --split $$s observation=$$o planner=$$p --out $(PAPER)/$$s-$$o/$$p || exit 1; done; done; done
	$(BIN)/sah profile --out $(PAPER)/profile "profile.runs=[$(PAPER)/interplan/sah_drive,$(PAPER)/val14-nonreactive/sah_drive]"
	$(BIN)/sah study model-size --out $(PAPER)/study-model-size
	$(BIN)/sah study dataset-size --out $(PAPER)/study-dataset-size
	@# test14-hard needs its mined list (sah scenarios --split test14-hard --mine); a missing list is reported, the report still runs
	-for o in nonreactive reactive; do for p in $(PAPER_PLANNERS); do \
	  $(BIN)/sah simulate --split test14-hard observation=$$o planner=$$p --out $(PAPER)/test14-hard-$$o/$$p || exit 1; done; done
	$(BIN)/sah report $(PAPER)/interplan $(PAPER)/ablate $(PAPER)/val14-* $(PAPER)/test14-* --out $(PAPER)/report

test: $(STAMP) ## run the fast test suite (slow end-to-end tests and the Ray tests excluded)
	$(BIN)/pytest -q -m "not slow and not ray" $(PYTEST_ARGS)

test-ray: $(RAY_STAMP) ## install the optional Ray extra (+48 packages, ~355 MB) and test worker=ray on a local Ray
	$(BIN)/pytest -q -m ray $(PYTEST_ARGS)

test-full: $(STAMP) ## run every test, slow ones included
	$(BIN)/pytest -q $(PYTEST_ARGS)

bench: $(STAMP) ## measure the budgets of DESIGN.md section 5 (writes outputs/bench/bench.json)
	$(BIN)/python -m bench.run

lint: $(STAMP) ## ruff over the package and the tests
	$(BIN)/ruff check sah_cli tests bench

clean: ## remove caches (keeps .venv and outputs)
	rm -rf .pytest_cache .ruff_cache build *.egg-info
	find . -name __pycache__ -not -path './.venv/*' -prune -exec rm -rf {} +

.PHONY: help setup demo paper test test-ray test-full bench lint clean
