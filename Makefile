# Two commands set everything up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo test bench lint clean

# pip's own wheel folders (its config's find-links): uv reads no pip config, so it is told them;
# `=`, not `:=`: pip is asked only when an install runs, not at every make test or make lint
FIND_LINKS = $(shell $(PYTHON) -m pip config get global.find-links 2>/dev/null || echo "$$PIP_FIND_LINKS")
# --compile-bytecode: pip compiles at install and uv does not; where PYTHONDONTWRITEBYTECODE is set
# (this machine, CI) every later interpreter would otherwise compile torch and Lightning from source
UV = $(VENV)/bin/uv pip install --compile-bytecode --python $(PY) $(foreach d,$(FIND_LINKS),--find-links $(d))

# Keep a torch that is already there (a GPU user's CUDA build); otherwise take 2.13.0, which
# resolves to the CPU wheel in this machine's wheel folder (2.13.0+cpu ranks above 2.13.0) and
# to the stock wheel elsewhere. uv installs in seconds what pip takes minutes for; where uv
# cannot be had (no registry), pip does it all.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	if $(PY) -m pip install -q uv; then \
	  $(PY) -c "import torch" 2>/dev/null || $(UV) "torch==2.13.0"; \
	  $(UV) -e ".[dev]"; \
	else \
	  $(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install "torch==2.13.0"; \
	  $(PY) -m pip install -e ".[dev]"; \
	fi
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m mirage_gsd demo --config configs/quickstart.yaml

# two workers (pytest-xdist), each taking whole test modules so a module fixture is built once; the
# modules holding slow tests go first (tests/conftest.py), so both workers finish together
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=20 tests

bench: $(STAMP)
	$(PY) bench/score.py
	$(PY) bench/train_step.py
	$(PY) bench/export_latency.py

# ruff (pyproject's [tool.ruff]) and the import contracts (pyproject's [tool.importlinter])
lint: $(STAMP)
	$(VENV)/bin/ruff check mirage_gsd backbones tests bench
	$(VENV)/bin/lint-imports

clean:
	rm -rf $(VENV) build *.egg-info
