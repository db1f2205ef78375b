"""Many runs: a registry of runs (DuckDB), comparisons and gates between two runs, what-if
sweeps over pipeline keys, and reports over a user's own runs.

- :mod:`fieldeval.runs.registry`: ``record_run``, ``record_runs``, the ``runs`` table.
- :mod:`fieldeval.runs.compare`: ``fieldeval compare RUN_A RUN_B --fail-if EXPR`` (docs/compare.md).
- :mod:`fieldeval.runs.sweep`: ``fieldeval sweep LOG --set SECTION.KEY=V1,V2 --out DIR``.
- :mod:`fieldeval.runs.report`: ``fieldeval report RUN... --out DIR [--group-by LABEL]``.
- :mod:`fieldeval.commands.runs`: the sub-commands ``runs``, ``compare``, ``sweep``, ``report``.
"""

#: Resamples of the bootstrap interval of ``fieldeval compare`` (here, so that building the
#: command line imports nothing heavy).
BOOTSTRAP_SAMPLES = 2000
