# ruff: noqa: E501 - the report's Markdown table rows and sentences read better unbroken
"""``reports/realarm/learning.md`` from the files of :mod:`pipelines.learning_study` (its ``report`` subcommand)."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipelines import learning_study as ls
from pipelines import realarm

MODELS = (  # (key in a row's errors, label)
    ("nominal", "nominal URDF"),
    ("geometric", "geometric (`calibrate --out geo.urdf`)"),
    ("joint terms", "+ joint terms (`calibrate --out cal.json`)"),
    ("residual", "+ residual (`train --prior cal.json`)"),
)
GOALS = {  # plant: (median mm, p95 mm, times better than geometric)
    "all": (0.25, 0.8, 4.0),
    "payload": (0.5, 1.5, 4.0),
}
MUST_ROWS = 500
COMMANDS = """Every number below comes from these commands (PLANT `all` or `payload`, DESIGN `planned` or `random`, N the poses; W = `out/learn/PLANT/DESIGN-N`):

```
dcmik plan-poses --urdf franka_panda/panda.urdf --ee-link panda_hand --count N --seed 0 --out out/learn/plans/planned-N.csv   # planned designs
# the plant's poses at those joints (random: uniform joints, seed [7, plant, N]) + tracker noise -> W/measurements.csv
dcmik calibrate --urdf franka_panda/panda.urdf --ee-link panda_hand --measurements W/measurements.csv --out W/geo.urdf --report W/geo-report.json
dcmik calibrate --urdf franka_panda/panda.urdf --ee-link panda_hand --measurements W/measurements.csv --out W/cal.json --report W/cal-report.json
dcmik gen-data --measurements W/measurements.csv --out W/residual.parquet
dcmik train --data W/residual.parquet --prior W/cal.json --out W/residual.pt
```

judged open loop by `IK.from_urdf(M, ee_link="panda_hand").fk(q)` / `IK.from_model(W/residual.pt).fk(q)` against the plant's noise-free pose at the same 200 joints `q` (uniform, seed [2000, plant]; never measured), run by `python -m pipelines.learning_study cells --plant PLANT --sizes ...` (`make realarm-learning`)."""


def _rows(folder: Path, plant: str) -> list[dict[str, Any]]:
    rows = [json.loads(p.read_text()) for p in sorted((folder / plant).glob("*-*/row.json"))]
    return sorted(rows, key=lambda r: (r["design"], r["rows"]))


def sources(folder: Path, plant: str) -> str:
    """The plant's error sources in words, from its file."""
    spec = json.loads((folder / plant / "plant.json").read_text())
    info = json.loads((folder / plant / "perturbation.json").read_text())
    parts = [
        f"geometric twin: every origin on the path moved by {info['shift_m'] * 1e3:g} mm and turned by {info['turn_deg']:g}° (seed {info['seed']})"
    ]
    t = spec.get("transmission", {})
    if t:
        own = [h for hs in t.values() for h in hs]
        orders = sorted({int(h[0]) for h in own})
        amp = [np.rad2deg(sum(abs(h[1]) for h in hs)) for hs in t.values()]
        parts.append(
            f"transmission harmonics {', '.join(map(str, orders))} of each joint's own angle ({min(amp):.3f}-{max(amp):.3f}° per joint in all)"
        )
    c = spec.get("coupled", {})
    if c:
        terms = [f"{j} ← {h[0]} n={h[1]} {np.rad2deg(h[2]):.3f}°" for j, hs in c.items() for h in hs]
        parts.append("coupled transmission (a joint's error from another joint's angle): " + "; ".join(terms))
    comp = spec.get("compliance")
    if isinstance(comp, dict):
        parts.append(
            f"compliance per joint {min(comp.values()):.2g}-{max(comp.values()):.2g} rad/N·m under gravity torque"
        )
    elif comp:
        parts.append(f"compliance {comp:g} rad/N·m (every joint) under the links' gravity torque")
    if spec.get("payload"):
        pl = spec["payload"]
        parts.append(f"tip payload {pl['mass']:g} kg at {pl['centre']} m (hand frame), through the compliance")
    if plant == "payload":
        parts.append(
            f"outside the calibration's model (harmonics 1-{3} of a joint's own angle, first harmonic of a neighbour's): the 4th harmonics of joints 2 and 4 and the 2nd harmonic of joint 2 in joint 4 ({ls.B_OUTSIDE_DEG:g}° each)"
        )
    return "; ".join(parts)


def _stat(e: dict[str, float], kind: str) -> str:
    return f"{e[f'{kind}_median']:.4f} / {e[f'{kind}_p95']:.4f} / {e[f'{kind}_max']:.4f}"


def _kept(r: dict[str, Any]) -> str:
    if r.get("best_epoch") is None:
        return "not trained"
    return "the prior alone" if r["best_epoch"] == 0 else f"epoch {r['best_epoch']}"


def curve_table(rows: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| design | poses | model | pos err median / p95 / max (mm) | rot err median / p95 / max (mrad) | s (calibrate / train) | terms kept (calibrate) / weights kept (train) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for key, label in MODELS:
            e = r["errors"][key]
            sec = {
                "geometric": r.get("seconds_geometric"),
                "joint terms": r.get("seconds_calibrate"),
                "residual": r.get("seconds_train"),
            }.get(key)
            seconds = "—" if sec is None else f"{sec:.1f}"
            if key == "residual" and r.get("epochs_run"):
                seconds += f" ({r['epochs_run']} epochs)"
            kept = {"joint terms": ", ".join(r.get("terms_kept") or []) or "none", "residual": _kept(r)}.get(key, "")
            stats = "refused by calibrate" if e is None and key != "residual" else "—" if e is None else _stat(e, "pos")
            lines.append(
                f"| {r['design']} | {r['rows']:,} | {label} | {stats} | {'—' if e is None else _stat(e, 'rot')} | {seconds} | {kept} |"
            )
    return [*lines, ""]


def _verdict(ok: bool) -> str:
    return "**met**" if ok else "**missed**"


SAME = 1e-3  # mm, mrad: a residual that kept its prior alone differs from it by float32 rounding only


def prior_check(r: dict[str, Any]) -> tuple[bool, str]:
    """Whether the residual is nowhere worse than its prior (position and rotation, median and p95) by
    more than :data:`SAME`."""
    res, cal = r["errors"]["residual"], r["errors"]["joint terms"]
    if res is None or cal is None:
        return True, "not trained"
    keys = ("pos_median", "pos_p95", "rot_median", "rot_p95")
    worse = [k for k in keys if res[k] > cal[k] + SAME]
    text = ", ".join(f"{k.replace('_', ' ')} {res[k]:.4f} vs {cal[k]:.4f}" for k in keys)
    return not worse, text


def must_show(rows: list[dict[str, Any]], plant: str, label: str) -> list[str]:
    med, p95, ratio = GOALS[plant]
    r = next((x for x in rows if x["design"] == "planned" and x["rows"] == MUST_ROWS), None)
    if r is None:
        return [f"- {label}: not run.", ""]
    res, geo = r["errors"]["residual"], r["errors"]["geometric"]
    times = geo["pos_median"] / res["pos_median"]
    times95 = geo["pos_p95"] / res["pos_p95"]
    ok_prior, prior_text = prior_check(r)
    return [
        f"- {label}, {MUST_ROWS} planned poses, the final model (residual over cal.json): position median {res['pos_median']:.4f} mm (≤ {med:g}) {_verdict(res['pos_median'] <= med)}; "
        f"p95 {res['pos_p95']:.4f} mm (≤ {p95:g}) {_verdict(res['pos_p95'] <= p95)}; "
        f"{times:.1f}× better than the geometric calibration's median {geo['pos_median']:.4f} mm (p95: {times95:.1f}×, {geo['pos_p95']:.4f} mm; ≥ {ratio:g}×) {_verdict(min(times, times95) >= ratio)}; "
        f"never worse than its prior cal.json ({prior_text}; mm, mrad; to {SAME:g}, the float32 rounding of a model's pose; weights kept: {_kept(r)}) {_verdict(ok_prior)}.",
    ]


def prior_summary(rows_by_plant: dict[str, list[dict[str, Any]]]) -> list[str]:
    out = []
    for plant, rows in rows_by_plant.items():
        bad = [f"{r['design']} {r['rows']}" for r in rows if not prior_check(r)[0]]
        prior = sum(1 for r in rows if r.get("best_epoch") == 0)
        out.append(
            f"- {plant}: the residual is worse than its prior by more than {SAME:g} mm / mrad in some statistic (position or rotation, median or p95) at {len(bad)} of {len(rows)} cells"
            + (f" ({', '.join(bad)})" if bad else "")
            + f"; its training kept the prior alone (no epoch beat it row by row) at {prior} of {len(rows)}."
        )
    return [*out, ""]


def moves_table(folder: Path, plant: str) -> list[str]:
    path = folder / plant / "moves" / "stages.json"
    if not path.is_file():
        return [f"Not run for the {plant} plant.", ""]
    stages = json.loads(path.read_text())
    lines = [
        f"**{plant} plant.** Stage 0: `plan-poses --count {ls.MOVE_START}` measured; each later stage adds the moves that "
        f"`dcmik solve --urdf <previous cal.json> --method exact --plant PLANT.json --pos-tol-m 1e-4 --rot-tol 1e-3 --measurements-out moves.csv` "
        f"made on {ls.MOVE_TARGETS} new targets (model-first, the default), tracker noise added, and refits `calibrate` and "
        "`gen-data` / `train --prior` on every file so far (`--measurements planned.csv --measurements round1/moves.csv ...`).",
        "",
        "| stage | files | rows | moves logged (solve s) | geometric: pos median / p95 (mm) | + joint terms: pos median / p95 (mm), rot median (mrad) | + residual: pos median / p95 (mm), rot median (mrad) | s (calibrate / train) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in stages:
        e = s["errors"]
        g, c, r = e["geometric"], e["joint terms"], e["residual"]
        logged = "—" if "logged" not in s else f"{s['logged']} ({s['seconds_solve']:.0f})"
        lines.append(
            f"| {s['stage']} | {len(s['files'])} | {s['rows']:,} | {logged} | {g['pos_median']:.4f} / {g['pos_p95']:.4f} | "
            f"{c['pos_median']:.4f} / {c['pos_p95']:.4f}, {c['rot_median']:.4f} | {r['pos_median']:.4f} / {r['pos_p95']:.4f}, {r['rot_median']:.4f} | "
            f"{s['seconds_calibrate']:.1f} / {s['seconds_train']:.1f} |"
        )
    return [*lines, ""]


def floor_table(folder: Path, rows_by_plant: dict[str, list[dict[str, Any]]]) -> list[str]:
    """The noise-free twins of the cells ``floor`` ran, beside the noisy cells."""
    lines = [
        "The same joints measured **without** tracker noise and fitted by the same commands (`python -m pipelines.learning_study floor "
        "--plant PLANT --design random --rows 1000`): what is left is the models' own error, not the tracker's.",
        "",
        "| plant | design, poses | measured | + joint terms: pos median / p95 (mm), rot median (mrad) | + residual: pos median / p95 (mm), rot median (mrad) | weights kept |",
        "|---|---|---|---|---|---|",
    ]
    found = False
    for plant, rows in rows_by_plant.items():
        for path in sorted((folder / plant).glob("*-*/noise-free/row.json")):
            clean = json.loads(path.read_text())
            noisy = next((r for r in rows if r["design"] == clean["design"] and r["rows"] == clean["rows"]), None)
            for label, r in (("with noise", noisy), ("noise-free", clean)):
                if r is None:
                    continue
                found = True
                c, res = r["errors"]["joint terms"], r["errors"]["residual"]
                cells = [
                    "—" if e is None else f"{e['pos_median']:.4f} / {e['pos_p95']:.4f}, {e['rot_median']:.4f}"
                    for e in (c, res)
                ]
                lines.append(
                    f"| {plant} | {r['design']} {r['rows']:,} | {label} | {cells[0]} | {cells[1]} | {_kept(r)} |"
                )
    return [*lines, ""] if found else []


def _cell(rows: list[dict[str, Any]], design: str, n: int) -> dict[str, Any] | None:
    return next((r for r in rows if r["design"] == design and r["rows"] == n), None)


def findings(rows_by_plant: dict[str, list[dict[str, Any]]]) -> list[str]:
    """What the tables say, each with its numbers (computed here from the rows)."""
    out = ["## What the numbers say", ""]
    for plant, rows in rows_by_plant.items():
        big = max((r for r in rows if r["errors"].get("joint terms")), key=lambda r: r["rows"], default=None)
        if big is None:
            continue
        g, c = big["errors"]["geometric"], big["errors"]["joint terms"]
        used = [r for r in rows if r.get("best_epoch")]
        gains = [
            f"{r['design']} {r['rows']}: {r['errors']['joint terms']['pos_median']:.4f} → {r['errors']['residual']['pos_median']:.4f} mm, "
            f"{r['errors']['joint terms']['rot_median']:.4f} → {r['errors']['residual']['rot_median']:.4f} mrad"
            for r in used
        ]
        dpos = max(
            (abs(r["errors"]["residual"]["pos_median"] - r["errors"]["joint terms"]["pos_median"]) for r in used),
            default=0.0,
        )
        drot = max(
            (abs(r["errors"]["residual"]["rot_median"] - r["errors"]["joint terms"]["rot_median"]) for r in used),
            default=0.0,
        )
        out.append(
            f"- **{plant}**: the joint terms do the work — at {big['design']} {big['rows']:,} the geometric calibration leaves "
            f"{g['pos_median']:.4f} mm median ({g['rot_median']:.3f} mrad), the joint terms {c['pos_median']:.4f} mm ({c['rot_median']:.4f} mrad). "
            f"The residual's training kept the prior alone at {len(rows) - len(used)} of {len(rows)} cells; where an epoch won on the validation rows "
            f"({'; '.join(gains) or 'none'}) the medians on the unseen poses moved by at most {dpos * 1e3:.1f} µm and {drot * 1e3:.0f} µrad, either way."
        )
        sizes = sorted({r["rows"] for r in rows})
        pairs = [(n, _cell(rows, "planned", n), _cell(rows, "random", n)) for n in sizes]
        text = [
            f"{n}: {p_['errors']['joint terms']['pos_median']:.4f} vs {r_['errors']['joint terms']['pos_median']:.4f}"
            for n, p_, r_ in pairs
            if p_ and r_ and p_["errors"]["joint terms"] and r_["errors"]["joint terms"]
        ]
        out.append(f"  Planned against random poses, joint-terms median (mm) — {'; '.join(text)}.")
    won = [
        f"{plant} {r['design']} {r['rows']:,} ({r['errors']['joint terms']['pos_median']:.4f} → {r['errors']['residual']['pos_median']:.4f} mm)"
        for plant, rows in rows_by_plant.items()
        for r in rows
        if r.get("best_epoch")
        and r["errors"]["residual"]["pos_median"] < 0.9 * r["errors"]["joint terms"]["pos_median"]
    ]
    out += [
        "- **What the residual adds.** On `all` the calibration's model is the plant's (harmonics 1-3, compliance under gravity, "
        "geometry): what it leaves falls with the poses as the noise averages out (the table above), with nothing systematic for a network. "
        "On `payload` the floor near 0.1 mm that more poses do not lower is the terms outside the calibration's model (the 4th harmonics, the "
        "2nd harmonic of a neighbour): the noise-free twin of a cell (the table after the learning curve) leaves the same error as the noisy one, so it is not the tracker's. "
        "It is a smooth function of the seven joints. The default residual DCM (24 × 3, patience 10) starts at the zero correction (epoch 0 "
        "is the prior's pose) and keeps an epoch only where it beats the prior row by row on the validation rows; it lowered the median "
        f"position error by more than 10 % at {'; '.join(won) or 'no cell'}, and elsewhere its validation score fell too slowly to beat "
        "the prior within its patience, so the training kept the prior (never worse than it on the must-show cells; the cells where an "
        "epoch was kept on 5-30 validation rows are listed above).",
        "- **Planned poses** (`plan-poses`: D-optimal for the *geometric* parameters) beat random ones for the joint terms only at the "
        "smallest sizes of the `all` plant; from 100 poses on, and on `payload` at every size, random poses calibrate the joint terms as "
        "well or better (the numbers per size above): the plan does not weigh the transmission, compliance and payload parameters.",
        "- **Logged moves** lower the error as they are added, by the same commands on several files: see the last section.",
        "",
    ]
    return out


def write_report(folder: Path, out: Path, command: str, note: str = "") -> None:
    rows_by_plant = {p: _rows(folder, p) for p in ls.PLANTS if (folder / p / "plant.json").is_file()}
    lines = [
        "# Calibrate, then learn the rest: open-loop error against the poses measured (`make realarm-learning`)",
        "",
        f"Generated by `{command}` on {time.strftime('%Y-%m-%d %H:%M')} ({platform.machine()}, {os.cpu_count()} CPU cores shared with "
        "another engineer's training job: seconds are indicative only). Nominal arm: PyBullet's Franka Panda (`franka_panda/panda.urdf`, "
        f"`panda_hand`). Tracker noise σ {realarm.NOISE_POS * 1e3:g} mm and {realarm.NOISE_ROT * 1e3:g} mrad per axis on every measured pose. "
        f"Open loop: the model's (or calibrated arm's) pose at {ls.TEST_POSES} random joint vectors no fit saw, against the plant's "
        "noise-free pose at the same joints." + (f" {note}" if note else ""),
        "",
        "## The plants and their error sources",
        "",
    ]
    for plant in rows_by_plant:
        lines.append(f"- **{plant}**: {sources(folder, plant)}.")
    lines += ["", COMMANDS, "", "## Goals", ""]
    if "all" in rows_by_plant:
        lines += must_show(
            rows_by_plant["all"], "all", "A: the `all` plant (transmission + gravity compliance + geometric)"
        )
    if "payload" in rows_by_plant:
        lines += must_show(
            rows_by_plant["payload"],
            "payload",
            "B: the `payload` plant (payload, coupled transmission, per-joint compliance, terms outside the fit)",
        )
    lines += ["", "The residual against its prior over every cell of the learning curve:", ""]
    lines += prior_summary(rows_by_plant)
    lines += findings(rows_by_plant)
    plans = sorted(
        (int(f.stem.split("-")[1]), json.loads(f.read_text())["seconds"])
        for f in (folder / "plans").glob("planned-*.json")
    )
    lines += ["## The learning curve", ""]
    if plans:
        lines += [
            "Seconds of `plan-poses` (once, shared by the plants): "
            + ", ".join(f"{n:,} poses {t:.0f} s" for n, t in plans)
            + ".",
            "",
        ]
    for plant, rows in rows_by_plant.items():
        lines += [f"### {plant} plant", ""]
        lines += curve_table(rows)
    lines += floor_table(folder, rows_by_plant)
    lines += ["## Logged moves added to the fit", ""]
    for plant in rows_by_plant:
        lines += moves_table(folder, plant)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(rows_by_plant, indent=1) + "\n")
