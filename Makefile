# BuildScan developer commands. `make run` and `make test` set up .venv first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.buildscan-installed

.PHONY: setup run test lint bench clean-venv

setup: $(STAMP)

# torch is pinned explicitly: its CPU wheel is what we ship against, and an
# unpinned torch would pull several GB of CUDA libraries. It goes into the same pip
# run as the project, so everything is resolved once.
# A venv made before the lean install holds the full Open3D and PySide6 builds, whose
# files overlap open3d-cpu's and PySide6-Essentials' (uninstalling them would take shared
# files with them): such a venv is made afresh.
# pip byte-compiles one file at a time (half of its time); compileall does it on every
# core and skips the packages' own test suites, which nothing imports. Its failures are
# ignored, as pip ignores them: a few shipped files are templates or newer syntax.
$(STAMP): pyproject.toml
	if $(PY) -m pip show -qq open3d PySide6-Addons >/dev/null 2>&1; then rm -rf $(VENV); fi
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --no-compile torch==2.13.0 -e ".[dev]"
	$(PY) -m compileall -qq -j0 -x '/tests?/' $(VENV)/lib || true
	touch $(STAMP)

run: setup
	$(PY) main.py $(FILE)

test: setup
	$(PY) -m pytest

# Style, formatting and the import layers of pyproject.toml ([tool.importlinter]).
lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(VENV)/bin/lint-imports

bench: setup
	$(PY) benchmarks/bench_planes.py
	$(PY) benchmarks/bench_load.py
	xvfb-run -a -s "-screen 0 1600x1000x24" $(PY) benchmarks/bench_gui.py

clean-venv:
	rm -rf $(VENV)
