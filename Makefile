# Set-up is automatic: every target creates .venv and installs the project on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CONFIG ?= config.toml

.PHONY: sim test lint format bench loopback soak clean node-deps

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

sim: $(STAMP)
	$(BIN)/swabd sim --config $(CONFIG) --episodes 1 --seed 1 --log logs/sim.mcap

# npm packages for the Node.js MCAP reader test (tests/test_log_node.py): installed locally into
# tests/node/node_modules when node and npm exist; never fails the build (the test then skips).
NODE_STAMP := tests/node/node_modules/.installed

$(NODE_STAMP): tests/node/package.json
	@if command -v node >/dev/null 2>&1 && command -v npm >/dev/null 2>&1; then \
		npm install --prefix tests/node --no-audit --no-fund --loglevel=error \
			&& touch $(NODE_STAMP) \
			|| echo "npm install failed: the Node.js MCAP test will be skipped"; \
	else \
		echo "node/npm not found: the Node.js MCAP test will be skipped"; \
	fi

node-deps: $(NODE_STAMP)

test: $(STAMP)
	-@$(MAKE) --no-print-directory node-deps
	$(BIN)/ruff check swabd protocols drivers hal_sim tests
	$(BIN)/ruff format --check swabd protocols drivers hal_sim tests
	$(BIN)/mypy
	$(BIN)/pytest

lint: $(STAMP)
	$(BIN)/ruff check swabd protocols drivers hal_sim tests
	$(BIN)/mypy

format: $(STAMP)
	$(BIN)/ruff format swabd protocols drivers hal_sim tests
	$(BIN)/ruff check --fix swabd protocols drivers hal_sim tests

loopback: $(STAMP)
	$(BIN)/swabd loopback --config $(CONFIG) --seed 1

# loopback sampling after sampling (one swabd sim-serve, one daemon) for MINUTES; last line JSON
MINUTES ?= 10
soak: $(STAMP)
	$(BIN)/swabd soak --config $(CONFIG) --minutes $(MINUTES)

bench: $(STAMP)
	$(BIN)/swabd sim --config $(CONFIG) --episodes 200 --seed 1 --json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
