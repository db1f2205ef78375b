# fieldeval: set up, run the main job on the sample logs, run the tests.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test tables bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

# torch first, pinned, so pip takes the local CPU build instead of a multi-GB CUDA one.
setup: $(BIN)/python
	$(BIN)/pip install -q --disable-pip-version-check torch==2.13.0
	$(BIN)/pip install -q --disable-pip-version-check -c constraints.txt -e ".[test]"

# The main job: replay and evaluate every committed sample log into out/<log name>/, then
# make the paper tables and figures into out/reports/ from those runs (--runs out: every
# stage comes from the runs' caches, no log is replayed twice).
demo: setup
	$(BIN)/fieldeval run sample_logs/*.mcap --out out --quiet
	$(BIN)/fieldeval tables --runs out --out out/reports --quiet

test:
	$(BIN)/python -m pytest -q

tables:
	$(BIN)/fieldeval tables

bench:
	$(BIN)/python benchmarks/bench_replay.py

clean:
	rm -rf out .pytest_cache
