# The two commands of the README: `make demo` (set up, then the end-to-end simulation demo) and `make test`.
SHELL := /bin/bash
export HF_HUB_OFFLINE := 1
export MUJOCO_GL ?= egl

.PHONY: setup demo test test-slow lint bench

setup:
	@bash scripts/setup.sh

demo: setup
	.venv/bin/traj2action demo

test: setup
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .
	.venv/bin/pytest -m "not slow" -q

test-slow: setup
	.venv/bin/pytest -m slow -q

lint: setup
	.venv/bin/ruff format .
	.venv/bin/ruff check --fix .

bench: setup
	.venv/bin/traj2action bench all
