# The two commands of the README:  make example  |  make test
VENV ?= .venv
STAMP := $(VENV)/.installed

.PHONY: example test setup clean

$(STAMP): pyproject.toml constraints.txt scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh
	touch $(STAMP)

setup: $(STAMP)

# The main job on the bundled example data.
example: $(STAMP)
	bash scripts/example.sh

# The test suite.
test: $(STAMP)
	$(VENV)/bin/python -m pytest

clean:
	rm -rf $(VENV) runs .pytest_cache
