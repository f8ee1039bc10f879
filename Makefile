# Two entry points: `make run` (the paper scenario, distributed, with diagnosis and plots)
# and `make test` (linters, type checks, the whole test suite). Both create .venv first, with the
# extras (ros2: rclpy, rosbags, docs/ros2.md; cluster: dask.distributed, docs/cluster.md; analysis: the Fault
# Diagnosis Toolbox, fdi isolability --model) so their tests run too.
# `make test-fast` is the minute-long loop (unit and in-process tests, on two workers); `make results`
# regenerates docs/results.md from `fdi report` (about half an hour).
VENV    ?= .venv
PYTHON  ?= python3
BIN      = $(VENV)/bin
STAMP    = $(VENV)/.installed-stamp

.PHONY: run sim test test-fast lint bench soak results clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,ros2,cluster,analysis]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/fdi up scenarios/paper.toml

sim: $(STAMP)
	$(BIN)/fdi sim scenarios/paper.toml --plots runs/paper-sim

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

test: lint
	$(BIN)/pytest -q -ra --durations=15 -n 2 --dist loadgroup

test-fast: $(STAMP)
	$(BIN)/pytest -q -ra -n 2 -m 'not multiprocess and not slow and not soak'

soak: $(STAMP)
	$(BIN)/pytest -q -ra -m soak

bench: $(STAMP)
	$(BIN)/python benchmarks/false_alarms.py
	$(BIN)/fdi sweep scenarios/paper.toml --backend sim -o runs/bench-sweep --resume
	$(BIN)/python benchmarks/signatures.py
	$(BIN)/python benchmarks/fault_size.py
	$(BIN)/python -m fdi.bench.transport

results: $(STAMP)
	$(BIN)/fdi report --page docs/results.md -o docs/results

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
