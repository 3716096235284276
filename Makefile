# Quickstart: `make demo` (the main job on a built-in synthetic example) and `make test`.
# Each target first installs into .venv whatever is missing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.weakrect-installed

.PHONY: install demo test lint format bench bench-train presets rotations clean

install: $(STAMP)

# torch==2.13.0 first: it is the CPU build on this machine's disk; an unpinned torch pulls a CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	# setuptools prints a notice on every editable install of a flat layout (not a problem of this
	# project's metadata: `pip wheel .` prints none); the install's UserWarnings are silenced
	PYTHONWARNINGS=ignore::UserWarning $(PY) -m pip install -q -e '.[dev,dask]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) examples/demo.py

# two test processes, one per core of the 2-core CI machine (most tests run on one core); a file's
# tests stay in one process, so its module fixtures are built once
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile

# ruff as linter and formatter (settings in pyproject.toml); `make format` rewrites what `make lint` rejects
lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: $(STAMP)
	$(PY) -m ruff check --fix .
	$(PY) -m ruff format .

bench: $(STAMP)
	$(PY) bench/bench_preprocess.py

bench-train: $(STAMP)
	$(PY) bench/bench_train.py

presets: $(STAMP)
	$(PY) bench/presets.py

# --rotations pairwise against graph on rendered rooms, planar walls and 7-Scenes (ground truth)
rotations: $(STAMP)
	$(PY) bench/rotations.py

clean:
	rm -rf demo_out bench_out .pytest_cache
