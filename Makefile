# Set-up is automatic: every target creates .venv and installs the project on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CONFIG ?= config.toml

# The locator's landmark provider (docs/position.md) for its tests: the wheel, which holds the
# face mesh's models, and the two packages its face mesh imports (numpy, OpenCV and matplotlib
# are the project's). Its other declared dependencies are not imported by the face mesh and are
# left out: jax and jaxlib (~380 MB) and opencv-contrib-python, a second cv2 package over
# opencv-python-headless. systemd/install.sh installs the same.
MEDIAPIPE_WHEEL := 'mediapipe==0.10.14' 'protobuf>=4.25.3,<5' 'attrs>=19.1'

.PHONY: sim test lint format bench loopback soak clean node-deps firmware firmware-toolchain browser console-test install-check realsense-deps

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	$(BIN)/pip install --quiet --no-deps $(MEDIAPIPE_WHEEL)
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

# The pump board's firmware (firmware/, docs/pump_firmware.md): avr-gcc + avr-libc for the ELF,
# simavr for its tests and the hal_sim `firmware` backend. Debian's packages are installed with
# apt-get when a tool is missing (CI runs as root; elsewhere through sudo when there is one).
FIRMWARE_PACKAGES := gcc-avr avr-libc binutils-avr simavr libsimavr-dev libelf-dev pkg-config
firmware-toolchain:
	@if ! command -v avr-gcc >/dev/null 2>&1 || ! command -v avr-size >/dev/null 2>&1 \
		|| ! test -f /usr/include/simavr/sim_avr.h || ! pkg-config --exists libelf; then \
		SUDO=; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
		echo "installing the firmware toolchain: $(FIRMWARE_PACKAGES)"; \
		$$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq \
			--no-install-recommends $(FIRMWARE_PACKAGES); \
	fi

# pyrealsense2 (the locator's camera driver and its software_device tests) loads libusb-1.0.
realsense-deps:
	@if ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then \
		SUDO=; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
		echo "installing libusb-1.0-0 (pyrealsense2)"; \
		$$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq \
			--no-install-recommends libusb-1.0-0; \
	fi

firmware: firmware-toolchain
	$(MAKE) --no-print-directory -C firmware all

# The console's browser tests (tests/test_console_browser.py, docs/console.md): Debian's
# Chromium and its chromedriver, driven by Selenium; installed with apt-get when missing, as
# the firmware toolchain.
BROWSER_PACKAGES := chromium chromium-driver
browser:
	@if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then \
		SUDO=; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
		echo "installing the browser for the console tests: $(BROWSER_PACKAGES)"; \
		$$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq \
			--no-install-recommends $(BROWSER_PACKAGES); \
	fi

# the console's tests alone; screenshots in tests/artifacts/console/
console-test: $(STAMP) browser
	$(BIN)/pytest tests/test_live.py tests/test_console.py tests/test_console_browser.py

test: $(STAMP) firmware realsense-deps browser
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

# systemd/README.md's install steps (systemd/install.sh) into a staged root under /tmp, then one
# sampling through the installed daemon started as its unit starts it (tests/install_check.py).
# As root (it creates the swabd system user); KEEP=1 keeps the staged root.
install-check: $(STAMP)
	$(BIN)/python -m tests.install_check $(if $(KEEP),--keep)

bench: $(STAMP)
	$(BIN)/swabd sim --config $(CONFIG) --episodes 200 --seed 1 --json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
	$(MAKE) -C firmware clean
