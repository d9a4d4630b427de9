# preshape — the Makefile is the map of the pipeline:
#   data (synthetic logs) -> tables (ingest) -> model (train) -> replay -> stats -> figures -> report
# `make analysis` runs it all; `make test` runs the suite. Both set up .venv first.

SHELL := bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := help
.DELETE_ON_ERROR:
MAKEFLAGS += --no-builtin-rules

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
PRESHAPE := $(BIN)/preshape
# the output layer's own commands (preshape.io: `clean`, `stamp`), always the real preshape (the
# pipeline's tests replace PRESHAPE with a stub)
LAYER := $(BIN)/preshape

LOGS ?=
# MODEL=FILE: replay with this model (a model json, e.g. data/models/paper/hmm.json) instead of
# training one; SCENE=NAME|FILE: the scene of trials whose logs carry no grasp configurations
# (a master-only recording). docs/own-logs.md says what each output needs.
MODEL ?=
SCENE ?=
STUDY ?= $(if $(LOGS),$(notdir $(abspath $(LOGS))),paper)
TOPIC_MAP ?= default
DATA ?= data
REPORTS ?= reports
RUN ?= main
EXECUTOR ?= sequential
WORKERS ?= 2
HOLDOUT ?=
# pytest-xdist workers for `make test` (auto: one per CPU). A test file runs on one worker, so its
# module fixtures (a synthetic study, a report) are made once; the files using the shared Dask
# cluster are one group, and tests/conftest.py orders the groups (--no-loadscope-reorder)
TEST_WORKERS ?= auto

.PHONY: help setup browser test lint typecheck imports format bench clean clean-data analysis data tables model replay stats figures report replay-trial sensitivity

# colour only on a terminal (and not with NO_COLOR): piped or logged help is plain text; the
# pipeline's variables are the `#: NAME default ...: meaning` lines below
help: ## list the targets and the pipeline's variables
	@if [ -t 1 ] && [ -z "$${NO_COLOR:-}" ]; then on=$$'\033[36m'; off=$$'\033[0m'; else on=; off=; fi; \
	grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk -v on="$$on" -v off="$$off" 'BEGIN {FS = ":.*## "}; {printf "  %s%-14s%s %s\n", on, $$1, off, $$2}'; \
	echo "variables (make analysis NAME=value ...):"; \
	grep -E '^#: ' $(MAKEFILE_LIST) | sed -E 's/^#: //' | awk -v on="$$on" -v off="$$off" '{name = $$1; $$1 = ""; printf "  %s%-14s%s%s\n", on, name, off, $$0}'

#: LOGS       default none (the synthetic study): a folder of your own logs (docs/own-logs.md)
#: TOPIC_MAP  default "default": the logs' topic map (a built-in name, e.g. geomagic, or a file)
#: STUDY      default paper, or LOGS's folder name: the study; names the outputs
#: MODEL      default none (trained on the logs' training trials): a model json to replay with
#: SCENE      default none (the logs' own): a scene name or file, e.g. tripod, for logs without one
#: HOLDOUT    default none: train without this subject
#: TRIALS     default "default": the single-trial figures (default, all, or ID,ID,...)
#: WORKERS    default 2: worker processes (EXECUTOR default sequential; SCHEDULER a Dask address)

# The project's own modules, byte-compiled as pip compiles an installed package's: an editable
# install does not, and with PYTHONDONTWRITEBYTECODE set no process writes them, so each of the
# pipeline's and the tests' processes would compile the sources again (5 s of `make test`).
# Incremental: only what changed since is compiled again.
BYTECODE = $(BIN)/python -m compileall -q -j 0 core $(STAGES)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@$(BYTECODE)
	@touch $(STAMP)

setup: $(STAMP) ## create .venv and install the project with its test extra (redone when pyproject.toml changes)

# The browser test renders the report in Debian's chromium: installed here when missing and
# apt-get can (root, Debian); otherwise skipped quietly, and the test says why it skipped.
browser: ## install Debian's chromium for the report's browser test, if missing and possible
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	{ command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ] && \
	  { apt-get update -qq >/dev/null && apt-get install -y -qq chromium >/dev/null; } || \
	  echo "make: chromium not installed; the report's browser test will be skipped" >&2; }

test: $(STAMP) browser ## run ruff, mypy, the import rules and the test suite
	$(BIN)/ruff check --quiet .
	$(BIN)/ruff format --check --quiet .
	@$(MAKE) --no-print-directory typecheck
	@$(MAKE) --no-print-directory imports
	@$(BYTECODE)
	$(BIN)/python -m pytest -q -p no:cacheprovider -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder --durations=15

lint: $(STAMP) ## ruff check and format check, then mypy and the import rules
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	@$(MAKE) --no-print-directory typecheck
	@$(MAKE) --no-print-directory imports

# mypy and import-linter (grimp) find modules by path and do not follow setuptools' package-dir
# mapping, so they read a tree of links laid out as the installed package:
# build/typecheck/preshape/{core's files, model, replay, ...} (grimp follows the folder links: it
# sees every stage's modules and imports; tests/test_layout.py holds it to that).
TYPECHECK_TREE := build/typecheck
STAGES := model replay ingest datasets analysis sweeps
define link_tree
rm -rf $(TYPECHECK_TREE)/preshape && mkdir -p $(TYPECHECK_TREE)/preshape
for f in core/*.py; do ln -s ../../../$$f $(TYPECHECK_TREE)/preshape/; done
for d in $(STAGES); do ln -s ../../../$$d $(TYPECHECK_TREE)/preshape/$$d; done
endef

typecheck: $(STAMP) ## mypy over the package, as it is installed (preshape.*)
	@$(link_tree)
	cd $(TYPECHECK_TREE) && ../../$(BIN)/mypy --config-file ../../pyproject.toml -p preshape

# The import rules between the stages, stated once: the contracts of [tool.importlinter] in
# pyproject.toml (layers of the stages, no circle inside a package, model is math).
imports: $(STAMP) ## check the import rules (import-linter's contracts in pyproject.toml)
	@$(link_tree)
	cd $(TYPECHECK_TREE) && PYTHONPATH=. ../../$(BIN)/lint-imports --no-logo --no-cache ../../pyproject.toml

format: $(STAMP) ## apply ruff's fixes and formatter
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: $(STAMP) ## run every benchmark in bench/ (prints `bench: name = value unit` lines)
	@$(BYTECODE)
	$(PRESHAPE) bench

# ---- the pipeline -------------------------------------------------------------------------------
# Every stage is a file target whose prerequisites are the files it reads: its inputs, the code of
# the packages that compute it, and a small "settings" file holding the make variables that
# change its output (rewritten only when they change). A second `make analysis` does nothing;
# changing one input redoes exactly the stages downstream of it. EXECUTOR and WORKERS are not
# settings: replay output is bit-identical whatever the executor.
# LOGS=DIR runs the same pipeline on recorded logs (STUDY defaults to the folder's name; the
# logs are only read). HOLDOUT=S trains without subject S and writes model, replay and report
# under names that say so, next to the pooled ones.

PIPELINE_GOALS := analysis data tables model replay stats figures report replay-trial
# ingest reads WORKERS logs at once (the tables are the same), on the Dask cluster at SCHEDULER
# when one is given
PARALLEL = $(if $(SCHEDULER),--scheduler $(SCHEDULER),--workers $(WORKERS))
HOLD := $(if $(HOLDOUT),-holdout-$(HOLDOUT),)
STUDY_FILE := datasets/studies/$(STUDY).toml
RAW := $(if $(LOGS),$(LOGS),$(DATA)/raw/$(STUDY))
RAW_DONE := $(DATA)/raw/$(STUDY)/.complete
TABLES := $(DATA)/tables/$(STUDY)
# the model the replay uses: MODEL when given (never trained over), else the one train writes
TRAINED := $(DATA)/models/$(STUDY)/hmm$(HOLD).json
MODEL_FILE := $(if $(MODEL),$(MODEL),$(TRAINED))
REPLAY := $(DATA)/replay/$(STUDY)/$(RUN)$(HOLD)
REPORT := $(REPORTS)/$(STUDY)$(HOLD)
SETTINGS := $(DATA)/.settings/$(STUDY)

# The source files of a package (the stage's code is one of its inputs).
code = $(shell find $(1) -type f \( -name '*.py' -o -name '*.toml' -o -name '*.msg' -o -name '*.urdf' \) -not -path '*/__pycache__/*' 2>/dev/null | sort)
# $(call settings,NAME,VALUE): the file $(SETTINGS)/NAME holding VALUE, rewritten only on change,
# through the output layer (recorded in the settings folder's manifest, so clean-data removes it
# by that record); before the environment exists, written by the shell.
settings = $(shell f='$(SETTINGS)/$(1)' && v='$(2)' && { test -f "$$f" && test "$$(cat "$$f")" = "$$v"; } || { test -x $(LAYER) && $(LAYER) stamp "$$f" --text "$$v" --kind make-settings >&2; } || { mkdir -p '$(SETTINGS)' && printf '%s\n' "$$v" > "$$f"; }; echo $(SETTINGS)/$(1))
# $(call stamp_done): make's stamp $@ written into the output it marks as done, recorded in that
# output's manifest (so clean-data removes it with the output); a plain touch where the folder
# is no preshape output (a stand-in stage)
stamp_done = { test -x $(LAYER) && $(LAYER) stamp $@ 2>/dev/null; } || touch $@

ifneq ($(filter $(PIPELINE_GOALS),$(MAKECMDGOALS)),)
LOG_FILES := $(if $(LOGS),$(shell find $(LOGS) -type f 2>/dev/null | sort),$(RAW_DONE))
TOPIC_MAP_FILE := $(wildcard $(TOPIC_MAP))
TABLES_SETTINGS := $(call settings,tables,raw=$(abspath $(RAW)) topic_map=$(TOPIC_MAP))
REPLAY_SETTINGS := $(call settings,replay$(HOLD),model=$(abspath $(MODEL_FILE)) scene=$(SCENE))
ifneq ($(MODEL),)
ifeq ($(wildcard $(MODEL)),)
$(error MODEL=$(MODEL): no such file (a model json, e.g. data/models/paper/hmm.json))
endif
endif
endif

# synth replaces its own earlier output (and refuses any other folder); with EXECUTOR=sequential
# and WORKERS>1 it runs its trials in local worker processes, each writing the logs of the
# trials it ran (the same bytes as one simulating process with a writer beside it, and no
# slower: README, "Bigger studies")
SYNTH_EXECUTOR := $(if $(filter sequential,$(EXECUTOR)),$(if $(filter-out 0 1,$(WORKERS)),processes,sequential),$(EXECUTOR))
$(RAW_DONE): $(STUDY_FILE) $(call code,datasets replay model) | $(STAMP)
	@test -z "$(LOGS)" || { echo "make: LOGS is set; the synthetic study is not generated" >&2; exit 2; }
	$(PRESHAPE) synth --study $(STUDY_FILE) --out $(abspath $(DATA)/raw/$(STUDY)) --workers $(WORKERS) $(if $(SCHEDULER),--scheduler $(SCHEDULER),--executor $(SYNTH_EXECUTOR))
	@$(call stamp_done)

data: $(if $(LOGS),,$(RAW_DONE)) ## generate the embedded synthetic study (skipped when LOGS is given)

# ingest exits 1 when some log was not read completely: the tables are still written and the
# report lists what failed, so the pipeline goes on; any other failure stops it.
$(TABLES)/.complete: $(LOG_FILES) $(TOPIC_MAP_FILE) $(TABLES_SETTINGS) $(call code,ingest model) | $(STAMP)
	@rm -f $@
	$(PRESHAPE) ingest $(RAW) --out $(TABLES) --topic-map $(TOPIC_MAP) --study $(STUDY) $(PARALLEL) || { \
	  rc=$$?; test $$rc -eq 1 && test -f $(TABLES)/trials.parquet || exit $$rc; \
	  echo "make: some logs were not fully ingested; see $(TABLES)/ingest_report.parquet" >&2; }
	@$(call stamp_done)

tables: $(TABLES)/.complete ## ingest the logs into tidy tables

# The recorded model (the raw directory's sidecar hmm.json), when the logs came with one, is
# compared with the trained one; $(wildcard) in a recipe is expanded after the logs exist.
# Logs (LOGS) without what training needs (labelled training trials, the scene, the arm) train
# nothing: make says what a model needs and how to give one (MODEL=), and the report says what
# the logs allow without one (python -m preshape.analysis.coverage answers: 3 = cannot).
COVERAGE = $(BIN)/python -m preshape.analysis.coverage
cannot_train = test -n "$(LOGS)" && { rc=0; $(COVERAGE) $(TABLES) model >/dev/null 2>&1 || rc=$$?; test $$rc -eq 3; }
$(TRAINED): $(TABLES)/.complete $(call code,model) | $(STAMP)
	@if $(cannot_train); then rm -f $@; \
	  echo "make: no model trained: these logs cannot train one (model: $$($(COVERAGE) $(TABLES) model 2>&1 | sed "s/^model: //"))" >&2; \
	  echo "make: give one: make analysis LOGS=$(LOGS) MODEL=<a model json> (e.g. data/models/paper/hmm.json); the report says what the logs allow without it" >&2; \
	else set -x; $(PRESHAPE) train --tables $(TABLES) --out $@ $(if $(HOLDOUT),--holdout-subject $(HOLDOUT),) $(if $(wildcard $(RAW)/hmm.json),--recorded $(RAW)/hmm.json,); fi

model: $(MODEL_FILE) ## train the HMM on the training trials (HOLDOUT=S leaves subject S out; MODEL=FILE: none)

# without a model (own logs that cannot train one, no MODEL) there is no replay: the stages
# after it write the report of what the tables allow
$(REPLAY)/.complete: $(MODEL_FILE) $(TABLES)/.complete $(REPLAY_SETTINGS) $(call code,replay model) | $(STAMP)
	@rm -f $@
	@test -f $(MODEL_FILE) || echo "make: no model: replay skipped (the report says what the logs allow)" >&2
	test ! -f $(MODEL_FILE) || $(PRESHAPE) replay --all --tables $(TABLES) --model $(MODEL_FILE) --out $(REPLAY) $(if $(SCENE),--scene $(SCENE),) --workers $(WORKERS) $(if $(SCHEDULER),--scheduler $(SCHEDULER),--executor $(EXECUTOR))
	@test ! -f $(MODEL_FILE) || $(call stamp_done)

replay: $(REPLAY)/.complete ## replay every trial against the kinematic WMRA

# the replay run when there is one (a shell expression, expanded in the recipe)
REPLAY_ARG = $$(test -f $(REPLAY)/.complete && echo "--replay $(REPLAY)")
$(REPORT)/stats.json: $(REPLAY)/.complete $(TABLES)/.complete $(MODEL_FILE) $(call code,analysis) | $(STAMP)
	$(PRESHAPE) analyze --tables $(TABLES) $(REPLAY_ARG) --out $(REPORT) $$(test -f $(REPLAY)/.complete && echo "--model $(MODEL_FILE)") --quiet

stats: $(REPORT)/stats.json ## compute the estimands and statistics

# TRIALS=all draws every trial's figure (linked from the report's per-trial table); the default
# draws a chosen few; TRIALS=ID,ID names them.
TRIALS ?= default
ifneq ($(filter $(PIPELINE_GOALS),$(MAKECMDGOALS)),)
FIGURES_SETTINGS := $(call settings,figures,trials=$(TRIALS))
endif

$(REPORT)/figures/.complete: $(REPORT)/stats.json $(REPLAY)/.complete $(FIGURES_SETTINGS) $(call code,analysis) | $(STAMP)
	@rm -f $@
	$(PRESHAPE) report --figures-only --tables $(TABLES) $(REPLAY_ARG) --out $(REPORT) --trials $(TRIALS) --workers $(WORKERS)
	@$(call stamp_done)

figures: $(REPORT)/figures/.complete ## draw the report figures (TRIALS=all: every trial's too)

# a global sensitivity analysis written since (make sensitivity) is shown in the report
$(REPORT)/report.html: $(REPORT)/figures/.complete $(REPORT)/stats.json $(wildcard $(REPORTS)/sensitivity/*/summary.json) $(call code,analysis) | $(STAMP)
	$(PRESHAPE) report --no-figures --tables $(TABLES) $(REPLAY_ARG) --out $(REPORT)

report: $(REPORT)/report.html ## write report.md and report.html

analysis: report ## the whole pipeline, from logs (or the synthetic study) to the report
	@echo "report: $(REPORT)/report.html"

TRIAL ?=
replay-trial: $(MODEL_FILE) | $(STAMP) ## replay one trial: make replay-trial TRIAL=<trial_id>
	@test -n "$(TRIAL)" || { echo "usage: make replay-trial TRIAL=<trial_id>" >&2; exit 2; }
	$(PRESHAPE) replay $(TRIAL) --tables $(TABLES) --model $(MODEL_FILE) --out $(REPORT)/trials/$(TRIAL) $(if $(SCENE),--scene $(SCENE),)

# ---- the sensitivity analysis -------------------------------------------------------------------
# Every operator parameter, the start poses, the arm's rate clamp and the study's tolerance and
# dwell drawn from the priors of SENSITIVITY (each with its source), the comparison phase run for
# every sample (Morris by default; METHOD=sobol for S1/ST), on a Dask LocalCluster of WORKERS
# processes or SCHEDULER=tcp://HOST:PORT. Resumable: the runs stay in data/sensitivity/<name>/;
# the report goes to reports/sensitivity/<name>/. The default prior takes ~11 min on 2 cores.
SENSITIVITY ?= sweeps/specs/sensitivity.toml
METHOD ?=
SCHEDULER ?=
sensitivity: $(STAMP) ## global sensitivity analysis (SENSITIVITY=FILE, METHOD=sobol, SCHEDULER=...)
	$(PRESHAPE) sensitivity $(SENSITIVITY) $(if $(METHOD),--method $(METHOD),) $(if $(SCHEDULER),--scheduler $(SCHEDULER),--workers $(WORKERS))

# Only what preshape wrote goes, by the record of it and never by a file name: `preshape clean`
# (preshape.io.clean) removes the files the manifests (.preshape-output) of the output folders
# list -- tables, runs, reports, the models train wrote, make's stamps and settings -- then the
# folders left empty; a file or folder of yours under DATA or REPORTS stays, with the folders
# that hold it. /, ~, .., the current folder, the checkout and their parents are refused. The
# paths are quoted: DATA='my data' is one folder.
clean-data: ## remove the outputs preshape wrote under DATA and REPORTS (nothing else there)
	@if test -x $(LAYER); then $(LAYER) clean -- "$(DATA)" "$(REPORTS)"; \
	else echo "make clean-data: no $(LAYER) (make setup first): nothing removed" >&2; fi

clean: clean-data ## clean-data, then the virtual environment and the tools' caches
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis *.egg-info
