# The two commands of the README. Both create .venv on a fresh machine and install what they need.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= out

.PHONY: demo test bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed-run: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@ $(VENV)/.installed-run

## demo: the paper's 3rd-to-4th upshift, figures and metrics written to $(OUT)/
demo: $(VENV)/.installed-run
	$(BIN)/dctjax demo --out $(OUT)

## test: ruff, then the whole default test suite (slow studies excluded: make test PYTEST_ARGS="-m slow")
test: $(VENV)/.installed-test
	$(BIN)/ruff check src tests benchmarks optimise calibration notebooks
	$(BIN)/python -m pytest $(PYTEST_ARGS)

## bench: speed, gradient cost, Monte-Carlo throughput, work-precision (benchmarks/results.json)
bench: $(VENV)/.installed-test
	$(BIN)/python -m benchmarks.run
	$(BIN)/python -m benchmarks.montecarlo --out benchmarks/montecarlo.json

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
