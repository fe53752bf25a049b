"""The one user-error type: every command line turns it into one line and an exit code.

Library code raises a subclass naming what is wrong (a config value, a dataset, a
checkpoint); `cpjax.cli.run` prints `error: <message>` and exits EXIT_BAD_INPUT. Anything
else is a bug and keeps its traceback.
"""

EXIT_BAD_INPUT = 2  # the input is wrong: nothing was started, or nothing was lost
EXIT_DIVERGED = 3  # training stopped on a non-finite step; the last good checkpoint is kept


class BadInput(ValueError):
    """A user error, reported as one line naming the problem (exit code 2)."""
