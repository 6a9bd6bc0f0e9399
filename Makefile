# Set-up and the two entry points of the README. Everything lands in .venv (Python 3.12).
PYTHON := $(shell scripts/find_python.sh)
VENV := .venv
EXTRAS := models,deploy,ray,perception,test

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -e ".[$(EXTRAS)]"
	touch $@

# The LIBERO backend's own venv (hf-libero pins mujoco < 3.4): the libero extra, assets linked.
LIBERO_VENV := .venv-libero
$(LIBERO_VENV)/.installed: pyproject.toml scripts/install_libero.sh
	bash scripts/install_libero.sh $(LIBERO_VENV)
	touch $@

.PHONY: install demo test paper-table libero test-libero
install: $(VENV)/.installed
libero: $(LIBERO_VENV)/.installed

# The LIBERO tests (CI runs them through .ci/libero.sh, where a skip is a failure).
test-libero: $(LIBERO_VENV)/.installed
	CEREVLA_REQUIRE_LIBERO=1 HF_HUB_OFFLINE=1 MUJOCO_GL=egl $(LIBERO_VENV)/bin/python -m pytest -q -rs tests/test_libero.py

# The main job on the sample dataset shipped in datasets/.
demo: $(VENV)/.installed
	HF_HUB_OFFLINE=1 PATH="$(CURDIR)/$(VENV)/bin:$$PATH" bash scripts/demo.sh

# The test suite (CI runs exactly this), on every core up to 4 (pytest-xdist); a file's tests
# share a worker, so its module fixtures are built once; files are handed out in the order
# tests/conftest.py puts them (the longest first), not by their number of tests.
test: $(VENV)/.installed
	HF_HUB_OFFLINE=1 $(VENV)/bin/python -m pytest -q -rs -n auto --maxprocesses=4 --dist loadfile --no-loadscope-reorder

# The paper's paired table from nothing (scripts/paper_table.sh): QUICK=1 for the small size.
OUT ?= out/paper_table
paper-table: $(VENV)/.installed
	PATH="$(CURDIR)/$(VENV)/bin:$$PATH" bash scripts/paper_table.sh $(if $(QUICK),--quick) --out $(OUT)
