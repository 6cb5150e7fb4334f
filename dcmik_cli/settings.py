"""Settings as config fields that carry everything said about them once: the default, the bound, the
help, the flag and the methods that read them (docs/design.md §9.3).

A config (``SolveConfig``, ``EvalConfig``, ``TrainConfig``) declares each setting with :func:`setting`::

    eta: float = setting(0.2, "step size η", check=positive, methods=("gradient",))

and validates itself with :func:`validate` (every field's ``check``, in field order, raising
:class:`~dcmik_cli.errors.FieldError`). The command line makes its options from the same fields
(:func:`dcmik_cli.cli.common.setting_options`): the flag (``--eta``, or ``flag``), the help (prefixed by
the methods, ``gradient: step size η``) and the default, so a new setting is one field in one file. A
field declared with ``flag=None`` is set by its front door in some other way (a file, a parsed list).
A help that lists a registry's names (``--cell dcm | lstm | ...``) is a function, called when the help
is shown, so that it lists what is registered then.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import MISSING, Field, field, fields
from numbers import Integral, Real
from typing import Any

from dcmik_cli.errors import FieldError

Check = Callable[[str, Any], None]
AUTO = "auto"  # the flag is the field's name with dashes: step_cap -> --step-cap


def setting(
    default: Any,
    help: str | Callable[[], str],
    *,
    check: Check | None = None,
    flag: str | None = AUTO,
    methods: tuple[str, ...] = (),
    negatable: bool | str = False,
    user_default: Any = MISSING,
    option_type: Any = None,
) -> Any:
    """A config field: ``default``, its ``help`` (a field reference via ``errors.ref`` reads as a flag on
    the command line; a function where it lists a registry), its ``check`` (a bound, see below), its
    ``flag`` (``None``: no generated option), the ``methods`` that read it, for a boolean whether its
    flag has an off form (``True``: ``--no-...``, or the name whose flag it is: ``"eager_restarts"``),
    ``user_default``: what the front doors (command line, API) give a user who does not ask, where it
    differs from ``default``, and ``option_type``: what the option parses where the field's type is not
    one a command line reads (``width: int | str | None`` is read as text, ``12`` or ``auto``)."""
    metadata = {"help": help, "check": check, "flag": flag, "methods": methods, "negatable": negatable}
    metadata["user_default"] = default if user_default is MISSING else user_default
    metadata["option_type"] = option_type
    return field(default=default, metadata=metadata)


def validate(config: Any) -> None:
    """Run every field's check on ``config`` (in field order); the first failure raises its FieldError."""
    for f in fields(config):
        check = f.metadata.get("check")
        if check is not None:
            check(f.name, getattr(config, f.name))


def described(config_type: type) -> list[Field[Any]]:
    """The fields of ``config_type`` declared with :func:`setting` and a flag, in order."""
    return [f for f in fields(config_type) if "help" in f.metadata and f.metadata["flag"] is not None]


def flag_name(f: Field[Any]) -> str:
    """The flag of field ``f``: ``step_cap`` → ``--step-cap`` unless the field says otherwise."""
    flag = f.metadata.get("flag", AUTO)
    return "--" + f.name.replace("_", "-") if flag in (AUTO, None) else str(flag)


def help_text(f: Field[Any]) -> str:
    """The help of field ``f``, prefixed by the methods that read it (``gradient: step size η``)."""
    methods = f.metadata.get("methods") or ()
    text = f.metadata["help"]
    return (" / ".join(methods) + ": " if methods else "") + (text() if callable(text) else text)


def live(f: Field[Any]) -> bool:
    """Whether the help of field ``f`` is written when shown (it lists a registry)."""
    return callable(f.metadata.get("help"))


def default_of(config_type: type, name: str) -> Any:
    """The default of field ``name`` of ``config_type``."""
    f = next(f for f in fields(config_type) if f.name == name)
    return f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]


# --- checks: one bound per field, written here once -----------------------------------------------
def _integer(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, Integral)


def _real(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, Real) and math.isfinite(value)


def integer_in(low: int, high: int) -> Check:
    """An integer from ``low`` to ``high``, both included."""

    def check(name: str, value: Any) -> None:
        if not _integer(value) or not low <= value <= high:
            raise FieldError(name, f"must lie in {low}..{high}, got {value}")

    return check


# the largest integer setting: the compiled kernels hold counts, seeds and iterations (+ 1) in int64
MAX_INTEGER = 10**18


def at_least(least: int, optional: bool = False) -> Check:
    """An integer of at least ``least`` and at most :data:`MAX_INTEGER` (``optional``: or ``None``)."""

    def check(name: str, value: Any) -> None:
        if optional and value is None:
            return
        if not _integer(value) or value < least:
            what = "a non-negative integer" if least == 0 else f"at least {least}" if _integer(value) else None
            raise FieldError(name, f"must be {what or f'an integer of at least {least}'}, got {value!r}")
        if value > MAX_INTEGER:  # an OverflowError's traceback where the kernels take it, else
            raise FieldError(name, f"must be at most {MAX_INTEGER:,}, got {value}")

    return check


def positive(name: str, value: Any) -> None:
    """A finite number above 0."""
    if not (_real(value) and value > 0):
        raise FieldError(name, f"must be positive, got {value}")


def optional_positive(name: str, value: Any) -> None:
    """``None`` or a finite number above 0."""
    if value is not None:
        positive(name, value)


def non_negative(name: str, value: Any) -> None:
    """A finite number of at least 0."""
    if not (_real(value) and value >= 0):
        raise FieldError(name, f"must be non-negative, got {value}")


def within(low: float, high: float, *, low_open: bool, high_open: bool) -> Check:
    """A finite number in the interval from ``low`` to ``high`` (open or closed at each end)."""
    text = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"

    def check(name: str, value: Any) -> None:
        inside = _real(value) and (value > low if low_open else value >= low)
        inside = inside and (value < high if high_open else value <= high)
        if not inside:
            raise FieldError(name, f"must lie in {text}, got {value}")

    return check


share = within(0, 1, low_open=True, high_open=True)  # a share of a whole, strictly between 0 and 1


def one_of(choices: Callable[[], Any], optional: bool = False) -> Check:
    """A name among ``choices()`` (a registry, read when checked; ``optional``: or ``None``)."""

    def check(name: str, value: Any) -> None:
        if optional and value is None:
            return
        known = list(choices())
        if value not in known:
            raise FieldError(name, f"{value!r} is unknown; use one of {', '.join(known)}")

    return check
