# forcectl_ros: the two commands are `make demo` and `make test`; both set up .venv themselves.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench report faults venv browser clean

venv: $(STAMP)

$(STAMP): requirements.txt requirements-dev.txt setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements-dev.txt
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/forcectl demo --out build/demo

# the report's browser test needs a headless Chromium: installed here when missing
browser:
	bash scripts/install_chromium.sh

test: $(STAMP) browser
	$(VENV)/bin/ruff check forcectl_ros test scripts
	FORCECTL_REQUIRE_BROWSER=1 $(PY) -m pytest -n 2 --dist loadfile

lint: $(STAMP)
	$(VENV)/bin/ruff check forcectl_ros test scripts

report: $(STAMP)
	$(VENV)/bin/forcectl report --out build/report

bench: $(STAMP)
	$(VENV)/bin/forcectl bench

faults: $(STAMP)
	$(VENV)/bin/forcectl faults

clean:
	rm -rf build install log .pytest_cache .hypothesis
