# Every target bootstraps .venv from the project's own files when it is missing or stale.
PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test train bench bench-learning system-deps clean-venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --upgrade pip
	$(VPY) -m pip install -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-osmesa} $(VPY) -m pytest -q

# The self-play trainer on its defaults (the paper's PC preset, 10 updates: about 10 minutes here).
# Extra flags: make train ARGS="--algo clip --run-id clip-try"
train: $(STAMP)
	$(VPY) selfplay/train.py --local $(ARGS)

# Debian's OSMesa, for headless rendering on the CPU (MUJOCO_GL=osmesa); needs root.
system-deps:
	@if ! ldconfig -p | grep -q libOSMesa; then \
		apt-get update && apt-get install -y --no-install-recommends libosmesa6; \
	fi

bench: $(STAMP)
	$(VPY) bench/env_throughput.py
	$(VPY) bench/learner_update.py
	$(VPY) bench/distributed_throughput.py
	$(VPY) bench/tournament_throughput.py

# Each algorithm trained for 2M steps and evaluated (about 40 minutes here).
bench-learning: $(STAMP)
	$(VPY) bench/learning.py --out bench-results/learning $(ARGS)

clean-venv:
	rm -rf $(VENV)
