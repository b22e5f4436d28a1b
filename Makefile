# tessera: two commands on a fresh machine with python3 and make.
#   make demo   set up .venv, simulate a free-hand ceiling campaign, process it end to end, then
#               serve its IIIF export + viewer at http://127.0.0.1:8137/ (the export's ids expect it
#               there; Ctrl-C stops; NOSERVE=1 skips serving)
#   make test   set up .venv (and the browser, database and SLURM daemons the tests use), run the
#               whole suite
#   make test PYTEST_ARGS="-k viewer"   pytest arguments added to the suite's (a selection, -n 2 for pytest-xdist)
#   make demo SERVE=1   instead start the REST service, put a small campaign through it, print its viewer URL
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
DEMO_OUT ?= demo-output

.PHONY: demo test install bytecode services clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

install: $(STAMP) bytecode

# tessera's own modules byte-compiled, as pip does for a regular install (an editable install does
# not, and with PYTHONDONTWRITEBYTECODE every process compiles them again: ~0.2 s for each `tessera`
# command and for the server its local workers fork from). Quick when nothing changed.
bytecode: $(STAMP)
	$(PY) -m compileall -q pipeline storage workers api stitching >/dev/null

demo: $(STAMP) bytecode
	$(VENV)/bin/tessera demo --out $(DEMO_OUT)
ifdef SERVE
	$(VENV)/bin/tessera serve --demo --data-dir $(DEMO_OUT)/service
else ifndef NOSERVE
	$(VENV)/bin/tessera view $(DEMO_OUT)/iiif
endif

services:
	bash deploy/setup-browser.sh
	bash deploy/setup-postgres.sh
	bash deploy/setup-slurm.sh

test: $(STAMP) bytecode services
	TESSERA_TEST_ARTIFACTS=$(CURDIR)/test-artifacts $(PY) -m pytest -q -p no:cacheprovider --durations=25 $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) $(DEMO_OUT) test-artifacts
