"""The exception types that the command line turns into a single stderr line and exit status 2.

Library code speaks of its own fields (``iterations must be ...``); only the command line knows flags.
A message names a field through :func:`ref` (``f"give {ref('ee_link')}"``): ``str(error)`` reads it as
the field (``give ee_link``), and the command line renders it as that field's flag (``give --ee-link``,
:meth:`DcmikError.render`). A :class:`FieldError` is a message that begins with the field it refuses.
"""

from __future__ import annotations

import re
from collections.abc import Callable

_MARK = "\x1f"  # a control character no message text contains: the brackets of a field reference
_REF = re.compile(f"{_MARK}([A-Za-z_][A-Za-z0-9_]*(?:=[A-Za-z0-9_.]+)?){_MARK}")


def ref(field: str) -> str:
    """A reference to the setting ``field`` inside a message: its own name in the library, its flag on
    the command line. ``"feedback=False"`` names a boolean field with its value (``--no-feedback``)."""
    return f"{_MARK}{field}{_MARK}"


def rename(message: str, old: str, new: str) -> str:
    """``message`` with its references to ``old`` made references to ``new`` (a plant's end-effector
    link is its ``plant_ee_link``, an arm's is ``ee_link``)."""
    return message.replace(ref(old), ref(new))


def render(text: str, name: Callable[[str], str] = str) -> str:
    """``text`` with every field reference written as ``name(field)`` (default: the field's own name)."""
    return _REF.sub(lambda m: name(m[1]), text)


def name_mismatch(wanted: list[str], given: list[str], missing: str, extra: str) -> str:
    """Why two lists of joint names differ, as one clause ("" when they hold the same names): ``missing``
    and ``extra`` are templates whose ``{}`` receives the names of ``wanted`` absent from ``given`` and of
    ``given`` absent from ``wanted``."""
    lost = [n for n in wanted if n not in given]
    more = [n for n in given if n not in wanted]
    parts = [missing.format(", ".join(lost))] if lost else []
    parts += [extra.format(", ".join(more))] if more else []
    return "; ".join(parts)


class DcmikError(Exception):
    """Bad input from the user: a missing or corrupt file, an invalid option, a mismatched checkpoint."""

    def __init__(self, message: str = "") -> None:
        self.template = str(message)  # with field references (see :func:`ref`)
        super().__init__(render(self.template))

    @property
    def fields(self) -> tuple[str, ...]:
        """The settings the message refers to, in order."""
        return tuple(_REF.findall(self.template))

    def render(self, name: Callable[[str], str]) -> str:
        """The message with every field reference written as ``name(field)`` (a flag, on the command line)."""
        return render(self.template, name)


class FieldError(DcmikError):
    """A configuration field with a bad value: ``field`` (a Python name) and what is wrong with it."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{ref(field)} {problem}")
        self.field = field
        self.problem = problem

    def with_name(self, name: str) -> str:
        """The message with the refused field called ``name`` (other references by their field names)."""
        return render(f"{name} {self.problem}")
