# The two commands of the README:  make example  |  make test
VENV ?= .venv
STAMP := $(VENV)/.installed

.PHONY: example test check-wheel setup clean

$(STAMP): pyproject.toml constraints.txt scripts/setup.sh scripts/system-packages.sh
	VENV=$(VENV) bash scripts/setup.sh
	touch $(STAMP)

setup: $(STAMP)

# The main job on the bundled example data.
example: $(STAMP)
	bash scripts/example.sh

# The test suite, one pytest worker per core (pytest-xdist; tests are spread as they finish).
test: $(STAMP)
	$(VENV)/bin/python -m pytest -n auto --dist worksteal

# The installed package: build the wheel, install it into a fresh venv, run fit, compare and
# bench sim --quick from a folder outside the checkout (CI runs it after the tests).
check-wheel: $(STAMP)
	VENV=$(VENV) bash scripts/check_wheel.sh

clean:
	rm -rf $(VENV) runs .pytest_cache
