"""What every command shares: the consoles, the bad-input exit, device and table helpers."""

from __future__ import annotations

import functools
import inspect
import sys
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Annotated, Any, NoReturn, TypeVar

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from dcmik_cli.errors import DcmikError, render

# Piped output (make, CI logs) gets a fixed width so tables are not cut to rich's 80-column default.
console = Console(width=None if sys.stdout.isatty() else 130)
err_console = Console(stderr=True, soft_wrap=True, highlight=False)


def fail(message: str) -> NoReturn:
    """Bad input: one line on stderr, exit status 2."""
    raise DcmikError(message)


def flag_of(field: str) -> str:
    """The command-line flag of a library field: ``pos_tol`` → ``--pos-tol``; a boolean field with its
    value, ``feedback=False`` → ``--no-feedback`` (``feedback=True`` → ``--feedback``)."""
    name, _, value = field.partition("=")
    flag = FLAGS.get(name, "--" + name.replace("_", "-"))
    return "--no-" + flag[2:] if value == "False" else flag


# library fields whose flag is not their name with dashes
FLAGS: dict[str, str] = {}


def report_error(exc: object) -> NoReturn:
    """One line on stderr (the fields a library error refers to named by their flags), exit status 2."""
    message = exc.render(flag_of) if isinstance(exc, DcmikError) else str(exc)
    err_console.print(f"error: {message}", markup=False)
    raise SystemExit(2)


def parse_device(name: str) -> Any:
    """``cpu`` or ``cuda[:N]`` as a ``torch.device``, refused when CUDA is absent; ``cpu`` itself stays the
    name ``"cpu"`` (every consumer takes a name too), so that a solve without a model imports no torch."""
    if name == "cpu":
        return name
    import torch

    try:
        device = torch.device(name)
    except RuntimeError:
        fail(f"unknown --device {name!r}; use cpu or cuda")
    if device.type == "cuda" and not torch.cuda.is_available():
        fail("--device cuda asked for, but no CUDA device is available")
    if device.type not in ("cpu", "cuda"):
        fail(f"unsupported --device {name!r}; use cpu or cuda")
    return device


def set_threads(threads: int, lazy: bool = False) -> None:
    """torch's CPU threads. The networks' matrices are small: one thread is usually fastest, and on a
    shared two-core machine two threads were measured 6-9x slower than one. ``lazy`` (``dcmik solve``):
    set when torch is first used through :mod:`dcmik_cli.lazytorch`, and the plain library's exact
    solve runs on as many (:func:`dcmik_cli.lazytorch.num_threads`), so that it need not import torch."""
    if threads < 1:
        fail(f"--threads must be at least 1, got {threads}")
    if threads > MAX_THREADS:  # torch's OpenMP pool crashed (SIGSEGV) at --threads 100000
        fail(f"--threads must be at most {MAX_THREADS}, got {threads}")
    if lazy:
        from dcmik_cli.lazytorch import set_num_threads

        set_num_threads(threads)
        return
    import torch

    torch.set_num_threads(threads)


def progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[status]}"),
        console=console,
        transient=False,
    )


def summary_table(title: str, rows: Sequence[tuple[str, Any]]) -> Table:
    table = Table(title=title, show_header=False, title_justify="left", min_width=len(title))
    table.add_column("what", style="bold")
    table.add_column("value", justify="right")
    for key, value in rows:  # a library's row may name a setting (errors.ref): shown as its flag
        text = value if isinstance(value, str) else f"{value:,}" if isinstance(value, int) else f"{value:.4g}"
        table.add_row(render(key, flag_of), render(text, flag_of))
    return table


DeviceOption = typer.Option("cpu", "--device", help="cpu or cuda")
MAX_THREADS = 1024  # far above any CPU count dcmik is run on: a larger one is a typo
ThreadsOption = typer.Option(1, "--threads", help="CPU threads (small matrices: 1 is usually fastest)")
SeedOption = typer.Option(0, "--seed", help="random seed")


def validation_rows(arm: Any, record: Mapping[str, Any], what: str = "val") -> list[tuple[str, str]]:
    """Summary rows of a model's validation pose error (a history record with the keys of
    :func:`dcmik_cli.learning.training.error_summary`): position median / p95 in mm (arm lengths for chains),
    orientation in degrees. None for a checkpoint trained before they were recorded."""
    import math

    from dcmik_cli.geometry.units import length_text

    keys = ("val_pos_median", "val_pos_p95", "val_rot_median", "val_rot_p95")
    if not all(isinstance(record.get(k), (int, float)) for k in keys):
        return []
    unit = "mm" if getattr(arm, "unit", "m") == "m" else "arm lengths"
    return [
        (f"{what} pos err median / p95 ({unit})", " / ".join(length_text(arm, record[k]).split()[0] for k in keys[:2])),
        (
            f"{what} rot err median / p95 (deg)",
            " / ".join(f"{math.degrees(record[k]):.3g}" for k in keys[2:]),
        ),
    ]


F = TypeVar("F", bound=Callable[..., Any])
_LIVE_HELP: dict[str, Callable[[], str]] = {}  # placeholder -> the function that writes the help when shown


def live_help(text: Callable[[], str]) -> str:
    """An option's help that lists a registry (``--cell``, ``--method``, ``--plant``...): a placeholder
    that :func:`fill_help` replaces by ``text()`` when the help is shown, so that it lists what is
    registered then (a kind a plug-in or a test registers too) and costs nothing otherwise."""
    key = f"(help {len(_LIVE_HELP)} from the registry)"
    _LIVE_HELP[key] = text
    return key


def plant_help(what: str) -> str:
    """``--plant``'s help: ``what`` and the plant kinds' forms, from their registry when shown."""

    def text() -> str:
        from dcmik_cli.solving.plants import plant_forms  # imported only when the help is shown

        return f"{what} {plant_forms()}"

    return live_help(text)


def fill_help(command: Any) -> Any:
    """Every :func:`live_help` of ``command`` and its subcommands written now (field references as flags)."""
    for param in getattr(command, "params", ()):
        if param.help in _LIVE_HELP:
            param.help = render(_LIVE_HELP[param.help](), flag_of)
    commands = getattr(command, "commands", {})
    for sub in getattr(commands, "loaded", commands).values():  # a lazy group: the commands loaded so far
        fill_help(sub)
    return command


def setting_options(config_type: type, *, skip: Sequence[str] = (), into: str = "settings") -> Callable[[F], F]:
    """Decorator: a command's options made from the fields of ``config_type`` (docs/design.md §9.3).

    Every field declared with :func:`dcmik_cli.settings.setting` and a flag (but those in ``skip``)
    becomes one option: its flag, its help (prefixed by the methods that read it; field references
    rendered as flags; a registry's names filled in when shown, :func:`live_help`), its type (the
    field's, or its ``option_type``) and its default (the field's ``user_default``), from the field. They take the
    place of the command's ``settings`` parameter, which receives them as a dict ``{field: value}``: a
    new setting is one field in one file, and its flag appears on every command made from its config.
    A command made from a second config names the parameter that receives it with ``into``
    (``@setting_options(PlantConfig, into="plant_settings")``).
    """
    from dcmik_cli.settings import described, flag_name, help_text, live

    hints = typing.get_type_hints(config_type)
    chosen = [f for f in described(config_type) if f.name not in skip]

    def decorate(command: F) -> F:
        signature = inspect.signature(command, eval_str=True)  # the wrapper carries evaluated annotations
        own = list(signature.parameters.values())
        at = [p.name for p in own].index(into)
        extra = []
        for f in chosen:
            flag = flag_name(f)
            off = f.metadata.get("negatable")  # True: --no-FLAG; a name: that name's flag
            decls = [f"{flag}/{flag_of(off) if isinstance(off, str) else '--no-' + flag[2:]}"] if off else [flag]
            text = live_help(functools.partial(help_text, f)) if live(f) else render(help_text(f), flag_of)
            option = typer.Option(*decls, help=text)
            annotation = Annotated[f.metadata.get("option_type") or hints[f.name], option]
            keyword, default = inspect.Parameter.KEYWORD_ONLY, f.metadata.get("user_default", f.default)
            extra.append(inspect.Parameter(f.name, keyword, default=default, annotation=annotation))
        names = [f.name for f in chosen]
        clash = sorted(set(names) & {p.name for p in own})
        if clash:
            raise TypeError(
                f"{command.__name__} has its own parameter {clash[0]}, also a field of {config_type.__name__}"
            )

        @functools.wraps(command)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            settings = {name: kwargs.pop(name) for name in names if name in kwargs}
            return command(*args, **{into: settings}, **kwargs)

        keyword = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own]
        wrapper.__signature__ = signature.replace(parameters=[*keyword[:at], *extra, *keyword[at + 1 :]])  # type: ignore[attr-defined]
        annotations = {p.name: p.annotation for p in (*own, *extra) if p.name != into}
        if signature.return_annotation is not inspect.Signature.empty:
            annotations["return"] = signature.return_annotation
        wrapper.__annotations__ = annotations
        return wrapper  # type: ignore[return-value]

    return decorate


def repeated_option(command: Any, args: Sequence[str]) -> str | None:
    """Why ``args`` of the (Typer) group ``command`` give one of its single-valued options twice
    (``--tool A --tool B``: the parser would keep B and drop A without a word), or ``None``. Options that
    repeat (``--pose``, ``--model``) and flags are not counted; ``--`` ends the options."""
    sub = getattr(command, "commands", {}).get(args[0]) if args else None
    if sub is None:
        return None
    valued: dict[str, str] = {}  # every spelling of a valued option -> its first spelling
    takes_value: set[str] = set()
    for param in getattr(sub, "params", ()):
        if getattr(param, "param_type_name", "") != "option" or getattr(param, "is_flag", False):
            continue
        names = [*param.opts, *getattr(param, "secondary_opts", ())]
        takes_value.update(names)
        if not getattr(param, "multiple", False):
            valued.update({n: param.opts[0] for n in names})
    seen: set[str] = set()
    i = 1
    while i < len(args):
        token = args[i]
        if token == "--":
            break
        name = token.split("=", 1)[0] if token.startswith("--") else token
        if name in valued:
            if valued[name] in seen:
                return f"{valued[name]} is given twice; give it once (a second one would replace the first)"
            seen.add(valued[name])
        i += 2 if name in takes_value and "=" not in token else 1
    return None
