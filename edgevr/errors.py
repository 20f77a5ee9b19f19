"""One exception type for every user-facing failure: the CLI prints its message on one line, exit 2."""


class EdgevrError(Exception):
    """Bad input, missing files, mismatched artifacts: anything the user can fix."""
