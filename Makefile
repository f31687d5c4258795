# `make demo`: runtime dependencies into .venv/, then scripts/demo.sh. `make test`: adds the test
# set and runs the suite. Needs Python 3.11 or 3.12: found, or given as `make ... PYTHON=/path/to/it`.
PYTHON ?=
VENV ?= .venv
PY := $(VENV)/bin/python
RUNTIME_STAMP := $(VENV)/.evojax-runtime
STAMP := $(VENV)/.evojax-installed
PYTEST_ARGS ?=

.PHONY: test demo demo-full setup setup-runtime clean-venv

setup-runtime: $(RUNTIME_STAMP)
setup: $(STAMP)

$(RUNTIME_STAMP): requirements/runtime.txt pyproject.toml
	test -x $(PY) || { py=$$(bash scripts/find_python.sh "$(PYTHON)") && $$py -m venv $(VENV); }
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements/runtime.txt
	$(PY) -m pip install -q --no-deps -e .
	touch $@

# The test set on top of the runtime set (installed together, so the runtime pins hold); optional
# benchmark-client sets (requirements/*.txt beyond these) are installed in this recipe too.
$(STAMP): $(RUNTIME_STAMP) requirements/test.txt requirements/test-nodeps.txt requirements/metaworld.txt
	$(PY) -m pip install -q -r requirements/runtime.txt -r requirements/test.txt
	$(PY) -m pip install -q --no-deps -r requirements/test-nodeps.txt
	$(PY) -m pip install -q --no-deps -r requirements/metaworld.txt
	touch $@

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder tests $(PYTEST_ARGS)

demo: $(RUNTIME_STAMP)
	PY=$(PY) bash scripts/demo.sh

# The longer run: image augmentation over the whole hue circle, evaluated on unseen scenes too.
demo-full: $(RUNTIME_STAMP)
	PY=$(PY) DEMO_CONFIG=demo_full DEMO_TASKS="$${DEMO_TASKS:-press_button}" \
	  DEMO_VARIANTS="$${DEMO_VARIANTS:-default table_color distractors}" bash scripts/demo.sh

clean-venv:
	rm -rf $(VENV)
