# Set-up and entry points.  Every target creates the virtual environment first if it is missing.
VENV ?= .venv
PY := $(VENV)/bin/python
EXTRAS ?= test,faces,train,eval,sface

.PHONY: demo test bench eval-doc clean

$(VENV)/.installed: pyproject.toml setup.py
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e ".[$(EXTRAS)]"
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/occgen demo --out demo-out

test: $(VENV)/.installed
	$(PY) -m pytest -q

bench: $(VENV)/.installed
	$(PY) bench/run_all.py

# the docs' evaluation figures, from the documented commands (about 35 minutes on two cores)
eval-doc: $(VENV)/.installed
	$(PY) scripts/gen_eval_doc.py

clean:
	rm -rf $(VENV) demo-out
