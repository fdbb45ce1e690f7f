# warpmag: the two set-up commands are `make demo` and `make test` (see README.md).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# a stable kernel cache, so repeated runs skip Warp's compile step
export WARP_CACHE_PATH ?= $(CURDIR)/.warp_cache

.PHONY: install demo test test-gpu clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test]"
	touch $@

install: $(VENV)/.installed

# Runs the bar magnet at a size that finishes in about a minute on a CPU; writes out/bar_magnet/.
demo: install
	$(VENV)/bin/warpmag run bar_magnet --steps 3000 --frames 30 --out out/bar_magnet --overwrite

# in parallel, one worker per core (pytest-xdist); each test writes only under its own tmp_path
test: install
	$(PY) -m pytest -q -n auto

# the same suite on the first GPU
test-gpu: install
	$(PY) -m pytest -q --device cuda:0

clean:
	rm -rf $(VENV) .warp_cache out .pytest_cache
