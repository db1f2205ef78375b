"""The sub-commands of ``fieldeval``, one module per area, in the order ``fieldeval --help``
lists them: :mod:`.run` (``run``, ``tables``), :mod:`.logs` (``inspect``), :mod:`.sim`
(``simulate``), :mod:`.hydraulics` (``valve``, ``boom``), :mod:`.spray` (``spray``),
:mod:`.detection` (``detector``), :mod:`.runs` (``runs``, ``compare``, ``sweep``, ``report``).

Each defines ``add_subcommands(subparsers)``; every sub-command sets ``func(args) -> int``
and parses only: the work is a call into the library, whose heavy imports (torch,
matplotlib, dask, duckdb) happen inside the command that needs them, so ``fieldeval --help``
stays fast. Commands are the top layer (docs/architecture.md): nothing imports them but
:mod:`fieldeval.cli`.
"""
