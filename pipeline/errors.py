"""The one exception type a user sees as a single line (the CLI turns it into exit code 2)."""


class CapsprepError(Exception):
    """A user-facing problem: bad input, missing upstream stage, wrong version. Never a bug."""
