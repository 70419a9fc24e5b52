"""User errors: an input that cannot work, named by its field, what was expected and what came.

``pact_rl.cli.main`` prints one of these as one line, ``pact-rl <cmd>: error: <field>: expected …,
got …``, and exits with status 2 (argparse's own status for a bad command line); ``--debug`` (or
``PACT_RL_DEBUG=1``) shows the traceback instead. Library code raises them at the door, before it
writes anything, so a refused call leaves nothing behind. Every other exception is a bug and keeps
its traceback.

A field is the library's name (``episodes``, ``image_size``, ``root``); the command line shows the
flag that sets it (``--episodes``) where the command has one.
"""

from __future__ import annotations

__all__ = ["UsageError", "OutputExistsError", "UsageExit"]


class UsageError(ValueError):
    """A value the user gave that cannot work. ``str(e)`` is ``"<field>: expected <expected>, got <got>"``.

    Args:
        field: the argument, config key or flag (``"episodes"``, ``"--set optim.lrr"``).
        expected: what would have worked, in words (``"an integer >= 1"``).
        got: what came: text as written, any other object as its ``repr``.

    Examples:
        >>> str(UsageError("episodes", "an integer >= 1", -1))
        'episodes: expected an integer >= 1, got -1'
    """

    def __init__(self, field: str, expected: str, got):
        self.field, self.expected = str(field), str(expected)
        self.got = got if isinstance(got, str) else repr(got)
        super().__init__(f"{self.field}: expected {self.expected}, got {self.got}")

    def __reduce__(self):  # picklable across worker processes despite the 3-argument constructor
        return type(self), (self.field, self.expected, self.got)


class OutputExistsError(UsageError, FileExistsError):
    """An output path that holds something already: nothing there is overwritten. Also a
    ``FileExistsError``, what the writers raised before."""


class UsageExit(SystemExit):
    """``SystemExit`` with status 2 whose text is the error line ``main`` already printed to
    stderr (so ``pytest.raises(SystemExit, match=...)`` sees the message; the interpreter, given
    an integer status, prints nothing more)."""

    def __init__(self, message: str):
        super().__init__(message)
        self.code = 2
