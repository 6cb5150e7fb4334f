"""What the sections of reports/paper/README.md that pipelines/cells.mk writes share: the cells' order,
models and their training facts, number formats, the machine's name, a section replaced between its
markers, one arm's rows by cell, and a claim's verdict."""

from __future__ import annotations

import json
import os
import platform
import re
from pathlib import Path
from typing import Any

import torch

from dcmik_cli.io import atomic_path
from dcmik_cli.learning.checkpoint import load_checkpoint
from pipelines.paper_report import cpu_model

CELL_ORDER = ("dcm", "lstm", "rnn")
# what each pair experiment covers with pipelines/cells.mk's defaults (a run without one of them says so)
# a final training loss above this on targets normalised to variance 1 (the mean's loss is 1): did not learn
NOT_LEARNED_LOSS = 0.5
FULL = {"curriculum": ("chain20", "chain40"), "schedule": ("chain5", "chain10", "crustcrawler4")}


def load_models(path: Path) -> list[dict[str, Any]]:
    return json.loads(path.read_text())["models"] if path.is_file() else []


def training_facts(model_path: str) -> dict[str, Any]:
    """Validation MSE and training time of a checkpoint; the curriculum's parents' time added."""
    ckpt = load_checkpoint(model_path)
    hist = ckpt.history
    seconds = sum(h.get("seconds", 0.0) for h in hist)
    parent = ckpt.train_config.get("init_from")
    total, epochs = seconds, len(hist)
    while parent and Path(parent).is_file():
        up = load_checkpoint(parent)
        total += sum(h.get("seconds", 0.0) for h in up.history)
        epochs += len(up.history)
        parent = up.train_config.get("init_from")
    return {
        "epochs": len(hist),
        "val_mse": float(hist[-1]["val_mse"]),
        "train_loss": float(hist[-1].get("train_loss", float("nan"))),
        "lr": ckpt.train_config.get("lr"),
        "seconds": seconds,
        "seconds_with_parents": total,
        "epochs_with_parents": epochs,
        "parameters": int(sum(p.numel() for p in ckpt.model.parameters())),
        "init_from": ckpt.train_config.get("init_from"),
        "last": dict(hist[-1]),
        "train_config": dict(ckpt.train_config),
    }


def pct(summary: dict[str, Any] | None) -> str:
    return "-" if summary is None else f"{100 * summary['success']:.0f} %"


def iters(summary: dict[str, Any] | None) -> str:
    return "-" if summary is None else f"{summary['iterations_median']:.0f}"


def machine() -> str:
    return (
        f"{cpu_model()}, {os.cpu_count()} cores (shared), torch {torch.__version__}, Python {platform.python_version()}"
    )


def replace_section(readme: Path, kind: str, text: str, after: str | None = None) -> None:
    """Put ``text`` between this kind's markers in ``readme``; when it has none, after the section
    ``after`` (where there is one), else appended."""
    begin, end = f"<!-- {kind}:begin -->", f"<!-- {kind}:end -->"
    block = f"{begin}\n{text.rstrip()}\n{end}\n"
    old = readme.read_text() if readme.is_file() else ""
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end) + r"\n?", re.S)
    anchor = f"<!-- {after}:end -->\n" if after else None
    if pattern.search(old):
        new = pattern.sub(lambda _: block, old)
    elif anchor and anchor in old:
        new = old.replace(anchor, anchor + "\n" + block, 1)
    else:
        new = (old.rstrip() + "\n\n" if old.strip() else "") + block
    with atomic_path(readme) as tmp:
        tmp.write_text(new)


def rows_by_cell(root: Path, arm: str) -> dict[str, dict[str, Any]]:
    """Per cell of ``arm``: its one-start and restarts summaries and its training facts."""
    one = load_models(root / "eval" / arm / "metrics.json")
    restarted = {m["cell"]: m for m in load_models(root / "eval-restarts" / arm / "metrics.json")}
    out = {}
    for m in one:
        r = restarted.get(m["cell"])
        out[m["cell"]] = {
            "label": m["label"],
            "forward_mse": m["forward_mse"],
            "one": m["methods"],
            "restarts": None if r is None else r["methods"],
            "restart_count": None if r is None else r["restarts"],
            "targets": m["targets"],
            "eval": m,
            "eval_restarts": r,
            **training_facts(m["model"]),
        }
    return out


def claim(confirmed: bool | None, text: str) -> str:
    word = {True: "**Confirmed**", False: "**Not confirmed**", None: "**Not tested here**"}[confirmed]
    return f"- {word}: {text}"
