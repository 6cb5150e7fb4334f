"""The exception types that the command line turns into a single stderr line and exit status 2.

Library code speaks of its own fields (``iterations must be ...``); only the command line knows flags.
A :class:`FieldError` names the field it refuses, and the CLI maps that field to its flag
(``--iterations``) when it prints the line; the library's own message stays flag-free.
"""

from __future__ import annotations


class DcmikError(Exception):
    """Bad input from the user: a missing or corrupt file, an invalid option, a mismatched checkpoint."""


class FieldError(DcmikError):
    """A configuration field with a bad value: ``field`` (a Python name) and what is wrong with it."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field} {problem}")
        self.field = field
        self.problem = problem

    def with_name(self, name: str) -> str:
        """The message with the field called ``name`` (a flag, on the command line)."""
        return f"{name} {self.problem}"
