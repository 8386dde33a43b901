# ergoplan — make install | make test | make report | make fig4
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test test-all report fig4 bench clean

# Python writes the bytecode of the modules make's processes import (the warm-up's, the suite's, a report's)
# into .venv and this repository's __pycache__/: with PYTHONDONTWRITEBYTECODE set (as on the machine this was
# measured on) every process would compile its imports again, and pip's --compile compiles every file it
# installs, serially — pymavlink's dialects alone, which the tests never import, 10 s of 20
unexport PYTHONDONTWRITEBYTECODE

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv --without-pip $(VENV)
# pip into the venv by the system's pip (ensurepip's copy, compiled then replaced, took 4 s); ensurepip where that fails
	$(PYTHON) -m pip --python $(BIN)/python install --quiet --no-compile --upgrade pip \
	  || { $(BIN)/python -m ensurepip --upgrade && $(BIN)/python -m pip install --quiet --upgrade pip; }
	$(BIN)/python -m pip install --quiet --no-compile -e '.[test]'
	$(BIN)/python -m compileall -q -j 0 ergoplan   # ergoplan's bytecode; the libraries' is written as they are imported
	$(BIN)/python -m ergoplan.warm   # numba's kernels into their cache, once (~1 min on a fresh clone)
	touch $(STAMP)

# the suite on every core (pytest-xdist; each test in one worker process, the same tests as a serial run)
test: install
	$(BIN)/python -m pytest -q -n auto

test-all: install
	$(BIN)/python -m pytest -q -n auto -m ''

# the paper's figures, planned vs greedy, and Fig. 4's split-team rows (greedy split, planned split + MPC)
report: install
	$(BIN)/ergoplan report problems/paper_4holes.toml --split on --out reports/paper_4holes.pdf

# Fig. 4's team sizes under every schedule and the SMC peer (its planned runs' look-ahead: minutes each)
fig4: install
	$(BIN)/ergoplan sweep problems/paper_fig4.sweep.toml --workers 2 --out reports/fig4

bench: install
	$(BIN)/python -m ergoplan.bench

clean:
	rm -rf $(VENV) reports/*.pdf reports/*/ .pytest_cache
