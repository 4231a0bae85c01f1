# vibctl: two commands for a newcomer.
#   make demo  - create .venv, install, run the controller comparison on the default mill, write a report
#   make test  - create .venv, install, run the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench docs clean venv

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/vibctl compare --preset csp-f2-f4 --scenario tail-out --conditions field --controllers pi,lqr-drive+ekf,nmpc-drive+ekf,lqr-tension+ekf --out out/demo
	@echo "report: out/demo/report.html"

# the suite on TEST_WORKERS processes, then the tests marked serial (timing ratios, Dask clusters) alone
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) -m "not slow and not serial"
	$(BIN)/python -m pytest -q -m "serial and not slow"

bench: $(STAMP)
	$(BIN)/vibctl bench --out out/bench

docs: $(STAMP)
	$(BIN)/mkdocs build --strict

clean:
	rm -rf $(VENV) out site
