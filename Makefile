# pivotd: `make demo` and `make test` work on a fresh machine (they build .venv first).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint bench venv clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,basler,genicam,mqtt]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/pivotd demo

# the whole suite on every core (pytest-xdist, pyproject's addopts), its wall time and the
# 15 slowest tests at the end; CI runs exactly this
test: $(STAMP)
	$(PY) -m ruff check .
	@start=$$(date +%s); $(PY) -m pytest -q -p no:cacheprovider --durations=15; rc=$$?; \
	  echo "make test: the suite took $$(( $$(date +%s) - start )) s wall"; exit $$rc

# the inner loop: every test not marked slow (CI still runs them all)
test-fast: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q -p no:cacheprovider -m "not slow"

bench: $(STAMP)
	for b in benchmarks/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build *.egg-info
