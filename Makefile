# Set-up is automatic: every target creates .venv and installs the project on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CONFIG ?= config.toml

.PHONY: sim test lint format bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

sim: $(STAMP)
	$(BIN)/swabd sim --config $(CONFIG) --episodes 1 --seed 1

test: $(STAMP)
	$(BIN)/ruff check swabd drivers hal_sim tests
	$(BIN)/ruff format --check swabd drivers hal_sim tests
	$(BIN)/pytest

lint: $(STAMP)
	$(BIN)/ruff check swabd drivers hal_sim tests

format: $(STAMP)
	$(BIN)/ruff format swabd drivers hal_sim tests
	$(BIN)/ruff check --fix swabd drivers hal_sim tests

bench: $(STAMP)
	$(BIN)/swabd sim --config $(CONFIG) --episodes 200 --seed 1 --json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
