# isomitsuba: every target but `clean` first runs scripts/bootstrap.sh (idempotent,
# a fraction of a second when everything is already there).
PYTHON := .venv/bin/python

.PHONY: setup demo test test-quick bench clean distclean

setup:
	@bash scripts/bootstrap.sh

demo: setup
	@mkdir -p out
	$(PYTHON) -m isomitsuba.cli render scenes/brain.xml -o out/brain.exr

# pytest exits with 5 when it collects no tests: that is a failure here, not a pass.
# ISOMITSUBA_STRICT_SKIPS: a skipped test fails the run (tests/conftest.py), since the
# setup installs everything the tests use
test: setup
	@ISOMITSUBA_STRICT_SKIPS=1 $(PYTHON) -m pytest -q $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then \
	    echo "make test: FAILED: pytest collected no tests (exit status 5); expected tests under tests/" >&2; \
	    exit 1; \
	fi; \
	exit $$rc

# The quick tier: everything but the tests marked slow (subprocesses, end to end, browser, cluster)
test-quick: setup
	@$(PYTHON) -m pytest -q -m "not slow" $(PYTEST_ARGS)

bench: setup
	$(PYTHON) scripts/bench_core.py

# Build and test leftovers; keeps .venv/ and data/ (see distclean)
clean:
	rm -rf out .pytest_cache build dist *.egg-info
	find . -path ./.venv -prune -o -type d -name __pycache__ -prune -exec rm -rf {} +

# Also the virtual environment and the downloaded data set
distclean: clean
	rm -rf .venv data
