# The two entry points a newcomer needs: `make reproduce` and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The LeRobot integration's tests run in their own environment: LeRobot 0.7 needs Python >= 3.12,
# and torch for 3.12 comes from the index as the CUDA build (it runs on CPU). Built once, cached
# outside the checkout; `make test` builds it on first use unless LDMG_SKIP_LEROBOT is set.
# The first Python 3.12 found: python3.12 on PATH, else pyenv's (override: LEROBOT_PY=...).
LEROBOT_PY ?= $(firstword $(foreach p,python3.12 $(wildcard $(HOME)/.pyenv/versions/3.12*/bin/python3.12),\
  $(if $(shell $(p) --version 2>/dev/null),$(p))))
LEROBOT_VENV ?= $(HOME)/.cache/ldmg/venv-lerobot
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed

.PHONY: venv test lint typecheck format reproduce ablation clean test-lerobot lerobot-venv docs

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first, pinned: the CPU wheel; an open range would pull a multi-GB CUDA build.
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/pytest
	@if [ -n "$$LDMG_SKIP_LEROBOT" ]; then \
	  echo "make test: LeRobot integration tests skipped (LDMG_SKIP_LEROBOT is set)"; \
	else $(MAKE) --no-print-directory test-lerobot; fi

lerobot-venv: $(LEROBOT_STAMP)

# Rebuilt when pyproject.toml or this file changes (pip then installs only what is missing).
$(LEROBOT_STAMP): pyproject.toml Makefile
	@echo "make test: building the LeRobot test environment in $(LEROBOT_VENV) (once: about 1.5 GB download, 5.2 GB disk, 11-21 min measured; skip with LDMG_SKIP_LEROBOT=1)"
	@test -n "$(LEROBOT_PY)" || { echo "make test: no Python 3.12 found for the LeRobot tests: set LEROBOT_PY=/path/to/python3.12, or LDMG_SKIP_LEROBOT=1"; exit 1; }
	test -x $(LEROBOT_VENV)/bin/python || $(LEROBOT_PY) -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/pip install --quiet --upgrade pip
	$(LEROBOT_VENV)/bin/pip install --quiet torch==2.13.0 torchvision==0.28.0
	# ldmg's own dependencies, the lerobot extra and the bench extra (CubeTouch: the
	# `ldmg cubes eval --policy lerobot:DIR` tests and training); the tests import ldmg from src/.
	$(LEROBOT_VENV)/bin/pip install --quiet '.[lerobot,bench]' 'pytest>=8'
	$(LEROBOT_VENV)/bin/pip uninstall --quiet --yes ldmg
	touch $@

test-lerobot: $(LEROBOT_STAMP)
	PYTHONPATH=src $(LEROBOT_VENV)/bin/python -m pytest tests/integrations/test_lerobot.py \
	  tests/integrations/test_lerobot_flow.py

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The type checker on the library, the harness and the integrations (files in pyproject.toml).
typecheck: $(STAMP)
	$(BIN)/mypy

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

reproduce: $(STAMP)
	$(BIN)/ldmg cubes reproduce

ablation: $(STAMP)
	$(BIN)/ldmg cubes reproduce --ablation

# The docs site: regenerate the report (from results/) and the CLI reference (from each
# command's --help), then build into site/ (gitignored); strict: any warning fails.
docs: $(STAMP)
	$(BIN)/ldmg report build
	$(BIN)/ldmg report cli
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet

clean:
	rm -rf $(VENV) site build *.egg-info src/*.egg-info .pytest_cache .ruff_cache
