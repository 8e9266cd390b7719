# The two commands of the README: `make demo` (set up, then the end-to-end simulation demo) and `make test`.
SHELL := /bin/bash
export HF_HUB_OFFLINE := 1
export MUJOCO_GL ?= egl

.PHONY: setup demo test test-slow test-browser lint bench check-deps gpu-smoke

setup:
	@bash scripts/setup.sh

demo: setup
	.venv/bin/traj2action demo

test: setup
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .
	.venv/bin/pytest -m "not slow" -q

test-browser: setup
	.venv/bin/pytest -m browser -q -ra

test-slow: setup
	.venv/bin/pytest -m slow -q

lint: setup
	.venv/bin/ruff format .
	.venv/bin/ruff check --fix .

bench: setup
	.venv/bin/traj2action bench all

# The dependency ranges resolve for Python 3.12 and 3.13, alone and beside LeRobot 0.6 (metadata only).
check-deps: setup
	.venv/bin/python scripts/check_deps.py

# For whoever has a GPU: pi0-size bf16 training steps and sampled chunks, printed as JSON.
gpu-smoke: setup
	.venv/bin/traj2action bench gpu_smoke
