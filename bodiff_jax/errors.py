"""The project's exception for mistakes a user can fix (bad input, a wrong path, a refused
overwrite): `bodiff` prints its message on one line and exits with status 2; any other
exception is an internal failure (status 1, traceback only with `--debug`).

Library code raises `UserError` (or one of its subclasses) where the cause is the caller's
input; it subclasses ValueError so existing `except ValueError` callers keep working.
"""

from __future__ import annotations

__all__ = ["EXIT_INTERNAL", "EXIT_USER", "UserError"]

EXIT_USER = 2
EXIT_INTERNAL = 1


class UserError(ValueError):
    """A problem with the user's input or environment, stated in one line."""
