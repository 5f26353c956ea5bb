# Two commands on a fresh machine: `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV ?= .venv
# CPU build of PyTorch by default; override for a GPU machine, e.g. TORCH_SPEC=torch
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.evgrasp-installed
# The baseline networks (timm) in an environment of their own: timm needs torchvision, and
# torchvision's operators load only beside the torch build they were made for; there is no
# torchvision for the CPU torch above on PyPI, so this pair (a CUDA build on x86_64, which runs
# on the CPU too: ~5.5 GB) is installed beside it. Override for another platform, e.g.
# BASELINES_TORCH_SPEC="torch==2.9.1 torchvision==0.24.1" on aarch64.
BASELINES_VENV ?= .venv-baselines
BASELINES_TORCH_SPEC ?= torch==2.14.1 torchvision==0.29.1
BPY := $(BASELINES_VENV)/bin/python
BSTAMP := $(BASELINES_VENV)/.evgrasp-installed

.PHONY: setup setup-baselines demo demo-grasp test test-fast test-baselines lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e ".[test,deploy,bench,openvino]"
	touch $(STAMP)

setup: $(STAMP)

$(BSTAMP): pyproject.toml
	test -x $(BPY) || $(PYTHON) -m venv $(BASELINES_VENV)
	$(BPY) -m pip install -q --upgrade pip
	$(BPY) -c "import torchvision" 2>/dev/null || $(BPY) -m pip install -q $(BASELINES_TORCH_SPEC)
	$(BPY) -m pip install -q -e ".[test,baselines]"
	touch $(BSTAMP)

setup-baselines: $(BSTAMP)

demo: setup
	$(PY) tools/demo.py

# Oriented grasps: GR-ConvNet on event frames (recording-wise) and on the Cornell sample (5-fold)
demo-grasp: setup
	$(PY) tools/demo_grasp.py

test: setup setup-baselines
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -q
	$(BASELINES_VENV)/bin/pytest -q tests/test_baselines.py

# The baseline networks' tests alone, in their environment (timm + torchvision)
test-baselines: setup-baselines
	$(BASELINES_VENV)/bin/pytest -q tests/test_baselines.py

# The suite without the tests marked slow (real training, long CLI runs): under 90 s on 2 cores
test-fast: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -q -m "not slow"

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf runs .pytest_cache .ruff_cache
