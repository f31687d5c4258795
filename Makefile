# One-command setup + tests on a fresh machine (only Python 3.11 needed): `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.evojax-installed
PYTEST_ARGS ?=

.PHONY: test demo setup clean-venv

setup: $(STAMP)

$(STAMP): requirements/runtime.txt requirements/test.txt requirements/test-nodeps.txt requirements/metaworld.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements/runtime.txt -r requirements/test.txt
	$(PY) -m pip install -q --no-deps -r requirements/test-nodeps.txt
	$(PY) -m pip install -q --no-deps -r requirements/metaworld.txt
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile tests $(PYTEST_ARGS)

demo: $(STAMP)
	PY=$(PY) bash scripts/demo.sh

clean-venv:
	rm -rf $(VENV)
