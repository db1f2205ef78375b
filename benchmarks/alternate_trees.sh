#!/bin/bash
# Time two source trees of fieldeval on one log in alternation, round by round, so that a VM
# whose speed drifts within minutes slows both alike (docs/performance.md). Each round prints
# wall seconds: the floor loop (bench_replay.py's, one core), then OLD and NEW pinned to one
# core, OLD and NEW as one process on all cores, OLD and NEW with -j 2.
#
#   git worktree add /tmp/old <commit>
#   benchmarks/alternate_trees.sh /tmp/old . /tmp/fieldeval-bench/zhou2021_E2_16x_640x480_30fps.mcap 4
set -euo pipefail
OLD=$(realpath "$1"); NEW=$(realpath "$2"); LOG=$(realpath "$3"); ROUNDS=${4:-4}
PY=${PYTHON:-$NEW/.venv/bin/python}; PY="$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")"   # a venv's: not resolved
export OMP_NUM_THREADS=1
"$PY" -m compileall -q "$OLD/fieldeval" "$NEW/fieldeval" >/dev/null   # bytecode, as `make setup` writes it
OUT=$(mktemp -d); trap 'rm -rf "$OUT"' EXIT
run() {   # tree, jobs, pin (1: first core only) -> wall seconds
  local pin=(); [ "$3" = 1 ] && pin=(taskset -c 0)
  rm -rf "$OUT/run"; local t0; t0=$(date +%s.%N)
  (cd "$OUT" && PYTHONPATH="$1" "${pin[@]}" "$PY" -c "import sys; from fieldeval.cli import main; sys.exit(main())" \
     run "$LOG" --out "$OUT/run" --quiet -j "$2" >/dev/null 2>"$OUT/err") || { cat "$OUT/err" >&2; exit 1; }
  printf "%.2f" "$(echo "$(date +%s.%N) - $t0" | bc)"
}
floor() {
  (cd "$OUT" && PYTHONPATH="$NEW" taskset -c 0 "$PY" -c "import sys; sys.path.insert(0, '$NEW/benchmarks')
from pathlib import Path; from bench_replay import floor_loop; print(f\"{floor_loop(Path('$LOG'))['wall_s']:.2f}\")")
}
echo "floor old_1core new_1core old_j1 new_j1 old_j2 new_j2"
for _ in $(seq "$ROUNDS"); do
  echo "$(floor) $(run "$OLD" 1 1) $(run "$NEW" 1 1) $(run "$OLD" 1 0) $(run "$NEW" 1 0) $(run "$OLD" 2 0) $(run "$NEW" 2 0)"
done
