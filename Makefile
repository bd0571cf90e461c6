VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed

.PHONY: install run test lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e '.[dev]'
	touch $(STAMP)

run: install
	$(VENV)/bin/polishcell serve --dev-admin-key

test: install
	$(VENV)/bin/ruff check app controller models sim tests
	$(VENV)/bin/mypy
	$(PY) -m pytest -q

bench: install
	$(VENV)/bin/polishcell bench sim

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
