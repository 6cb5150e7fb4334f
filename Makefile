# dcmik pipelines. `make demo` and `make test` work on a fresh clone; `make paper` and `make bench`
# run the full experiments. Every target is a file, so a rerun skips what is done.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
DCMIK := $(BIN)/dcmik
STAMP := $(VENV)/.installed
# torch 2.13.0 (CPU) lies on this machine's disk; installing it first keeps pip from taking a CUDA build.
TORCH_PIN ?= torch==2.13.0

# `dcmik train` saves after every epoch: train to a scratch name and rename when it finishes, so an
# interrupted run never looks done to make. $(1): the target, the rest: train arguments.
define train_model
	rm -f $(1).partial.pt
	$(DCMIK) train --out $(1).partial.pt $(2)
	mv $(1).partial.pt $(1)
endef

.PHONY: setup test lint lock demo paper bench realarm soft clean help
help:
	@echo "make setup | test | lint | lock | demo | paper | bench | realarm | soft | clean"

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH_PIN)"
	# the lock: the versions the suite was tested with (refresh it on purpose: make lock)
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[test,bench,export]"
	# the gated cells' compiled step kernels (dcmik_cli/kernels/fastcell.py) and the compiled kinematics and exact
	# solve (dcmik_cli/kernels/fastkin.py: the torch extension and the plain C library of the torch-free exact
	# solve), built once here so that no timed run pays for it; where they cannot be built dcmik runs
	# its pure-torch steps
	$(BIN)/python -m dcmik_cli.kernels.fastcell
	$(BIN)/python -m dcmik_cli.kernels.fastkin
	touch $@

setup: $(STAMP)

# lint first: the suite is the slow part, and an unformatted tree fails CI either way
# two workers: the suite is mostly subprocesses and small trainings, so it halves on two cores
test: lint
	$(BIN)/python -m pytest -q -n 2

lint: $(STAMP)
	$(BIN)/ruff check dcmik_cli tests pipelines
	$(BIN)/ruff format --check dcmik_cli tests pipelines

# a new lock: the newest releases that pyproject.toml's ranges admit, in a scratch venv; run `make test`
# on it before committing constraints.txt
lock:
	rm -rf .lock-venv
	$(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install --quiet --upgrade pip
	.lock-venv/bin/python -m pip install --quiet "$(TORCH_PIN)"
	.lock-venv/bin/python -m pip install --quiet -e ".[test,bench,export]"
	{ sed -n '1,3p' constraints.txt; .lock-venv/bin/python -m pip freeze --exclude-editable \
	  | grep -v '^-e' | sed -E 's/^(torch==[^+]*)\+.*/\1/'; } > constraints.txt.new
	mv constraints.txt.new constraints.txt
	rm -rf .lock-venv

clean:
	rm -rf out runs reports/demo

include pipelines/demo.mk
include pipelines/paper.mk
-include pipelines/bench.mk
-include pipelines/realarm.mk
-include pipelines/cells.mk
-include pipelines/soft.mk
