VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed
LOCK := requirements.lock
# pip-tools and what it needs, installed from the lock's own pins before pip-sync can run.
BOOTSTRAP := pip pip-tools build click packaging pyproject-hooks setuptools wheel
COMPILE := pip-compile --quiet --extra dev --allow-unsafe --strip-extras --no-emit-find-links \
	--no-emit-index-url --no-emit-trusted-host --output-file $(LOCK) pyproject.toml

.PHONY: install run test lint lock bench clean

install: $(STAMP)

# Everything comes from the lock: the bootstrap's pins, then pip-sync (which also removes what the
# lock does not hold), then the project itself without resolving anything. The lock is checked
# against pyproject.toml first; a disagreement stops here, before anything is installed from it.
$(STAMP): $(LOCK) pyproject.toml tools/lockcheck.py
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install --quiet --no-deps $$(python3 tools/lockcheck.py --lock $(LOCK) --pins $(BOOTSTRAP))
	$(PY) tools/lockcheck.py --lock $(LOCK)
	$(VENV)/bin/pip-sync --quiet $(LOCK)
	$(PIP) install --quiet --no-deps --no-build-isolation -e .
	$(PIP) check
	touch $(STAMP)

run: install
	$(VENV)/bin/polishcell serve --dev-admin-key

test: install
	$(VENV)/bin/ruff check app controller models sim tests tools
	$(VENV)/bin/mypy
	$(PY) -m pytest -q --durations=15

# Re-resolve the lock to the newest releases pyproject.toml allows (torch stays the +cpu build that
# pip finds on this machine). Commit the new lock only after the full suite passes on it.
lock: install
	$(VENV)/bin/$(COMPILE) --upgrade
	$(PY) tools/lockcheck.py --lock $(LOCK)

bench: install
	$(VENV)/bin/polishcell bench sim

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
