# Every target bootstraps .venv from the project's own files when it is missing or stale.
PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test train bench system-deps clean-venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --upgrade pip
	$(VPY) -m pip install -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-osmesa} $(VPY) -m pytest -q

train: $(STAMP)
	$(VPY) -m envs.sumo_ant_v0 --games 3

# Debian's OSMesa, for headless rendering on the CPU (MUJOCO_GL=osmesa); needs root.
system-deps:
	@if ! ldconfig -p | grep -q libOSMesa; then \
		apt-get update && apt-get install -y --no-install-recommends libosmesa6; \
	fi

bench: $(STAMP)
	$(VPY) bench/env_throughput.py

clean-venv:
	rm -rf $(VENV)
