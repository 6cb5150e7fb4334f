"""Writing an evaluation to disk: ``metrics.json``, the figures and ``report.md``.

Several models (``dcmik eval --model A --model B``) are kept apart by their file, never by their arm
alone (two cells of one arm are two models): each gets a label ``arm (cell, file name)`` and a folder
named after the file's stem, both made unique (:func:`model_keys`); the combined curves, table rows and
``metrics.json`` entries carry that label.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dcmik_cli.application.evaluation import EvalOutcome
from dcmik_cli.application.figures import convergence_figure, reach_figure
from dcmik_cli.io import atomic_path


def write_json(path: Path, obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2) + "\n")


def write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def summary_cells(m: dict[str, Any]) -> list[str]:
    """One solver's summary as table cells: success, pos err median and p95, rot err median,
    iterations median, seconds (shared by the Markdown report and the CLI's table)."""
    return [
        f"{100 * m['success']:.1f} %",
        f"{m['pos_err_median']:.2e}",
        f"{m['pos_err_p95']:.2e}",
        f"{m['rot_err_median']:.2e}",
        f"{m['iterations_median']:.0f}",
        f"{m['seconds']:.2f}",
    ]


def methods_table(rows: Sequence[tuple[str, str, dict[str, Any]]], first: str = "arm") -> str:
    """A Markdown table of (arm or model label, solver, summary) rows; ``first`` heads the first column."""
    lines = [
        f"| {first} | solver | success | pos err median | pos err p95 | rot err median (rad) | iterations median "
        "| seconds |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    lines += ["| " + " | ".join([arm, name, *summary_cells(m)]) + " |" for arm, name, m in rows]
    return "\n".join(lines)


def model_keys(paths: Sequence[Path], arms: Sequence[str], cells: Sequence[str]) -> list[tuple[str, str]]:
    """``(label, folder)`` per model: ``chain5 (dcm, model.pt)`` and the file's stem, both unique.

    Two files of one name in different folders are labelled by the path as given; the same file given
    twice gets ``#2``; folders take ``-2``, ``-3``, ... in the order given.
    """
    names = [Path(p).name for p in paths]
    labels = []
    for path, name, arm, cell in zip(paths, names, arms, cells, strict=True):
        shown = name if names.count(name) == 1 else str(path)
        labels.append(f"{arm} ({cell}, {shown})")
    labels = _unique(labels, " #{}")
    folders = _unique([slug(Path(p).stem) or "model" for p in paths], "-{}")
    return list(zip(labels, folders, strict=True))


def _unique(names: Sequence[str], suffix: str) -> list[str]:
    """``names`` with the second and later copies of a name suffixed (``suffix.format(k)``, k = 2, 3, ...)."""
    seen: set[str] = set()
    out = []
    for name in names:
        candidate, k = name, 1
        while candidate.lower() in seen:  # case-insensitive: folders on macOS and Windows
            k += 1
            candidate = name + suffix.format(k)
        seen.add(candidate.lower())
        out.append(candidate)
    return out


def write_outcome(outcome: EvalOutcome, out: Path) -> dict[str, Path]:
    """Write ``metrics.json``, ``convergence.png``, ``arm.png``, one figure per difficult condition
    and ``report.md`` into ``out``; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    m = outcome.metrics
    label = m.get("label", m["arm"])
    paths = {"metrics": out / "metrics.json", "convergence": out / "convergence.png"}
    write_json(paths["metrics"], m)
    convergence_figure(m["methods"], paths["convergence"], f"{label}: pose MSE per iteration")
    tolerances = m.get("success_thresholds", {"pos": 1e-3, "rot": 0.01})
    scenarios = [("arm", outcome.reach, f"{label}: {outcome.reach.description}")] if outcome.reach is not None else []
    scenarios += [(f"condition-{c.name}", c, f"{label}, {c.name}: {c.description}") for c in outcome.conditions]
    for key, scenario, title in scenarios:
        if scenario.result.trace_q is None:
            continue
        paths[key] = out / f"{key}.png"
        reach_figure(
            outcome.arm,
            scenario.targets,
            scenario.result,
            paths[key],
            title,
            locked=scenario.locked,
            pos_tol=tolerances["pos"],
            rot_tol=tolerances["rot"],
        )
    write_text(out / "report.md", outcome_markdown(outcome, paths))
    paths["report"] = out / "report.md"
    return paths


def _forward_error(outcome: EvalOutcome) -> str:
    """The model's forward error on the fresh samples in people's units (mm and degrees), or ``""``."""
    from dcmik_cli.geometry.units import pose_error_text

    text = pose_error_text(outcome.arm, outcome.metrics, prefix="forward_")
    return "" if text is None else f" (error {text})"


def outcome_markdown(outcome: EvalOutcome, paths: dict[str, Path]) -> str:
    m = outcome.metrics
    rows = [(m["arm"], name, s) for name, s in m["methods"].items()]
    parts = [
        f"# dcmik eval: {m.get('label', m['arm'])}",
        "",
        f"Model `{m['model']}` ({m['cell']}, {m['dof']} joint values); forward pose MSE on fresh samples "
        f"{m['forward_mse']:.3e}{_forward_error(outcome)}. {m['targets']} reachable targets (poses of uniform "
        "random joint vectors, "
        f"seed {m['seed']}), every solver from the middle of the joint limits"
        f"{' plus ' + str(m['restarts']) + ' random restarts' if m.get('restarts') else ''}, at most {m['iterations']} "
        "iterations. Success: position error ≤ 1e-3 arm lengths and orientation error ≤ 0.01 rad, "
        "both measured with the true kinematics.",
        "",
        methods_table(rows),
        "",
        "## Convergence (the paper's Fig. 3)",
        "",
        f"Solid: the mean over the {m['targets']} targets of each target's pose MSE; dashed: the median "
        "(the typical target: a few missed targets rule the mean).",
        "",
        "![convergence](convergence.png)",
        "",
    ]
    if "arm" in paths:
        parts += ["## Reaching the target (the paper's Fig. 4)", "", "![arm](arm.png)", ""]
        parts += [
            f"Positions in {outcome.arm.unit}. Grey dashed: the start; light to dark blue: the iterates; "
            "blue: the solution; orange: the end-effector path; star and thick red/green/blue axes: the target "
            "frame (x, y, z), thin axes: the frame reached. A panel titled in red failed. Right: each target's "
            "errors over the iterations against the success tolerances.",
            "",
        ]
    if outcome.conditions:
        parts += ["## Difficult conditions", ""]
        for s in outcome.conditions:
            r = s.result
            ok = int(r.converged.sum())
            parts += [
                f"### {s.name}: {s.description}",
                "",
                f"gradient with feedback: {ok}/{len(r.converged)} converged; position errors "
                + ", ".join(f"{v:.2e}" for v in r.pos_err)
                + "; orientation errors "
                + ", ".join(f"{v:.2e}" for v in r.rot_err)
                + " rad.",
                "",
                f"![{s.name}](condition-{s.name}.png)",
                "",
            ]
    return "\n".join(parts)


def write_combined(outcomes: Sequence[EvalOutcome], out: Path, method: str = "gradient") -> dict[str, Path]:
    """Several models: one convergence plot with a curve per model (its label), and a table of every
    model and solver; each model's own report lies in its folder (``metrics["folder"]``)."""
    out.mkdir(parents=True, exist_ok=True)
    label = [o.metrics.get("label", o.metrics["arm"]) for o in outcomes]
    curves = {
        lab: o.metrics["methods"][method]
        for lab, o in zip(label, outcomes, strict=True)
        if method in o.metrics["methods"]
    }
    paths = {"convergence": out / "convergence.png", "metrics": out / "metrics.json", "report": out / "report.md"}
    convergence_figure(curves, paths["convergence"], f"pose MSE per iteration ({method}), one colour per model")
    write_json(paths["metrics"], {"models": [o.metrics for o in outcomes]})
    rows = [(lab, name, s) for lab, o in zip(label, outcomes, strict=True) for name, s in o.metrics["methods"].items()]
    text = "\n".join(
        [
            "# dcmik eval: all models",
            "",
            methods_table(rows, first="model"),
            "",
            f"Solid: the mean over targets of each target's pose MSE with `{method}`; dashed: the median.",
            "",
            "![convergence](convergence.png)",
            "",
            *[
                f"- [{lab}]({o.metrics.get('folder', slug(o.metrics['arm']))}/report.md): `{o.metrics['model']}`"
                for lab, o in zip(label, outcomes, strict=True)
            ],
            "",
        ]
    )
    write_text(paths["report"], text)
    return paths


def slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
