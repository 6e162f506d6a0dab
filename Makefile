# The two set-up commands are `make demo` and `make test`; both build .venv on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# The torch requirement installed before the project. The default is the CPU wheel; on a GPU
# machine pass a CUDA build, e.g. `make test TORCH=torch==2.13.0 TORCH_INDEX=--index-url=URL`.
TORCH ?= torch==2.13.0
TORCH_INDEX ?=
STAMP := $(VENV)/.installed

export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE := 1

.PHONY: demo test test-all lint bench venv clean

# Re-install when pyproject.toml or setup.py is newer than the stamp (i.e. it changed).
$(STAMP): pyproject.toml setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first, pinned (TORCH): a bare range would pull a multi-GB CUDA build.
	$(PY) -m pip install --quiet $(TORCH_INDEX) "$(TORCH)"
	$(PY) -m pip install --quiet -e ".[all]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rcmctl solve-init --problem problems/panda.toml

test: $(STAMP)
	$(PY) -m pytest -q

# also the slow end-to-end tests, among them the wheel installed into a fresh venv
test-all: $(STAMP)
	TORCH="$(TORCH)" $(PY) -m pytest -q -m ""

lint: $(STAMP)
	$(VENV)/bin/ruff check rcmctl perception tests examples setup.py
	$(VENV)/bin/ruff format --check rcmctl perception tests examples setup.py

bench: $(STAMP)
	$(VENV)/bin/rcmctl bench kinematics

clean:
	rm -rf $(VENV) build *.egg-info
