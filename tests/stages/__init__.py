"""Unit tests of the stage helpers, one file per stage (shared tables in stage_tables.py)."""
