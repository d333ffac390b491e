# The two set-up commands of the README: `make demo` and `make test`. Both start from nothing.
VENV   ?= .venv
PY     := $(VENV)/bin/python
DRAT   := $(VENV)/bin/drat
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)
DEMO_DIR ?= runs/demo
# pytest-xdist workers for `make test` (PYTEST_WORKERS=auto: one per core; 0: no workers);
# --dist loadgroup keeps the tests of one xdist_group (an installed plugin) in one worker
PYTEST_WORKERS ?= 2
# bytecode caches on even where the environment turns them off (PYTHONDONTWRITEBYTECODE):
# each drat process a test starts would compile drat's sources again (~0.4 s a process)
PYTEST := PYTHONDONTWRITEBYTECODE= $(PY) -m pytest -q -n $(PYTEST_WORKERS) --dist loadgroup

.PHONY: install demo test test-slow lint bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# the CPU build of torch (never let a dependency pull a CUDA build)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

install: $(STAMP)

demo: install
	rm -rf $(DEMO_DIR)
	$(DRAT) train --env point-robot --preset quick --run-dir $(DEMO_DIR)
	$(DRAT) eval $(DEMO_DIR)/checkpoints/latest.pt --tasks test

test: install
	$(PYTEST)

test-slow: install
	$(PYTEST) -m slow

lint: install
	$(VENV)/bin/ruff check src tests bench plugins registry
	$(VENV)/bin/ruff format --check src tests bench plugins registry
	$(VENV)/bin/mypy

bench: install
	$(PY) bench/bench_pearl.py
	@for f in bench/bench_*.py; do [ "$$f" = bench/bench_pearl.py ] || $(PY) $$f || exit 1; done

clean:
	rm -rf $(VENV) build dist src/*.egg-info
