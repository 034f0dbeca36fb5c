# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
DEMO := demo-out

.PHONY: demo test test-fast lint clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@ $(VENV)/.installed

demo: $(VENV)/.installed
	$(BIN)/seacolour simulate $(DEMO) --n-images 200 --size 340x256 --seed 0 --overwrite
	$(BIN)/seacolour run $(DEMO) --out $(DEMO)/seacolour/run --compare --truth $(DEMO)-truth \
		--overwrite

# One pytest worker per core, a test file per worker at a time (its module fixtures are
# built once).
PYTEST := $(BIN)/python -m pytest -q -n logical --dist loadfile

test: $(VENV)/.installed-test
	$(BIN)/ruff check src tests benchmarks
	$(PYTEST)

test-fast: $(VENV)/.installed-test
	$(BIN)/ruff check src tests benchmarks
	$(PYTEST) -m "not slow"

lint: $(VENV)/.installed-test
	$(BIN)/ruff check src tests benchmarks

clean:
	rm -rf $(VENV) $(DEMO) $(DEMO)-truth
