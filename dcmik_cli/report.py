"""Writing an evaluation to disk: ``metrics.json``, the figures and ``report.md``."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dcmik_cli.evaluation import EvalOutcome
from dcmik_cli.figures import convergence_figure, reach_figure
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


def methods_table(rows: Sequence[tuple[str, str, dict[str, Any]]]) -> str:
    """A Markdown table of (arm, solver, summary) rows."""
    lines = [
        "| arm | solver | success | pos err median | pos err p95 | rot err median (rad) | iterations median "
        "| seconds |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    lines += ["| " + " | ".join([arm, name, *summary_cells(m)]) + " |" for arm, name, m in rows]
    return "\n".join(lines)


def write_outcome(outcome: EvalOutcome, out: Path) -> dict[str, Path]:
    """Write ``metrics.json``, ``convergence.png``, ``arm.png``, one figure per difficult condition
    and ``report.md`` into ``out``; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    m = outcome.metrics
    paths = {"metrics": out / "metrics.json", "convergence": out / "convergence.png"}
    write_json(paths["metrics"], m)
    convergence_figure(
        {name: s["mse"] for name, s in m["methods"].items()},
        paths["convergence"],
        f"{m['arm']}: pose MSE over {m['targets']} targets",
    )
    scenarios = [("arm", outcome.reach)] if outcome.reach is not None else []
    scenarios += [(f"condition-{c.name}", c) for c in outcome.conditions]
    for key, scenario in scenarios:
        r = scenario.result
        if r.trace_q is None:
            continue
        paths[key] = out / f"{key}.png"
        reach_figure(
            outcome.arm,
            [r.trace_q[:, i] for i in range(len(scenario.targets))],
            list(scenario.targets),
            paths[key],
            [f"{scenario.name}: pos err {r.pos_err[i]:.1e}, rot err {r.rot_err[i]:.1e}" for i in range(len(r.pos_err))],
            locked=scenario.locked,
        )
    write_text(out / "report.md", outcome_markdown(outcome, paths))
    paths["report"] = out / "report.md"
    return paths


def outcome_markdown(outcome: EvalOutcome, paths: dict[str, Path]) -> str:
    m = outcome.metrics
    rows = [(m["arm"], name, s) for name, s in m["methods"].items()]
    parts = [
        f"# dcmik eval: {m['arm']}",
        "",
        f"Model `{m['model']}` ({m['cell']}, {m['dof']} joint values); forward pose MSE on fresh samples "
        f"{m['forward_mse']:.3e}. {m['targets']} reachable targets (poses of uniform random joint vectors, "
        f"seed {m['seed']}), every solver from the middle of the joint limits"
        f"{' plus ' + str(m['restarts']) + ' random restarts' if m.get('restarts') else ''}, at most {m['iterations']} "
        "iterations. Success: position error ≤ 1e-3 arm lengths and orientation error ≤ 0.01 rad, "
        "both measured with the true kinematics.",
        "",
        methods_table(rows),
        "",
        "## Convergence (the paper's Fig. 3)",
        "",
        "![convergence](convergence.png)",
        "",
    ]
    if "arm" in paths:
        parts += ["## Reaching the target (the paper's Fig. 4)", "", "![arm](arm.png)", ""]
        parts += ["Grey: start and intermediate iterates; blue: the final pose; dashed: the target frame.", ""]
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
    """Several models: one convergence plot with a curve per arm, and a table of all arms and solvers."""
    out.mkdir(parents=True, exist_ok=True)
    curves = {o.metrics["arm"]: o.metrics["methods"][method]["mse"] for o in outcomes if method in o.metrics["methods"]}
    paths = {"convergence": out / "convergence.png", "metrics": out / "metrics.json", "report": out / "report.md"}
    convergence_figure(curves, paths["convergence"], f"pose MSE over iterations ({method})")
    write_json(paths["metrics"], {"models": [o.metrics for o in outcomes]})
    rows = [(o.metrics["arm"], name, s) for o in outcomes for name, s in o.metrics["methods"].items()]
    text = "\n".join(
        [
            "# dcmik eval: all arms",
            "",
            methods_table(rows),
            "",
            "![convergence](convergence.png)",
            "",
            *[f"- [{o.metrics['arm']}]({slug(o.metrics['arm'])}/report.md)" for o in outcomes],
            "",
        ]
    )
    write_text(paths["report"], text)
    return paths


def slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
