# Set-up and the two entry points of the README. Everything installs into .venv.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
PY := $(VENV)/bin/python
export DVC_NO_ANALYTICS := 1
export PYTHONUNBUFFERED := 1
# torch's OpenMP workers spin-wait by default; on 2 shared cores that costs up to 6× (BENCHMARKS.md).
export OMP_WAIT_POLICY := PASSIVE

.PHONY: run test lint bench clean constraints

# Every install takes the versions the documented numbers were measured with (constraints.txt says why).
CONSTRAINTS := -c constraints.txt

$(VENV)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first and pinned: this exact CPU build is on disk; nothing may pull another torch.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q $(CONSTRAINTS) -e .
	touch $@

# The tests also exercise the Zero-1-to-3 exporter and the Ray executor: the `export` and `ray` extras.
$(VENV)/.installed-dev: $(VENV)/.installed
	$(PY) -m pip install -q $(CONSTRAINTS) -e '.[dev,export,ray]'
	touch $@

run: $(VENV)/.installed
	$(VENV)/bin/pipeline run

# Two workers, a test file per worker at a time (module fixtures built once): 6.5 min instead of 9.6 on 2 cores.
test: $(VENV)/.installed-dev
	$(PY) -m pytest -n 2 --dist loadfile

lint: $(VENV)/.installed-dev
	$(VENV)/bin/ruff check .

# Pin what is installed now (after `pip install -U ...` in .venv); re-measure BENCHMARKS.md in the same change.
constraints: $(VENV)/.installed-dev
	{ sed -n '/^#/p' constraints.txt; $(PY) -m pip freeze --exclude-editable | grep -v '^torch=='; } > constraints.txt.new
	mv constraints.txt.new constraints.txt

clean:
	rm -rf artifacts/*/ artifacts/.resume dvc.lock
