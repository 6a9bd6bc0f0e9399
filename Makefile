# Set-up and the two entry points of the README. Everything lands in .venv (Python 3.12).
PYTHON := $(shell scripts/find_python.sh)
VENV := .venv
EXTRAS := models,deploy,ray,perception,test

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -e ".[$(EXTRAS)]"
	touch $@

.PHONY: install demo test paper-table
install: $(VENV)/.installed

# The main job on the sample dataset shipped in datasets/.
demo: $(VENV)/.installed
	HF_HUB_OFFLINE=1 PATH="$(CURDIR)/$(VENV)/bin:$$PATH" bash scripts/demo.sh

# The test suite (CI runs exactly this).
test: $(VENV)/.installed
	HF_HUB_OFFLINE=1 $(VENV)/bin/python -m pytest -q

# The paper's paired table from nothing (scripts/paper_table.sh): QUICK=1 for the small size.
OUT ?= out/paper_table
paper-table: $(VENV)/.installed
	PATH="$(CURDIR)/$(VENV)/bin:$$PATH" bash scripts/paper_table.sh $(if $(QUICK),--quick) --out $(OUT)
