# The two commands of the README. Both create .venv on a fresh machine and install what they need.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= out
# pytest workers: JAX compiles one module at a time on one core, so two workers use both cores
# of the reference 2-core machine (JOBS=0 runs in one process).
JOBS ?= 2

.PHONY: demo test docs bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed-run: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e .
	touch $@

# The docs extra too: tests/test_docs.py builds the site.
$(VENV)/.installed-test: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[test,docs]'
	touch $@ $(VENV)/.installed-run

$(VENV)/.installed-docs: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[docs]'
	touch $@ $(VENV)/.installed-run

## demo: the paper's 3rd-to-4th upshift, figures and metrics written to $(OUT)/
demo: $(VENV)/.installed-run
	$(BIN)/dctjax demo --out $(OUT)

## test: ruff (lint and format check), then the whole default test suite (slow studies excluded: make test PYTEST_ARGS="-m slow")
test: $(VENV)/.installed-test
	$(BIN)/ruff check src tests benchmarks optimise calibration notebooks docs/gen_pages.py
	$(BIN)/ruff format --check src tests benchmarks optimise calibration docs/gen_pages.py
	$(BIN)/python -m pytest -n $(JOBS) --dist loadgroup $(PYTEST_ARGS)

## docs: the documentation site in build/site/ (pages in docs/, the parameter table, API reference and tutorials generated from the code and notebooks); warnings are errors
# The two variables silence a notice that mkdocs-material prints on every build.
docs: $(VENV)/.installed-docs
	NO_MKDOCS_2_WARNING=1 DISABLE_MKDOCS_2_WARNING=true $(BIN)/mkdocs build --strict

## bench: speed, gradient cost, Monte-Carlo throughput, work-precision (benchmarks/results.json)
bench: $(VENV)/.installed-test
	$(BIN)/python -m benchmarks.run
	$(BIN)/python -m benchmarks.montecarlo --out benchmarks/montecarlo.json

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache build/site
