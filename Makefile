# Standalone (no apt ROS) workflow: everything comes from PyPI into $(VENV).
# Needs only python3 (3.11), git and make.

PYTHON ?= python3
VENV ?= .venv
PY = $(VENV)/bin/python
PIP = $(PY) -m pip

# Re-install when the requirements or the package metadata (entry points, data files) change.
VENV_STAMP = $(VENV)/.stamp-venv
TEST_STAMP = $(VENV)/.stamp-test-venv
PKG_META = setup.py setup.cfg package.xml

.PHONY: all venv test-venv demo test bench replay workspace clean distclean

all: test

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip

$(VENV_STAMP): $(PY) requirements.txt $(PKG_META)
	$(PIP) install -r requirements.txt
	$(PIP) install -e . --no-deps
	touch $@

$(TEST_STAMP): $(VENV_STAMP) requirements-test.txt
	$(PIP) install -r requirements-test.txt
	touch $@

venv: $(VENV_STAMP)

test-venv: $(TEST_STAMP)

# DDS discovery stays on this machine for the demo and the tests.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

demo: venv
	$(VENV)/bin/tosm_demo

test: test-venv
	$(PY) -m pytest test -q

bench: test-venv
	$(PY) bench/core.py
	$(PY) bench/replay.py
	$(PY) bench/workspace.py
	$(PY) bench/latency.py

# Score every bundled bag (exit code 1: some bag reached CRITICAL, as several do on purpose).
replay: venv
	$(VENV)/bin/tosm_replay bags --output out/replay || test $$? -eq 1

workspace: venv
	$(VENV)/bin/tosm_workspace --output out/workspace

clean:
	rm -rf build install log out .pytest_cache *.egg-info
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV)
