# Set-up and entry points.  Every target creates the virtual environment first if it is missing.
VENV ?= .venv
PY := $(VENV)/bin/python
EXTRAS ?= test,faces,train,eval,sface

.PHONY: demo test test-latest bench fuzz eval-doc clean

# the versions in constraints.txt were tested together; test-latest tries the newest releases in a
# venv of its own, so that a release that breaks occgen shows as a failing check, not a broken build
$(VENV)/.installed: pyproject.toml setup.py constraints.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -c constraints.txt -e ".[$(EXTRAS)]"
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/occgen demo --out demo-out

# the linter (ruff, its rules in pyproject.toml), then the suite in two processes (pytest-xdist), each
# test file in one of them and the Ray tests together: tests/conftest.py
test: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -n 2 --dist loadgroup

test-latest:
	python3 -m venv .venv-latest
	.venv-latest/bin/python -m pip install --quiet --disable-pip-version-check --upgrade -e ".[$(EXTRAS)]"
	.venv-latest/bin/python -m pytest -q

bench: $(VENV)/.installed
	$(PY) bench/run_all.py

# the readers' fuzzers at twenty times the suite's share, from fresh random seeds (about 15 minutes)
fuzz: $(VENV)/.installed
	OCCGEN_FUZZ_EXAMPLES=6000 OCCGEN_FUZZ_RANDOM=1 $(PY) -m pytest -q -n 2 tests/hostile/test_fuzz.py

# the docs' evaluation figures, from the documented commands (about 35 minutes on two cores)
eval-doc: $(VENV)/.installed
	$(PY) -m scripts.evaldoc

clean:
	rm -rf $(VENV) .venv-latest demo-out
