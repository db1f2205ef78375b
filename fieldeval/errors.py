"""One exception type for every error a user can cause; the CLI prints it as one line."""


class FieldevalError(Exception):
    """Bad input or an unmet precondition. The message says which file, topic, time or key,
    and what was expected; the CLI prints it without a traceback and exits non-zero."""
