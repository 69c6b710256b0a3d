# Two commands do all the set-up on a fresh machine with Python >= 3.10 and pip:
#   make demo   -- create .venv if missing, install wme, run the main job on the embedded default
#   make test   -- same venv, run the test suite
#   make docs   -- same venv, build the documentation site into site/ (warnings are errors)
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test venv bench docs clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[test,fqe,docs]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/wme evaluate pendulum --preset quick --workers 2 --no-stationarity --out runs/pendulum-quick

test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

bench: $(STAMP)
	$(BIN)/python benchmarks/performance/run_all.py

docs: $(STAMP)
	PYTHONPATH=src $(BIN)/mkdocs build --strict

clean:
	rm -rf $(VENV) .pytest_cache site
