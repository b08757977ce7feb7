"""The toolkit's exceptions: one base class, one subclass per kind of failure.

Library code raises these; only the ``dsd`` command line turns them into one line
``dsd: error: ...`` and exit code ``code`` (2).  Each message names what to fix (the file,
row, key or value).

>>> issubclass(ParamError, DsdError) and issubclass(BuildError, DsdError)
True
"""

from __future__ import annotations

__all__ = ["DsdError", "UserError", "ParamError", "BuildError"]


class DsdError(Exception):
    """Base class of every error of the toolkit; ``code`` is the command line's exit code."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


class UserError(DsdError):
    """An error in the user's input (a file, an option, a value)."""


class ParamError(DsdError, ValueError):
    """A parameter file or value is invalid; the message names the file and the key."""


class BuildError(DsdError):
    """An FMU could not be built (no compiler, a failed compilation, a bad output path)."""
