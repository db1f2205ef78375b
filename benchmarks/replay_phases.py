"""Where the wall time of one ``fieldeval run`` goes, phase by phase, from its progress lines
(issue 22): the start (to the first stage), detect, the stages after detect, the outputs and
the registry. Several source trees are timed in alternation, round by round, so that a VM
whose speed drifts slows them alike (docs/performance.md).

Each line: seconds from the process start to the first stage (``start``); from there to the
end of read, control and detect; from detect's end to evaluate's (``tail``); from there to
the registry line (``out``); and in all.

Usage: python benchmarks/replay_phases.py LOG [--jobs 2] [--rounds 4] TREE [TREE ...]
  e.g. git worktree add /tmp/old <commit>; python benchmarks/replay_phases.py
       /tmp/fieldeval-bench/zhou2021_E2_16x_640x480_30fps.mcap /tmp/old .
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: (phase, progress text that ends it); the start ends when the camera stage starts.
MARKS = {"first stage": "camera: running", "read": "read: done", "control": "control: done",
         "detect": "detect: done", "evaluate": "evaluate: done", "registry": "fieldeval run: registry"}


def timeline(tree: Path, log: Path, jobs: int, out: Path) -> dict[str, float]:
    """Seconds from the start of ``fieldeval run LOG -j jobs`` (``tree``'s fieldeval) to each
    of :data:`MARKS`, read from its progress lines as they come."""
    env = {**os.environ, "PYTHONPATH": str(tree.resolve()), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", "import sys; from fieldeval.cli import main; sys.exit(main())",
           "run", str(log), "--out", str(out), "-j", str(jobs), "--no-html"]
    seen: dict[str, float] = {}
    t0 = time.perf_counter()
    with subprocess.Popen(cmd, env=env, cwd=out.parent, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                          text=True) as p:
        for line in p.stderr:
            for name, text in MARKS.items():
                if text in line and name not in seen:
                    seen[name] = time.perf_counter() - t0
    if p.returncode != 0 or not {"first stage", "detect", "evaluate", "registry"} <= set(seen):
        raise SystemExit(f"fieldeval run {log} with {tree} failed or printed no progress (exit {p.returncode})")
    return {name: seen.get(name, float("nan")) for name in MARKS}    # read, control: nan when off or cached


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("trees", type=Path, nargs="+", help="source trees of fieldeval (a checkout, a git worktree)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args()
    for tree in args.trees:                 # their bytecode, as `make setup` writes it
        subprocess.run([sys.executable, "-m", "compileall", "-q", str(tree / "fieldeval")], check=True,
                       stdout=subprocess.DEVNULL)
    print(f"{'tree':>12} {'start':>6} {'read':>6} {'control':>7} {'detect':>6} {'tail':>6} {'out':>6} {'total':>6}")
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.rounds):
            for tree in args.trees:
                out = Path(tmp) / "run"
                shutil.rmtree(out, ignore_errors=True)                  # a cold run every time
                t = timeline(tree, args.log.resolve(), args.jobs, out)
                s = t["first stage"]
                print(f"{tree.resolve().name:>12} {s:6.2f} {t['read'] - s:6.2f} {t['control'] - s:7.2f} "
                      f"{t['detect'] - s:6.2f} {t['evaluate'] - t['detect']:6.2f} {t['registry'] - t['evaluate']:6.2f} "
                      f"{t['registry']:6.2f}", flush=True)


if __name__ == "__main__":
    main()
