# The two commands of the README:  make example  |  make test
VENV ?= .venv
STAMP := $(VENV)/.installed

.PHONY: example test check-wheel setup clean

# Bytecode is cached for the checkout's package and its tests: PYTHONDONTWRITEBYTECODE, if the
# environment sets it, is not passed on. make test starts many Python processes (pytest
# workers, CLI subprocesses, process pools); without the cache each compiles s2r_sysid again
# and each worker re-rewrites the test modules (measured on the subprocess-heavy test files:
# 57.6 s of CPU without, 32.3 s with).
unexport PYTHONDONTWRITEBYTECODE

$(STAMP): pyproject.toml constraints.txt scripts/setup.sh scripts/system-packages.sh
	VENV=$(VENV) bash scripts/setup.sh
	touch $(STAMP)

setup: $(STAMP)

# The main job on the bundled example data.
example: $(STAMP)
	bash scripts/example.sh

# The test suite, one pytest worker per core (pytest-xdist; tests are spread as they finish),
# ending with its 10 slowest tests (the suite's time is watched: make test stays under 5 min).
test: $(STAMP)
	$(VENV)/bin/python -m pytest -n auto --dist worksteal --durations=10

# The installed package: build the wheel, install it into a fresh venv, run fit, compare and
# bench sim --quick from a folder outside the checkout (CI runs it after the tests).
check-wheel: $(STAMP)
	VENV=$(VENV) bash scripts/check_wheel.sh

clean:
	rm -rf $(VENV) runs .pytest_cache
