# Fresh-machine set-up and the two README commands.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: venv run test test-busy bench clean

$(BIN)/mrrctl: pyproject.toml requirements.lock
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c requirements.lock -e '.[test]'
	touch $(BIN)/mrrctl

venv: $(BIN)/mrrctl

run: venv
	$(BIN)/mrrctl up

test: venv
	$(BIN)/lint-imports  # the import contracts of pyproject.toml, before the suite
	$(BIN)/python -m pytest -p randomly  # random order (pytest-randomly; the seed is printed)

test-busy: venv
	$(BIN)/python -m bench.busy --runs $(or $(RUNS),1)  # the suite beside CPU and memory hogs (bench/busy.py)

bench: venv
	$(BIN)/mrrctl bench control --json

clean:
	rm -rf $(VENV)
