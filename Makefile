# fusereg: `make demo` runs the FUSE demo on two generated Anny bodies, `make test` the tests
# (under 10 minutes: the slow ones left out), `make test-slow` the slow ones, `make test-all`
# both (as .ci/run does).
# `make setup` (run by both) creates .venv once; it reruns only when pyproject.toml changes.

VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
# The stamp's name carries a hash of pyproject.toml, so editing dependencies triggers a reinstall.
STAMP  := $(VENV)/.setup-$(shell (sha256sum pyproject.toml 2>/dev/null || shasum -a 256 pyproject.toml) | cut -c1-16)

.PHONY: setup demo test test-slow test-all clean-setup

setup: $(STAMP)

$(STAMP):
	@# open3d needs libusb at import time; install it where apt-get exists and it is missing.
	@if command -v apt-get >/dev/null 2>&1 && ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get install -y libusb-1.0-0 || { $$SUDO apt-get update && $$SUDO apt-get install -y libusb-1.0-0; } \
			|| echo "warning: could not install libusb-1.0-0; open3d (point clouds) may fail to import"; \
	fi
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install --upgrade pip
	@# torch first, pinned: pip then keeps this build instead of pulling another one for the deps.
	$(PIP) install torch==2.13.0
	$(PIP) install -e '.[dev]'
	rm -f $(VENV)/.setup-*
	touch $@

demo: setup
	$(VENV)/bin/fusereg demo --out out/demo

test: setup
	$(PY) -m pytest -q -m "not slow"

test-slow: setup
	$(PY) -m pytest -q -m slow

test-all: test test-slow

clean-setup:
	rm -f $(VENV)/.setup-*
