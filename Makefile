# fieldeval: set up, run the main job on the sample logs, run the tests.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test check-portable tables bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

# torch first, pinned, so pip takes the local CPU build instead of a multi-GB CUDA one. Then the
# package's bytecode, as pip writes it for a regular install: an editable one gets none, and
# where PYTHONDONTWRITEBYTECODE is set Python never writes it, so every run would compile the
# package's modules again (0.15-0.25 s of each `fieldeval run`).
setup: $(BIN)/python
	$(BIN)/pip install -q --disable-pip-version-check torch==2.13.0
	$(BIN)/pip install -q --disable-pip-version-check -c constraints.txt -e ".[test]"
	$(BIN)/python -m compileall -q fieldeval

# The main job: replay and evaluate every committed sample log into out/<log name>/, then
# make the paper tables and figures into out/reports/ from those runs (--runs out: every
# stage comes from the runs' caches, no log is replayed twice).
demo: setup
	$(BIN)/fieldeval run sample_logs/*.mcap --out out --quiet
	$(BIN)/fieldeval tables --runs out --out out/reports --quiet

# The suite on two worker processes (pytest-xdist; a test file stays on one worker, so its
# module fixtures are made once), then the checks against committed files once more as
# another CPU would compute them (check-portable). tests/test_reports.py runs there only:
# on this CPU the README tour makes reports/ anew and compares it with the committed files.
test:
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --ignore=tests/test_reports.py
	$(MAKE) --no-print-directory check-portable

# What compares results with committed files (reports/, sample_logs/), run as on an older CPU:
# oneDNN's convolutions limited to SSE4.1, numpy's dispatched SIMD loops off (its x86-64-v2
# baseline stays), numba's compiled loops off (the plain-Python step loops run instead).
PORTABLE_ENV := ONEDNN_MAX_CPU_ISA=SSE41 NPY_DISABLE_CPU_FEATURES="X86_V3 X86_V4 AVX512_ICL AVX512_SPR" NUMBA_DISABLE_JIT=1
check-portable:
	$(PORTABLE_ENV) $(BIN)/python -m pytest -q tests/test_reports.py \
		"tests/test_sim.py::test_committed_sample_log_regenerates"

tables:
	$(BIN)/fieldeval tables

bench:
	$(BIN)/python benchmarks/bench_replay.py

clean:
	rm -rf out .pytest_cache
