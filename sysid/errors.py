"""The identification's error: a bad log, rig file or option, or a fit that cannot be made.

>>> from dsd_fmu.errors import DsdError
>>> issubclass(IdentificationError, DsdError)
True
"""

from __future__ import annotations

from dsd_fmu.errors import UserError

__all__ = ["IdentificationError"]


class IdentificationError(UserError):
    """Identification failed; the message names the log, row, column or key to fix."""
