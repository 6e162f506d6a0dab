# The two set-up commands are `make demo` and `make test`; both build .venv on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE := 1

.PHONY: demo test test-all lint bench venv clean

# Re-install when pyproject.toml is newer than the stamp (i.e. it changed).
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first, pinned: the CPU wheel on this machine's disk; a bare range would pull a CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[all]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rcmctl solve-init --problem problems/panda.toml

test: $(STAMP)
	$(PY) -m pytest -q

test-all: $(STAMP)
	$(PY) -m pytest -q -m ""

lint: $(STAMP)
	$(VENV)/bin/ruff check rcmctl perception tests
	$(VENV)/bin/ruff format --check rcmctl perception tests

bench: $(STAMP)
	$(VENV)/bin/rcmctl bench kinematics

clean:
	rm -rf $(VENV) build *.egg-info
