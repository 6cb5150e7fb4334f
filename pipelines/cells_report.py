"""The sections of reports/paper/README.md written by pipelines/cells.mk (issue 15): the paper's claims
about its cell, its curriculum and its schedule, each tested with the numbers of one run.

``python -m pipelines.cells_report cells|curriculum|schedule --root DIR ... --out reports/paper`` reads
the ``dcmik eval`` results under ``DIR`` (``eval/<arm>/metrics.json``, one start, and
``eval-restarts/<arm>/metrics.json``) and the checkpoints they name, copies the figures into ``--out``
and replaces its own section of ``--out/README.md`` (between ``<!-- <kind>:begin -->`` and
``<!-- <kind>:end -->``; appended when absent), so `make paper` and each experiment rerun on their own.
Every section says the command that made it, the machine and what the run left out.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import re
import shutil
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from dcmik_cli.io import atomic_path
from dcmik_cli.learning.checkpoint import load_checkpoint
from dcmik_cli.learning.schedules import DEFAULT_PEAK_LR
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


def cells_section(args: argparse.Namespace) -> str:
    root: Path = args.root
    data = {arm: rows_by_cell(root, arm) for arm in args.arms}
    out: Path = args.out
    lines = [
        "## Cells side by side: DCM, LSTM and RNN (issue 15)",
        "",
        f"Generated by `{args.command}` on {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC. Machine: {machine()}.",
        "",
    ]
    full = {"chain5", "chain10", "chain20", "chain40", "crustcrawler4"}
    left_out = sorted(full - set(args.arms))
    if left_out or args.epochs < 60:
        lines += [
            f"**Reduced run**: arms {', '.join(args.arms)} only"
            + (f" (left out: {', '.join(left_out)})" if left_out else "")
            + f", {args.epochs} epochs per cell, because the full run takes hours on this machine: two virtual "
            "cores whose host can, when both are busy, give them about one core's work between them (the share "
            "the hypervisor takes is its steal time, which `reports/bench/README.md` records per run). The full "
            "configuration is `make paper-cells` with its defaults (chains 5, 10, 20, 40 and crustcrawler4, "
            "60 epochs).",
            "",
        ]
    lines += [
        "Every cell has the paper's width (two layers of 24 blocks x 3 cells; 20 blocks on crustcrawler4), "
        f"the same schedule and {args.epochs} epochs; chains of 10 joints and more start from the same cell's "
        "model of the next smaller chain. IK: the same reachable targets and starts for every model, success = "
        "position error ≤ 1e-3 arm lengths and orientation error ≤ 0.01 rad (true kinematics).",
        "",
        "| arm | cell | parameters | val MSE | fresh-sample MSE | train minutes | gradient 1 start | iters | "
        "lm 1 start | iters | gradient + restarts | lm + restarts |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    restarts = None
    for arm, cells in data.items():
        for cell in [c for c in CELL_ORDER if c in cells] + [c for c in cells if c not in CELL_ORDER]:
            d = cells[cell]
            one, rs = d["one"], d["restarts"] or {}
            restarts = d["restart_count"] if d["restart_count"] is not None else restarts
            lines.append(
                f"| {arm} | {cell} | {d['parameters']:,} | {d['val_mse']:.2e} | {d['forward_mse']:.2e} | "
                f"{d['seconds_with_parents'] / 60:.1f} | {pct(one.get('gradient'))} | {iters(one.get('gradient'))} | "
                f"{pct(one.get('lm'))} | {iters(one.get('lm'))} | {pct(rs.get('gradient'))} | {pct(rs.get('lm'))} |"
            )
    targets = next((d["targets"] for cells in data.values() for d in cells.values()), "?")
    lines += [
        "",
        f"{targets} targets per arm; restarts: {restarts} random restarts per target. One training seed per cell. "
        "Train minutes include the curriculum's smaller chains and were measured on a shared, loaded machine "
        "(compare them only roughly). The RNN of the same width has about half the parameters (one weight set "
        "per layer instead of the gates'). Convergence of `gradient` per cell (solid: mean over targets, "
        "dashed: median):",
        "",
    ]
    for arm in args.arms:
        src = root / "eval" / arm / "convergence.png"
        if src.is_file():
            shutil.copy(src, out / f"cells-convergence-{arm}.png")
            lines += [f"![{arm}](cells-convergence-{arm}.png)", ""]
        dcm = data[arm].get("dcm")
        folder = next(
            (m["folder"] for m in load_models(root / "eval" / arm / "metrics.json") if m["cell"] == "dcm"), None
        )
        if dcm is not None and folder is not None:
            for name in ("arm", "condition-unreachable", "condition-twisted", "condition-locked"):
                png = root / "eval" / arm / folder / f"{name}.png"
                if png.is_file():
                    shutil.copy(png, out / f"cells-{arm}-dcm-{name}.png")
            lines += [f"DCM on {arm}, the paper's Fig. 4 and the difficult conditions:", ""]
            lines += [
                f"![{arm} {name}](cells-{arm}-dcm-{name}.png)"
                for name in ("arm", "condition-unreachable", "condition-twisted", "condition-locked")
                if (out / f"cells-{arm}-dcm-{name}.png").is_file()
            ]
            lines += [""]
    lines += ["### The paper's claims, with these numbers", ""]
    lines += claims(data)
    lines += learning_rate_check(data, args.rnn_lr_model)
    return "\n".join(lines) + "\n"


def learning_rate_check(data: dict[str, dict[str, dict[str, Any]]], model: Path | None) -> list[str]:
    """Whether an RNN that did not learn failed for its cell or for the schedule: every RNN whose final
    training loss (normalised targets of variance 1) stayed above 0.5 is named, and the same arm's RNN
    trained at a lower peak learning rate (``model``, when given) is set against the DCM."""
    stuck = {
        arm: cells["rnn"]["train_loss"]
        for arm, cells in data.items()
        if cells.get("rnn", {}).get("train_loss", 0) > NOT_LEARNED_LOSS
    }
    if not stuck:
        return []
    out = [
        "",
        "The RNN did not learn at all on "
        + ", ".join(f"{arm} (final training loss {loss:.2f})" for arm, loss in stuck.items())
        + ": a training loss of about 1 on targets normalised to variance 1 is the loss of predicting their "
        "mean, so with the default schedule's peak learning rate (tuned for the gated cells) these runs measure "
        "a diverged optimiser, not what the cell can learn.",
    ]
    if model is not None and model.is_file():
        f = training_facts(str(model))
        arm = next((a for a in data if Path(model).name.startswith(f"{a}-")), None)
        dcm = data.get(arm, {}).get("dcm") if arm else None
        versus = f", {f['val_mse'] / dcm['val_mse']:.0f}x the DCM's {dcm['val_mse']:.2e}" if dcm else ""
        out[-1] += (
            f" Trained at a peak learning rate of {f['lr']:g} instead (`{model}`, the same {f['epochs']} epochs), "
            f"the {arm or 'same'} RNN does learn: validation MSE {f['val_mse']:.2e} (training loss "
            f"{f['train_loss']:.3f}){versus}, so the claim that it cannot learn the forward model precisely "
            "stands with the learning rate taken out of it."
        )
    return out


def claims(data: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    complete = {arm: cells for arm, cells in data.items() if all(c in cells for c in CELL_ORDER)}
    out = []
    if not complete:
        return [claim(None, "no arm has all three cells.")]
    mse = {arm: {c: cells[c]["val_mse"] for c in CELL_ORDER} for arm, cells in complete.items()}
    best = {arm: min(m, key=m.get) for arm, m in mse.items()}
    listing = "; ".join(f"{arm}: " + ", ".join(f"{c} {v:.2e}" for c, v in m.items()) for arm, m in mse.items())
    dcm_wins = [arm for arm, b in best.items() if b == "dcm"]
    margin = {arm: min(m["lstm"], m["rnn"]) / m["dcm"] for arm, m in mse.items()}
    narrow = min(margin.values()) < 1.5
    out.append(
        claim(
            len(dcm_wins) == len(best),
            f'"the DCM was the best architecture we discovered": the DCM has the lowest validation MSE on '
            f"{len(dcm_wins)} of {len(best)} arms ({listing}); the next cell's MSE is "
            + ", ".join(f"{r:.2f}x the DCM's on {arm}" for arm, r in margin.items())
            + (
                ". The margin is narrow: one seed per cell cannot tell it from seed-to-seed noise."
                if narrow and len(dcm_wins) == len(best)
                else "."
            ),
        )
    )
    ratios = {arm: m["rnn"] / min(m["dcm"], m["lstm"]) for arm, m in mse.items()}
    imprecise = all(r >= 3.0 for r in ratios.values())

    def ik(arm: str, cell: str) -> str:
        g = complete[arm][cell]["one"].get("gradient")
        return "-" if g is None else f"{100 * g['success']:.0f} %"

    out.append(
        claim(
            imprecise,
            '"traditional RNNs were not able to learn the forward model precisely" (read here as: a validation MSE '
            "at least 3x the better gated cell's on every arm): the RNN's MSE is "
            + ", ".join(f"{r:.1f}x on {arm}" for arm, r in ratios.items())
            + " the better gated cell's. What that costs the IK (`gradient`, one start, RNN against DCM): "
            + ", ".join(f"{ik(arm, 'rnn')} against {ik(arm, 'dcm')} on {arm}" for arm in complete)
            + "; the feedback of eq. 4 makes up for a model that is merely imprecise, not for one that has not "
            "learnt the arm.",
        )
    )

    def success(arm: str, cell: str) -> float:
        g = complete[arm][cell]["one"].get("gradient")
        return float("nan") if g is None else g["success"]

    long_arms = [arm for arm in complete if arm.startswith("chain") and int(arm[5:]) >= 20]
    if long_arms:
        stable = all(min(success(a, "dcm"), success(a, "lstm")) > success(a, "rnn") for a in long_arms)
        text = "; ".join(
            f"{a}: dcm {100 * success(a, 'dcm'):.0f} %, lstm {100 * success(a, 'lstm'):.0f} %, "
            f"rnn {100 * success(a, 'rnn'):.0f} %"
            for a in long_arms
        )
        out.append(
            claim(
                stable,
                "gated (LSTM-like) cells keep BPTT through many joints usable: `gradient` "
                f"success from one start on the long chains is {text}.",
            )
        )
    else:
        shown = "; ".join(
            f"{a}: dcm {100 * success(a, 'dcm'):.0f} %, lstm {100 * success(a, 'lstm'):.0f} %, "
            f"rnn {100 * success(a, 'rnn'):.0f} %"
            for a in complete
        )
        out.append(
            claim(
                None,
                "gated cells keep BPTT through many joints usable: this run has no chain of 20 or "
                f"more joints (gradient success from one start: {shown}).",
            )
        )
    return out


# --- does recurrence pay? the DCM against a feed-forward network of its size (issue 25) -------------
# A validation-MSE ratio that counts beyond one seed per model: the cells table's DCM-LSTM margins
# (1.13-1.35x, one seed each) are of the size seed-to-seed noise can give.
MARGIN = 1.5
# IK success may trail by this much (of 100 targets: two) and still count as "no lower"
IK_SLACK = 0.02
# pipelines/cells.mk's curriculum: a DCM chain's training starts from this chain's model
CURRICULUM_PARENT = {"chain10": "chain5", "chain20": "chain10", "chain40": "chain20"}
IK_KEYS = (("gradient", "one"), ("lm", "one"), ("gradient", "restarts"), ("lm", "restarts"))


def _percent(text: str) -> float | None:
    m = re.fullmatch(r"\s*([\d.]+) %\s*", text)
    return None if m is None else float(m.group(1)) / 100


def earlier_dcm_rows(readme: Path) -> tuple[dict[str, dict[str, Any]], str | None]:
    """The DCM rows of the cells section of ``readme`` (the DCM/LSTM/RNN table of an earlier run of
    `make paper-cells`), as arm -> the columns it has, and that section's "Generated by" line."""
    text = readme.read_text() if readme.is_file() else ""
    m = re.search(r"<!-- cells:begin -->(.*?)<!-- cells:end -->", text, re.S)
    if m is None:
        return {}, None
    section = m.group(1)
    made = re.search(r"Generated by `([^`]*)` on ([\d-]+ [\d:]+ UTC)", section)
    epochs = re.search(r"CELLS_EPOCHS=(\d+)", made.group(1)) if made else None
    rows: dict[str, dict[str, Any]] = {}
    for line in section.splitlines():
        cols = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cols) != 12 or cols[1] != "dcm":
            continue
        arm = cols[0]
        rows[arm] = {
            "source": "earlier",
            "parameters": int(cols[2].replace(",", "")),
            "val_mse": float(cols[3]),
            "minutes": float(cols[5]),
            "success": dict(zip(IK_KEYS, (_percent(cols[k]) for k in (6, 8, 10, 11)), strict=True)),
            "iters": {"gradient": cols[7], "lm": cols[9]},
        }
    for arm, row in rows.items():  # a training epoch's time: the table's minutes less the parent chain's
        parent = rows.get(CURRICULUM_PARENT.get(arm, ""))
        own = row["minutes"] - (parent["minutes"] if parent else 0.0)
        if epochs and (parent or arm not in CURRICULUM_PARENT):
            row["per_epoch"] = own * 60 / int(epochs.group(1))
    return rows, None if made is None else f"`{made.group(1)}` on {made.group(2)}"


def recurrence_row(d: dict[str, Any]) -> dict[str, Any]:
    """One model of this run in the recurrence table's terms (see :func:`earlier_dcm_rows`)."""
    last, tc, m, r = d["last"], d["train_config"], d["eval"], d["eval_restarts"]
    one, rs = d["one"], d["restarts"] or {}
    return {
        "source": "this run",
        "parameters": d["parameters"],
        "width": tc.get("width"),
        "depth": tc.get("depth"),
        "val_mse": d["val_mse"],
        "val_pos_median": last.get("val_pos_median"),
        "val_pos_p95": last.get("val_pos_p95"),
        "val_rot_median": last.get("val_rot_median"),
        "arm_length_m": m.get("arm_length_m"),
        "per_epoch": d["seconds"] / max(d["epochs"], 1),
        "minutes": d["seconds_with_parents"] / 60,
        "success": {
            ("gradient", "one"): (one.get("gradient") or {}).get("success"),
            ("lm", "one"): (one.get("lm") or {}).get("success"),
            ("gradient", "restarts"): (rs.get("gradient") or {}).get("success"),
            ("lm", "restarts"): (rs.get("lm") or {}).get("success"),
        },
        "iters": {k: iters(one.get(k)) for k in ("gradient", "lm")},
        "lr": tc.get("lr"),
        "train_loss": d["train_loss"],
        "epochs": d["epochs"],
        "seconds": {
            ("gradient", "one"): (one.get("gradient") or {}).get("seconds"),
            ("lm", "one"): (one.get("lm") or {}).get("seconds"),
            ("gradient", "restarts"): (rs.get("gradient") or {}).get("seconds"),
            ("lm", "restarts"): (rs.get("lm") or {}).get("seconds"),
        },
        "restarts": None if r is None else r["restarts"],
        "targets": d["targets"],
    }


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f} %"


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def _pos(row: dict[str, Any], key: str) -> str:
    """A position error (arm lengths in the checkpoint) in millimetres for a URDF arm, arm lengths for a chain."""
    v = row.get(key)
    if v is None:
        return "-"
    return f"{v * row['arm_length_m'] * 1e3:.2f} mm" if row.get("arm_length_m") else f"{v:.2e}"


def _deg(row: dict[str, Any], key: str) -> str:
    v = row.get(key)
    return "-" if v is None else f"{v * 180 / torch.pi:.2f}°"


def recurrence_verdict(dcm: dict[str, Any], mlp: dict[str, Any]) -> tuple[bool, str]:
    """Whether recurrence pays on one arm (the DCM's validation MSE at least MARGIN times lower than the
    MLP's and none of its four IK success rates more than IK_SLACK below the MLP's), and why not."""
    ratio = mlp["val_mse"] / dcm["val_mse"]
    worse = [
        f"`{k[0]}` {'from one start' if k[1] == 'one' else 'with restarts'}"
        for k in IK_KEYS
        if dcm["success"].get(k) is not None
        and mlp["success"].get(k) is not None
        and dcm["success"][k] < mlp["success"][k] - IK_SLACK
    ]
    if ratio >= MARGIN and not worse:
        return True, f"the DCM's validation MSE is {ratio:.1f}x lower and its IK success no lower"
    if ratio < 1 / MARGIN:
        return False, f"the MLP's validation MSE is {1 / ratio:.1f}x lower than the DCM's"
    if ratio < MARGIN:
        return False, f"the two validation MSEs are within {MARGIN}x of each other (MLP/DCM {ratio:.2f}x)"
    return False, f"the DCM's validation MSE is {ratio:.1f}x lower, but its IK success is lower ({', '.join(worse)})"


def recurrence_section(args: argparse.Namespace) -> str:
    root: Path = args.root
    readme = args.out / "README.md"
    earlier, earlier_made = earlier_dcm_rows(readme)
    data: dict[str, dict[str, dict[str, Any]]] = {}
    for arm in args.arms:
        cells = {c: recurrence_row(d) for c, d in rows_by_cell(root, arm).items()}
        if cells and "dcm" not in cells and arm in earlier:
            cells["dcm"] = earlier[arm]
        if cells:
            data[arm] = {c: cells[c] for c in sorted(cells, key=lambda c: (c != "dcm", c))}
    reused = [arm for arm, cells in data.items() if cells.get("dcm", {}).get("source") == "earlier"]
    anyrow = next((r for cells in data.values() for r in cells.values() if r["source"] == "this run"), {})
    lines = [
        "## Does recurrence pay? The DCM against a feed-forward network of its size (issue 25)",
        "",
        f"Generated by `{args.command}` on {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC. Machine: {machine()}; "
        "other engineers' work (tests, training, `make bench`) shared the two cores the whole run, so times are "
        "ratios measured on a loaded machine, not absolute figures.",
        "",
        "`mlp` (`dcmik train --cell mlp`, dcmik_cli/learning/recurrent/mlp.py) reads the whole joint vector at once: "
        "(sin q, cos q) of every joint angle, `--depth` tanh layers of `--width` units and a linear layer to "
        "the pose; `--width auto` (the default) matches the parameter count of the DCM of the same `--blocks` "
        "(24 x 3, 20 x 3 on crustcrawler4), so the width differs per arm (the input layer grows with the joints). "
        "It takes no curriculum (its input has a fixed joint count): every mlp trains from scratch on its arm, "
        f"with the same data ({args.samples} samples, seed 0), schedule, {args.epochs} epochs and seed as the "
        "DCM, and is evaluated on the same targets and starts, in the same `dcmik eval` call as the DCM where "
        "both were trained here.",
        "",
    ]
    if reused:
        lines += [
            f"**DCM rows from the earlier run** on {', '.join(reused)}: the DCM was not retrained there in this run "
            "(the machine's CPU, about one shared core for this work, did not allow the curriculum chain of DCMs "
            f"next to everything else); their rows are the cells table's above ({earlier_made}): the same data "
            "files' recipe (samples, seed), epochs, schedule, seed, evaluation flags and targets' seed, but a "
            "different run, without the validation pose error and solve times (`-`). " + reproduction(data, earlier),
            "",
        ]
    unit = "mm (URDF arms) / arm lengths (chains)"
    lines += [
        "### The forward models",
        "",
        f"| arm | cell | parameters | width x depth | val MSE | val position error median, {unit} | p95 | "
        "val rotation error median | s per epoch | train minutes | from |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for arm, cells in data.items():
        for cell, r in cells.items():
            shape = f"{r['width']} x {r['depth']}" if r.get("width") else "24 x 3 blocks" if cell == "dcm" else "-"
            if arm == "crustcrawler4" and cell == "dcm":
                shape = "20 x 3 blocks"
            lines.append(
                f"| {arm} | {cell} | {r['parameters']:,} | {shape} | {r['val_mse']:.2e} | "
                f"{_pos(r, 'val_pos_median')} | {_pos(r, 'val_pos_p95')} | {_deg(r, 'val_rot_median')} | "
                f"{_num(r.get('per_epoch'), '.2f')} | {r['minutes']:.1f} | {r['source']} |"
            )
    targets = anyrow.get("targets", "?")
    restarts = anyrow.get("restarts", "?")
    lines += [
        "",
        "The validation errors are those of the checkpoint's last epoch on its 10 % validation rows (the "
        "rows it never trained on); train minutes include the curriculum's smaller chains (DCM chains of 10 "
        "joints and more).",
        "",
        "### Inverse kinematics",
        "",
        "| arm | cell | gradient 1 start | iters | lm 1 start | iters | gradient + restarts | lm + restarts | "
        "gradient s, 1 start | lm s, 1 start | gradient s, restarts | lm s, restarts |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for arm, cells in data.items():
        for cell, r in cells.items():
            s, it, sec = r["success"], r["iters"], r.get("seconds", {})
            lines.append(
                f"| {arm} | {cell} | {_pct(s[('gradient', 'one')])} | {it.get('gradient', '-')} | "
                f"{_pct(s[('lm', 'one')])} | {it.get('lm', '-')} | "
                f"{_pct(s[('gradient', 'restarts')])} | {_pct(s[('lm', 'restarts')])} | "
                + " | ".join(_num(sec.get(k), ".2f") for k in IK_KEYS)
                + " |"
            )
    lines += [
        "",
        f"{targets} targets per arm, the same for both cells; restarts: {restarts} random restarts per target; "
        "success = position error ≤ 1e-3 arm lengths and orientation error ≤ 0.01 rad (true kinematics). "
        "Solve times: seconds for the whole batch of targets (one `dcmik eval` call, both cells in turn).",
        "",
        "### Per arm: does recurrence pay over a feed-forward network?",
        "",
        f"Read here as: the DCM's validation MSE at least {MARGIN}x lower than the MLP's of the same parameter "
        f"count (one seed each: a smaller margin is within what seeds give) and none of its four IK success rates "
        f"more than {100 * IK_SLACK:.0f} points below the MLP's.",
        "",
    ]
    verdicts: dict[str, tuple[bool, str]] = {}
    for arm, cells in data.items():
        dcm, mlp = cells.get("dcm"), cells.get("mlp")
        if dcm is None or mlp is None:
            lines.append(f"- {arm}: not tested here (this run has {', '.join(cells)} only).")
            continue
        ok, why = recurrence_verdict(dcm, mlp)
        verdicts[arm] = (ok, why)
        lines.append(f"- {arm}: recurrence pays over a feed-forward network: " + per_arm_sentence(ok, why, dcm, mlp))
    stuck = {
        arm: c["mlp"]["train_loss"]
        for arm, c in data.items()
        if c.get("mlp", {}).get("train_loss", 0) > NOT_LEARNED_LOSS
    }
    if stuck:
        lines += [
            "",
            "The MLP did not learn at all on "
            + ", ".join(f"{arm} (final training loss {loss:.2f})" for arm, loss in stuck.items())
            + ": a training loss near 1 on targets normalised to variance 1 is the loss of predicting their mean. "
            "There the verdict says that a feed-forward network of the DCM's size, at the setting below, does not "
            f"learn the arm in {args.epochs} epochs, not how far any feed-forward network could get.",
        ]
    lines += mlp_learning_rate_check(data, args.mlp_lr_models)
    lines += ["", "### The paper's claims, with these numbers", ""]
    lines += recurrence_claims(data, verdicts)
    return "\n".join(lines) + "\n"


def mlp_learning_rate_check(data: dict[str, dict[str, dict[str, Any]]], models: list[Path]) -> list[str]:
    """Per arm, its MLP at other peak learning rates and depths (``models`` named ``<arm>-mlp-*.pt``,
    the same epochs, data and seed) against the rows' MLP: which setting the rows use, what the others reach."""
    out = []
    for arm, cells in data.items():
        row = cells.get("mlp")
        mine = [m for m in models if m.name.startswith(f"{arm}-mlp-") and m.is_file()]
        if row is None or not mine:
            continue
        out += ["", mlp_check_sentence(arm, row, [(training_facts(str(m)), m) for m in mine])]
    return out


def mlp_check_sentence(arm: str, row: dict[str, Any], found: list[tuple[dict[str, Any], Path]]) -> str:
    def setting(lr: float | None, depth: int | None) -> tuple[float, int]:
        return (DEFAULT_PEAK_LR if lr is None else float(lr), int(depth or 2))

    runs = [(setting(f["lr"], f["train_config"].get("depth")), f["train_config"].get("width"), f, m) for f, m in found]
    runs.sort(key=lambda r: (r[0][1], -r[0][0]))
    mine = setting(row["lr"], row["depth"])
    best = min([(row["val_mse"], mine)] + [(f["val_mse"], st) for st, _, f, _ in runs])
    rate = f"{DEFAULT_PEAK_LR:g} (the schedule's default)" if row["lr"] is None else f"{row['lr']:g}"
    text = (
        f"The MLP's learning rate and depth, on {arm} ({row['epochs']} epochs each, the same data and seed, "
        "the width matched to the DCM's parameter count at each depth): "
        + "; ".join(
            f"peak {st[0]:g}, depth {st[1]} (width {w}): validation MSE {f['val_mse']:.2e}, final training loss "
            f"{f['train_loss']:.3f} (`{m}`)"
            for st, w, f, m in runs
        )
        + f". The table's MLP rows use peak {rate}, depth {mine[1]} (validation MSE {row['val_mse']:.2e} on {arm})"
    )
    if best[1] == mine:
        return text + ": the best of these settings, the strongest feed-forward network tried."
    return text + (
        f": peak {best[1][0]:g}, depth {best[1][1]} reaches a lower one ({best[0]:.2e}), so on {arm} the rows are "
        "not the strongest feed-forward network tried."
    )


def reproduction(data: dict[str, dict[str, dict[str, Any]]], earlier: dict[str, dict[str, Any]]) -> str:
    """How close this run's retrained DCMs come to the earlier table's, where both exist."""
    both = [
        (arm, cells["dcm"]["val_mse"], earlier[arm]["val_mse"])
        for arm, cells in data.items()
        if cells.get("dcm", {}).get("source") == "this run" and arm in earlier
    ]
    if not both:
        return ""
    return (
        "Where this run retrained the DCM the earlier run's row can be checked: "
        + "; ".join(
            f"{arm}: validation MSE {now:.2e} now, {then:.2e} then ({max(now, then) / min(now, then):.2f}x apart)"
            for arm, now, then in both
        )
        + "."
    )


def per_arm_sentence(ok: bool, why: str, dcm: dict[str, Any], mlp: dict[str, Any]) -> str:
    s = "**confirmed**" if ok else "**not confirmed**"
    ik = ", ".join(
        f"`{k[0]}` {'one start' if k[1] == 'one' else 'restarts'} {_pct(dcm['success'][k])} "
        f"against {_pct(mlp['success'][k])}"
        for k in IK_KEYS
    )
    text = (
        f"{s}: {why} (validation MSE DCM {dcm['val_mse']:.2e}, MLP {mlp['val_mse']:.2e}"
        + (
            f"; median validation position error {_pos(dcm, 'val_pos_median')} against {_pos(mlp, 'val_pos_median')}, "
            f"rotation {_deg(dcm, 'val_rot_median')} against {_deg(mlp, 'val_rot_median')}"
            if dcm.get("val_pos_median") is not None
            else f"; MLP median validation position error {_pos(mlp, 'val_pos_median')}, "
            f"rotation {_deg(mlp, 'val_rot_median')}"
        )
        + f"; IK success, DCM against MLP: {ik})."
    )
    cost = []
    if dcm.get("per_epoch") and mlp.get("per_epoch"):
        cost.append(
            f"a training epoch takes the DCM {dcm['per_epoch']:.1f} s, the MLP {mlp['per_epoch']:.2f} s "
            f"({dcm['per_epoch'] / mlp['per_epoch']:.0f}x"
            + (", the DCM's in the earlier run, under another load)" if dcm["source"] == "earlier" else ")")
        )
    ds, ms = dcm.get("seconds", {}), mlp.get("seconds", {})
    if ds.get(("lm", "one")) and ms.get(("lm", "one")):
        cost.append(
            f"`lm` solves the targets from one start in {ds[('lm', 'one')]:.2f} s against {ms[('lm', 'one')]:.2f} s, "
            f"`gradient` in {ds[('gradient', 'one')]:.2f} s against {ms[('gradient', 'one')]:.2f} s"
        )
    return text + (" Cost: " + "; ".join(cost) + "." if cost else "")


def recurrence_claims(data: dict[str, dict[str, dict[str, Any]]], verdicts: dict[str, tuple[bool, str]]) -> list[str]:
    if not verdicts:
        return [claim(None, "no arm has both the DCM and the MLP.")]
    held = [arm for arm, (ok, _) in verdicts.items() if ok]
    failed = [arm for arm, (ok, _) in verdicts.items() if not ok]
    ratios = {arm: data[arm]["mlp"]["val_mse"] / data[arm]["dcm"]["val_mse"] for arm in verdicts}
    out = [
        claim(
            not failed,
            '"RNNs naturally match the repetitive character of computing kinematic forward chains", tested '
            f"against a feed-forward network of the DCM's parameter count (the per-arm reading above): it holds "
            f"on {len(held)} of {len(verdicts)} arms"
            + (f" ({', '.join(held)})" if held else "")
            + (f", not on {', '.join(failed)}" if failed else "")
            + "; the MLP's validation MSE over the DCM's: "
            + ", ".join(f"{r:.2f}x on {arm}" for arm, r in ratios.items())
            + ".",
        )
    ]
    chains = sorted((int(a[5:]), a) for a in ratios if re.fullmatch(r"chain\d+", a))
    if len(chains) >= 2:
        series = [ratios[a] for _, a in chains]
        growing = all(b > a for a, b in itertools.pairwise(series))
        out.append(
            claim(
                growing,
                "the DCM's advantage grows with the joint count (the paper's argument for recurrence on long "
                "chains; read here as: the MLP/DCM validation-MSE ratio rising from each chain to the next "
                "longer one): " + ", ".join(f"{ratios[a]:.2f}x on {a}" for _, a in chains) + ".",
            )
        )
    best = [arm for arm in ratios if ratios[arm] > 1]
    out.append(
        claim(
            len(best) == len(ratios),
            '"the DCM was the best architecture we discovered", with a feed-forward network of its size added '
            f"(the LSTM and RNN: the cells table above): the DCM's validation MSE is lower than the MLP's on "
            f"{len(best)} of {len(ratios)} arms.",
        )
    )
    return out


def pair_section(args: argparse.Namespace, kind: str) -> str:
    """The curriculum or schedule experiment: two models per arm, side by side, and which is better."""
    names = args.chains if kind == "curriculum" else args.arms
    arms = [f"chain{c}" for c in names] if kind == "curriculum" else names
    title = {
        "curriculum": "## Curriculum, measured: from scratch against initialised from the next smaller chain "
        "(itself a curriculum model)",
        "schedule": "## The paper's schedule (SGD, momentum 0.95, seven stages) against the default (Adam, cosine)",
    }[kind]
    lines = [
        title,
        "",
        f"Generated by `{args.command}` on {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC. Machine: {machine()}. "
        + (
            f"The initialised chains are the paper's curriculum at {args.epochs // 2} epochs per stage (chain10 from "
            "scratch, chain20 from it, chain40 from that chain20); each chain's scratch model trains as many "
            "epochs as its initialised model and all its ancestors together (the table's *epochs*)."
            if kind == "curriculum"
            else f"{args.epochs} epochs in total per model."
        ),
        "",
        *(
            [
                f"**Reduced run**: left out {', '.join(left_out)}; the full configuration is `make paper-{kind}` with "
                "its defaults.",
                "",
            ]
            if (left_out := [a for a in FULL[kind] if a not in arms])
            else []
        ),
        "| arm | model | epochs | val MSE | fresh-sample MSE | final training loss | train minutes | gradient success "
        "| lm success |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    verdicts = []
    gains: dict[str, float] = {}  # curriculum: scratch MSE / initialised MSE per chain
    for arm in arms:
        models = load_models(args.root / "eval" / arm / "metrics.json")
        facts = {}
        for m in models:
            f = training_facts(m["model"])
            facts[Path(m["model"]).stem] = (m, f)
            lines.append(
                f"| {arm} | {m['label']} | {f['epochs_with_parents']} | {f['val_mse']:.2e} | {m['forward_mse']:.2e} | "
                f"{f['train_loss']:.3f} | {f['seconds_with_parents'] / 60:.1f} | {pct(m['methods'].get('gradient'))} | "
                f"{pct(m['methods'].get('lm'))} |"
            )
        if len(facts) == 2:
            (a, (_, fa)), (b, (_, fb)) = facts.items()
            better, worse = (a, b) if fa["val_mse"] < fb["val_mse"] else (b, a)
            ratio = max(fa["val_mse"], fb["val_mse"]) / min(fa["val_mse"], fb["val_mse"])
            verdicts.append(f"- {arm}: `{better}` reaches a {ratio:.1f}x lower validation MSE than `{worse}`.")
            if kind == "curriculum":
                by = {name.rsplit("-", 1)[-1]: f for name, (_, f) in facts.items()}
                if {"scratch", "init"} <= set(by):
                    gains[arm] = by["scratch"]["val_mse"] / by["init"]["val_mse"]
                    if by["scratch"]["epochs_with_parents"] != by["init"]["epochs_with_parents"]:
                        verdicts.append(
                            f"  Not the same total epochs on {arm}: {by['scratch']['epochs_with_parents']} from "
                            f"scratch against {by['init']['epochs_with_parents']} with the curriculum."
                        )
        stuck = [name for name, (_, f) in facts.items() if f["train_loss"] > NOT_LEARNED_LOSS]
        if stuck:
            verdicts.append(
                f"  On {arm}, {', '.join(f'`{n}`' for n in stuck)} did not learn (final training loss above 0.5 on "
                "targets normalised to variance 1; about 1 is the loss of predicting their mean)."
            )
    if gains:
        verdicts += [
            "",
            claim(
                all(g >= 2.0 for g in gains.values()),
                '"pretraining on fewer joints significantly improves the forward model" (read here as: at least '
                "2x lower validation MSE for the same total epochs on every chain): "
                + ", ".join(f"{g:.1f}x on {arm}" for arm, g in gains.items())
                + ".",
            ),
        ]
    return "\n".join([*lines, "", *verdicts]) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("kind", choices=("cells", "curriculum", "schedule"))
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--arms", nargs="*", default=[])
    parser.add_argument("--cells", nargs="*", default=list(CELL_ORDER))
    parser.add_argument("--chains", nargs="*", default=[])
    parser.add_argument("--epochs", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--command", required=True)
    parser.add_argument("--rnn-lr-model", type=Path, default=None, help="an RNN trained at a lower learning rate")
    parser.add_argument(
        "--mlp-lr-models", type=Path, nargs="*", default=[], help="<arm>-mlp-*.pt: an MLP at other lr or depth"
    )
    parser.add_argument("--samples", type=int, default=20000, help="the data's sample count (for the text)")
    parser.add_argument(
        "--section",
        choices=("cells", "recurrence"),
        default="cells",
        help="cells: the DCM/LSTM/RNN section; recurrence: the DCM against the MLP (issue 25)",
    )
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.kind == "cells":
        section = args.section
        text = cells_section(args) if section == "cells" else recurrence_section(args)
    else:
        section, text = args.kind, pair_section(args, args.kind)
    replace_section(args.out / "README.md", section, text, after="cells" if section == "recurrence" else None)
    print(f"wrote the {section} section of {args.out / 'README.md'}")


if __name__ == "__main__":
    main()
