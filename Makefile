# Every target bootstraps .venv from the project's own files when it is missing or stale.
PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test test-fast lint train study study-keep bench bench-learning system-deps render-deps clean-venv

# The tests draw frames with MUJOCO_GL=osmesa (on the CPU, the same on every machine) unless the user
# chose another backend. FAST: every test but the Ray, compose, multi-process and MuJoCo Warp ones.
TEST_GL := $(or $(MUJOCO_GL),osmesa)
FAST := not ray and not compose and not multiprocess and not warp
# Test processes side by side (pytest-xdist): many tests wait on processes they start (Ray, servers,
# fresh interpreters), so two share a 2-core machine well (make test: 6-12 min with two here, by the day's speed; about 20 with one on a slow day).
TEST_JOBS ?= 2
# Exit status 0 when the OSMesa library is missing (PyOpenGL looks it up the same way).
OSMESA_MISSING := $(PYTHON) -c "import ctypes.util, sys; sys.exit(ctypes.util.find_library('OSMesa') is not None)"

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --upgrade pip
	$(VPY) -m pip install -e '.[test]'
	touch $(STAMP)

# Everything (6-12 minutes here, by the day's speed); installs OSMesa first when it is missing.
test: $(STAMP) render-deps lint
	MUJOCO_GL=$(TEST_GL) $(VPY) -m pytest -q -n $(TEST_JOBS)

# Lint and format check (ruff, its settings in pyproject.toml); `$(VENV)/bin/ruff format .` formats.
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# The edit loop: no Ray, no compose, no other processes (about a minute here).
test-fast: $(STAMP) render-deps
	MUJOCO_GL=$(TEST_GL) $(VPY) -m pytest -q -n $(TEST_JOBS) -m "$(FAST)"

# The main job: PC with the fast recipe (10M steps) on Ray, one rollout worker per core (at most 15),
# collecting the next batch while the learner updates beside them (--overlap): on 2 cores the fastest
# layout (bench/train_throughput.py, docs/benchmarks.md), then the final snapshot against still and
# random and a GIF of it (docs/learning.md).
# Extra flags: make train ARGS="--algo clip --run-id clip-fast"; continue with ARGS="--run-id pc-seed0 --resume".
NUM_WORKERS ?= $(shell n=$$(nproc); [ $$n -gt 15 ] && n=15; echo $$n)
train: $(STAMP)
	$(VPY) selfplay/train.py --settings fast --num-workers $(NUM_WORKERS) --overlap --final-eval $(ARGS)

# The self-play study (docs/learning.md): each run of STUDY_RUNS (ALGO-seedN) trained with --settings selfplay and
# STUDY_FLAGS at commit STUDY_CODE, STUDY_JOBS at a time, one process and one torch thread each, its log beside it; a
# run in the league continues (--resume), and one that is only in STUDY_KEPT (the repository's copy, made by
# `make study-keep`) is first copied from there. Then its measures: python bench/learning.py study --league $(STUDY_LEAGUE) --play.
# The defaults are the second study's (complete, in league/study2); the first (complete, in league/pretrained) is
# make study STUDY_CODE=1a7b81c STUDY_LEAGUE=runs/study STUDY_KEPT=league/pretrained STUDY_FLAGS= \
#     STUDY_RUNS="pc-seed0 clip-seed0 pc-seed1 clip-seed1 pc-seed2 clip-seed2"
STUDY_LEAGUE ?= runs/study2
STUDY_KEPT ?= league/study2
# The commit the study's runs train with, in every session, while main moves on: its tree is unpacked once into
# runs/study-code/ and put first on the runs' PYTHONPATH (the measures and copies use this checkout's code).
STUDY_CODE ?= 448180e
STUDY_TREE := runs/study-code/$(STUDY_CODE)
STUDY_RUNS ?= pc-seed1 pc-seed2 pc-seed3 clip-seed1 clip-seed2 clip-seed3
STUDY_FLAGS ?= --gamma 0.999 --shaping-fraction 1.25
STUDY_JOBS ?= $(shell nproc)
$(STUDY_TREE):
	rm -rf $@.partial && mkdir -p $@.partial && git archive $(STUDY_CODE) | tar -x -C $@.partial && mv $@.partial $@

study: $(STAMP) $(STUDY_TREE)
	mkdir -p $(STUDY_LEAGUE)
	printf '%s\n' $(STUDY_RUNS) | xargs -P $(STUDY_JOBS) -I RUN sh -c '\
		algo=$$(echo RUN | sed "s/-.*//"); seed=$$(echo RUN | sed "s/.*-seed//"); \
		if ! test -f $(STUDY_LEAGUE)/RUN/run.json && test -f $(STUDY_KEPT)/RUN/run.json; then \
			$(VPY) -m league.study --league $(STUDY_KEPT) --runs RUN --keep $(STUDY_LEAGUE) || exit 1; fi; \
		resume=$$(test -f $(STUDY_LEAGUE)/RUN/run.json && echo --resume); \
		PYTHONPATH=$(abspath $(STUDY_TREE)) $(VPY) $(STUDY_TREE)/selfplay/train.py --local --settings selfplay --algo $$algo --seed $$seed --run-id RUN \
			--league $(STUDY_LEAGUE) --torch-threads 1 $$resume $(STUDY_FLAGS) $(ARGS) >> $(STUDY_LEAGUE)/RUN.log 2>&1; \
		echo "RUN: exit $$? (log: $(STUDY_LEAGUE)/RUN.log)"'

# The study's runs as they stand, into the repository (stop them first, or copy while they train: each run's
# training state and the snapshots up to it): run.json, training state, log, the latest snapshot whole and the
# earlier ones as their visible policy (about 60 kB each), so that `make study` continues them on a fresh clone.
study-keep: $(STAMP)
	$(VPY) -m league.study --league $(STUDY_LEAGUE) --runs $$(printf '%s\n' $(STUDY_RUNS) | \
		while read run; do test -f $(STUDY_LEAGUE)/$$run/run.json && printf '%s,' $$run; done) --keep $(STUDY_KEPT)

# Debian's OSMesa, for headless rendering on the CPU (MUJOCO_GL=osmesa); needs root.
system-deps:
	@if $(OSMESA_MISSING); then \
		apt-get update && apt-get install -y --no-install-recommends libosmesa6; \
	fi

# What the render tests need: OSMesa when they use it, installed here as root, else named.
render-deps:
	@if [ "$(TEST_GL)" = osmesa ] && $(OSMESA_MISSING); then \
		if [ "$$(id -u)" = 0 ]; then $(MAKE) --no-print-directory system-deps; \
		else echo "the render tests need Debian's libosmesa6: run 'sudo make system-deps' (or set MUJOCO_GL=egl where EGL works)"; exit 1; fi; \
	fi

bench: $(STAMP)
	$(VPY) bench/env_throughput.py
	$(VPY) bench/learner_update.py
	$(VPY) bench/distributed_throughput.py
	$(VPY) bench/tournament_throughput.py
	$(VPY) bench/service_load.py
	$(VPY) bench/train_throughput.py

# Each algorithm trained for 2M steps and evaluated (about 40 minutes here).
bench-learning: $(STAMP)
	$(VPY) bench/learning.py --out bench-results/learning $(ARGS)

clean-venv:
	rm -rf $(VENV)
