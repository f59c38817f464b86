# Standalone (no apt ROS) workflow: everything comes from PyPI into $(VENV).
# Needs only python3, git and make.  Python 3.11 made the lock files; 3.12 and 3.13 have wheels
# of the key pinned packages (pin, mujoco, ROS, numpy), 3.10 has none of numpy 2.4 / mujoco 4.
#
# The environment is pinned: requirements.lock (runtime) and requirements-test.lock (tests) give
# the exact version of every package, pip and setuptools included; `make venv` / `make test-venv`
# install from them (the package itself is built by the pinned setuptools: no build isolation).
# requirements.txt and requirements-test.txt are the human-edited inputs: after editing one, run
# `make lock` and commit the lock files with it (the venv targets refuse lock files made from
# other inputs).

PYTHON ?= python3
VENV ?= .venv
PY = $(VENV)/bin/python
PIP = $(PY) -m pip

LOCK = requirements.lock
TEST_LOCK = requirements-test.lock
LOCK_INPUTS = requirements.txt requirements-test.txt
# pip itself is pinned by the lock files' pip== line.
PIP_VERSION = $(shell sed -n 's/^pip==//p' $(LOCK))
# Digest of the inputs, recorded in the lock files' headers.
INPUTS_DIGEST = $(PYTHON) -c "import hashlib, sys; print(hashlib.sha256(b''.join(open(f, 'rb').read() for f in sys.argv[1:])).hexdigest()[:16])" $(LOCK_INPUTS)
# `make lock`'s list of a venv: every distribution pip installed, name==version (pip inspect).
# Left out: the egg-info metadata that the ROS wheels carry inside them for their Python
# packages (action_msgs, rclpy, ...; not on PyPI, they come with their wheel), editable
# installs and the project itself.
LOCK_LIST = import json, sys; d = json.load(sys.stdin)["installed"]; print("\n".join(sorted((x["metadata"]["name"] + "==" + x["metadata"]["version"] for x in d if x.get("installer") == "pip" and not (x.get("direct_url") or {}).get("dir_info", {}).get("editable") and x["metadata"]["name"].lower().replace("_", "-") != "tosm-monitor"), key=str.lower)))

# Re-install when a lock file or the package metadata (entry points, data files) change.
VENV_STAMP = $(VENV)/.stamp-venv
TEST_STAMP = $(VENV)/.stamp-test-venv
PKG_META = setup.py setup.cfg package.xml

.PHONY: all venv test-venv demo test bench replay workspace lock check-lock clean distclean

all: test

$(PY):
	$(PYTHON) -m venv $(VENV)

$(VENV_STAMP): $(PY) $(LOCK) $(PKG_META) | check-lock
	$(PIP) install pip==$(PIP_VERSION)
	$(PIP) install -r $(LOCK)
	$(PIP) install -e . --no-deps --no-build-isolation
	touch $@

$(TEST_STAMP): $(VENV_STAMP) $(TEST_LOCK) | check-lock
	$(PIP) install -r $(TEST_LOCK)
	touch $@

venv: $(VENV_STAMP)

test-venv: $(TEST_STAMP)

# The lock files must have been made from the current requirements*.txt.
check-lock:
	@digest=$$($(INPUTS_DIGEST)); for lock in $(LOCK) $(TEST_LOCK); do \
	  grep -q "^# inputs digest: $$digest$$" $$lock || { \
	    echo "$$lock was not made from the current $(LOCK_INPUTS): run 'make lock'" >&2; \
	    exit 1; }; done

# Re-resolve requirements*.txt in fresh throw-away venvs and pin every package.  The test set
# is resolved first, after upgrading the venv's own pip and setuptools (the setuptools that
# Python 3.11's venv seeds, 65.5, cannot be imported on Python 3.12+); the runtime set is then
# installed with that lock as constraints and the same pip and setuptools, so that
# requirements.lock is the runtime part of requirements-test.lock, with the same versions.
# Packages pinned before keep their versions (the previous requirements-test.lock is a
# constraint: adding a package moves nothing else); `make lock UPGRADE=1` re-resolves all.
lock:
	@set -e; tmp=$$(mktemp -d); trap 'rm -rf "$$tmp"' EXIT; \
	digest=$$($(INPUTS_DIGEST)); keep=""; \
	if [ -z "$(UPGRADE)" ] && [ -f $(TEST_LOCK) ]; then \
	  grep -v '^#' $(TEST_LOCK) > $$tmp/previous.lock; keep="-c $$tmp/previous.lock"; fi; \
	write() { env=$$1; out=$$2; how=$$3; \
	  { echo "# $$out: the exact version of every package pip installed in a fresh venv"; \
	    echo "# after $$how."; \
	    echo "# Made by 'make lock' on $$(date -u +%Y-%m-%d) with Python $$($$env/bin/python -c 'import platform as p; print(p.python_version(), p.system(), p.machine())')."; \
	    echo "# Do not edit: edit requirements.txt or requirements-test.txt and run 'make lock'."; \
	    echo "# inputs digest: $$digest"; \
	    $$env/bin/python -m pip --quiet inspect | $$env/bin/python -c '$(LOCK_LIST)'; \
	  } > $$out.tmp; mv $$out.tmp $$out; echo "wrote $$out"; }; \
	echo "== resolving requirements-test.txt in a fresh venv ($$tmp/test)"; \
	$(PYTHON) -m venv $$tmp/test; \
	$$tmp/test/bin/python -m pip install --quiet --upgrade pip setuptools $$keep; \
	$$tmp/test/bin/python -m pip install --quiet -r requirements-test.txt $$keep; \
	write $$tmp/test $(TEST_LOCK) "'pip install --upgrade pip setuptools' and 'pip install -r requirements-test.txt'"; \
	pins="pip==$$(sed -n 's/^pip==//p' $(TEST_LOCK)) setuptools==$$(sed -n 's/^setuptools==//p' $(TEST_LOCK))"; \
	echo "== installing requirements.txt in a fresh venv ($$tmp/run), constrained by $(TEST_LOCK)"; \
	$(PYTHON) -m venv $$tmp/run; \
	$$tmp/run/bin/python -m pip install --quiet $$pins; \
	$$tmp/run/bin/python -m pip install --quiet -r requirements.txt -c $(TEST_LOCK); \
	write $$tmp/run $(LOCK) "'pip install $$pins' and 'pip install -r requirements.txt -c $(TEST_LOCK)'"

# DDS discovery stays on this machine for the demo and the tests.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

demo: venv
	$(VENV)/bin/tosm_demo

test: test-venv
	$(PY) -m pytest test -q

bench: test-venv
	$(PY) bench/core.py
	$(PY) bench/replay.py
	$(PY) bench/replay_memory.py
	$(PY) bench/workspace.py
	$(PY) bench/latency.py
	$(PY) bench/governor.py
	$(PY) bench/plan_check.py
	$(PY) bench/fleet.py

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
