# Two commands for a newcomer: `make run` and `make test`. Everything else is a helper of those.
PYTHON ?= python3
VENV ?= .venv
HOST ?= 127.0.0.1
PORT ?= 8000
PY := $(VENV)/bin/python
# `make run` installs what the service needs; `make test` adds the test and benchmark extras (most of the size).
RUNTIME := $(VENV)/.installed-runtime
DEV := $(VENV)/.installed-dev

.PHONY: run test venv web lint typecheck pytest browser bench clean

venv: $(DEV)

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

# Editable installs put the checkout on sys.path (pyproject.toml: [tool.setuptools] package-dir).
$(RUNTIME): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e .
	touch $@

$(DEV): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e '.[test,bench,ray]'
	touch $@ $(RUNTIME)

# three.js is committed under app/web/static/vendor/ (with its licence), so neither `make run` nor a wheel needs
# npm. This refreshes it from the npm registry after a version change in app/web/package.json.
web:
	cd app/web && npm ci --no-audit --no-fund --silent
	cp app/web/node_modules/three/build/three.module.js app/web/node_modules/three/build/three.core.js \
	   app/web/node_modules/three/examples/jsm/controls/OrbitControls.js app/web/node_modules/three/LICENSE \
	   app/web/static/vendor/

run: $(RUNTIME)
	$(VENV)/bin/sparseshape serve --host $(HOST) --port $(PORT)

# Debian's Chromium for the browser test (root on CI machines; skipped quietly where it is already there).
browser:
	@command -v chromium >/dev/null 2>&1 || (apt-get update -qq && apt-get install -y -qq chromium chromium-driver >/dev/null)

lint: $(DEV)
	$(VENV)/bin/ruff check sparseshape sparseshape_client app workers bench tests migrations
	$(VENV)/bin/lint-imports --no-cache --no-logo

typecheck: $(DEV)
	$(VENV)/bin/mypy sparseshape sparseshape_client app workers

pytest: $(DEV) browser
	$(PY) -m pytest $(PYTEST_ARGS)

test: lint typecheck pytest

bench: $(DEV)
	$(PY) -m bench.core

clean:
	rm -rf $(VENV) app/web/node_modules
