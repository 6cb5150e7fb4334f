"""Figures of an evaluation, drawn so that a reader can check them: the paper's Fig. 3 (pose MSE over
iterations) and Fig. 4 (the arm moving to its target), and the same for each difficult condition.

Contract:

- **Convergence** (:func:`convergence_figure`): per curve (a solver, or a model) the mean *and* the
  median over targets of each target's pose MSE (the 9-vector against its target, true kinematics), on
  a log axis. The mean alone is ruled by the few targets a single start misses; the median is the
  typical target. The title says what is averaged, the legend each curve's success rate; the x axis
  ends shortly after the last curve stops changing.
- **Reaching** (:func:`reach_figure`): one 3-D panel per target with the start (grey, dashed), the
  traced iterates fading from light to dark, the solution (blue), the end-effector path (orange), the
  target frame (x, y, z axes in red, green, blue, labelled) and the reached frame (thin). Each panel has
  equal aspect, its limits from the solution, the base and the target frame with a margin, and the start
  where it is at most twice that size (else the start and early iterates are clipped to the box: a
  40-joint arm's knot fills its panel instead of a corner of its straight start's). Its title says
  ``reached`` (green) or ``failed`` (red) with the iterations and both errors. A last column plots
  every target's position and orientation error over the iterations against the success tolerances.
- **Units**: positions are drawn in ``arm.unit``: metres (arm lengths times ``arm.scale``) for
  URDF arms, arm lengths for the chains, whose unit is their length; every axis label names its unit.

The ``make_*`` builders return the :class:`~matplotlib.figure.Figure` (tests read its titles and
labels); the ``*_figure`` functions save it as a PNG, atomically. Matplotlib with the Agg backend: no
screen needed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator

from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.kinematics import pose_to_rotation
from dcmik_cli.io import atomic_path
from dcmik_cli.solving.solvers import SolveResult

AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")  # x, y, z
REACHED, FAILED = "darkgreen", "red"
MAX_ITERATES = 10  # traced iterates drawn per panel, start and solution included
MSE_FLOOR = 1e-16  # log axes: an exact zero is drawn here


def _save(fig: Figure, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)


# --- convergence (Fig. 3) --------------------------------------------------------------------------
def _last_change(curve: np.ndarray) -> int:
    """The last iteration at which ``curve`` still changes (relative to its final value)."""
    moving = np.nonzero(np.abs(np.diff(curve)) > 1e-9 * max(abs(float(curve[-1])), MSE_FLOOR))[0]
    return int(moving[-1]) + 1 if len(moving) else 0


def make_convergence_figure(series: Mapping[str, Mapping[str, Any] | Sequence[float]], title: str) -> Figure:
    """Pose MSE over iterations, one colour per entry of ``series`` (the paper's Fig. 3).

    Each entry is a solver's summary (``metrics["methods"][name]`` of ``dcmik eval``): ``mse`` (the mean
    over targets, ``(iterations + 1,)``), and where present ``mse_median`` (drawn dashed) and
    ``success`` (in the legend); a bare sequence is a mean curve alone.
    """
    fig, ax = plt.subplots(figsize=(7.0, 4.6))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    end, has_median, targets = 1, False, None
    for k, (name, entry) in enumerate(series.items()):
        summary = entry if isinstance(entry, Mapping) else {"mse": entry}
        colour = colours[k % len(colours)]
        mean = np.maximum(np.asarray(summary["mse"], dtype=np.float64), MSE_FLOOR)
        label = name if "success" not in summary else f"{name}: {100 * summary['success']:.0f} % reached"
        ax.plot(np.arange(len(mean)), mean, color=colour, lw=1.8, label=label)
        end = max(end, _last_change(mean))
        if summary.get("mse_median") is not None:
            median = np.maximum(np.asarray(summary["mse_median"], dtype=np.float64), MSE_FLOOR)
            ax.plot(np.arange(len(median)), median, color=colour, lw=1.4, ls="--")
            end, has_median = max(end, _last_change(median)), True
        targets = summary.get("targets", targets)
        length = len(mean)
    ax.set_xlim(0, min(length - 1, max(10, int(1.15 * end) + 1)))
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("pose MSE per target (9-vector, true kinematics)")
    over = f"over {targets} targets" if targets else "over targets"
    ax.set_title(f"{title}\nsolid: mean {over}" + (", dashed: median" if has_median else ""), fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    first = ax.legend(loc="upper right", fontsize=8)
    if has_median:
        ax.add_artist(first)
        styles = [Line2D([], [], color="0.3", lw=1.8), Line2D([], [], color="0.3", lw=1.4, ls="--")]
        ax.legend(styles, ["mean", "median"], loc="lower left", fontsize=8)
    return fig


def convergence_figure(series: Mapping[str, Mapping[str, Any] | Sequence[float]], path: Path, title: str) -> None:
    """:func:`make_convergence_figure`, saved to ``path``."""
    _save(make_convergence_figure(series, title), path)


# --- reaching the target (Fig. 4) ------------------------------------------------------------------
def length_text(arm: Arm, err: float) -> str:
    """A position error given in arm lengths, in the arm's unit (millimetres for metre arms)."""
    if arm.unit == "m":
        return f"{1e3 * err * arm.scale:.2g} mm"
    return f"{err:.1e} {arm.unit}"


def panel_title(arm: Arm, index: int, converged: bool, iterations: int, pos_err: float, rot_err: float) -> str:
    """``target i: reached in k iterations`` or ``target i: failed after k iterations``, with both errors."""
    status = f"reached in {iterations}" if converged else f"failed after {iterations}"
    return f"target {index + 1}: {status} iterations\npos err {length_text(arm, pos_err)}, rot err {rot_err:.2g} rad"


def _frame_segments(pose: np.ndarray, scale: float, length: float) -> tuple[np.ndarray, np.ndarray]:
    """``(origin (3,), tips (3, 3))`` of a 9-vector pose's x, y, z axes, positions times ``scale``."""
    R = pose_to_rotation(torch.from_numpy(np.asarray(pose, dtype=np.float64))).numpy()
    origin = np.asarray(pose[:3], dtype=np.float64) * scale
    return origin, origin[None, :] + length * R.T


def _equal_limits(ax: Any, points: np.ndarray, margin: float = 0.12) -> None:
    """Equal aspect, limits around ``points (M, 3)`` with ``margin`` of their largest extent."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    half = 0.5 * float((hi - lo).max()) * (1.0 + 2.0 * margin) + 1e-9
    centre = 0.5 * (lo + hi)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))


def _draw_panel(ax: Any, arm: Arm, trace: np.ndarray, target: np.ndarray, stop: int, locked: Sequence[int]) -> None:
    """One target: ``trace (iterations + 1, dof)``, drawn up to iteration ``stop``."""
    scale = arm.scale
    with torch.no_grad():
        points = arm.joint_positions(torch.from_numpy(trace[: stop + 1])).numpy() * scale  # (stop+1, K+1, 3)
    shown = np.unique(np.linspace(0, stop, min(stop + 1, MAX_ITERATES)).round().astype(int))
    middle = shown[1:-1]
    ramp = plt.get_cmap("Blues")(np.linspace(0.3, 0.75, max(len(middle), 1)))
    clip = {"axlim_clip": True}  # the box fits the solution and the target; the start may leave it
    for k, it in enumerate(middle):  # fading from the start (light) to the solution (dark)
        pts = points[it]
        ax.plot(*pts.T, "-", color=ramp[k], alpha=0.35 + 0.4 * k / max(len(middle) - 1, 1), lw=1.0, **clip)
    dots = 2.8 if points.shape[1] <= 16 else 1.2  # forty joints' dots would hide the arm
    ax.plot(*points[0].T, "--o", color="0.45", lw=1.3, ms=0.7 * dots, **clip)
    ax.plot(*points[-1].T, "-o", color="tab:blue", lw=2.4, ms=dots, **clip)
    ax.plot(*points[:, -1].T, "-", color="tab:orange", lw=1.2, **clip)
    solution = points[-1]
    extent = float((solution.max(0) - solution.min(0)).max()) or 1.0
    origin, tips = _frame_segments(target, scale, 0.0)
    extent = max(extent, float(np.linalg.norm(origin - solution[-1])))
    length = 0.2 * extent
    origin, tips = _frame_segments(target, scale, length)
    for k, tip in enumerate(tips):
        ax.plot(*np.stack([origin, tip]).T, color=AXIS_COLOURS[k], lw=2.6)
        ax.text(*(origin + 1.15 * (tip - origin)), "xyz"[k], color=AXIS_COLOURS[k], fontsize=8, weight="bold")
    ax.scatter(*origin, color="black", marker="*", s=60, depthshade=False)
    with torch.no_grad():
        reached = arm.forward_kinematics(torch.from_numpy(trace[stop])).numpy()
    r_origin, r_tips = _frame_segments(reached, scale, 0.7 * length)
    for k, tip in enumerate(r_tips):
        ax.plot(*np.stack([r_origin, tip]).T, color=AXIS_COLOURS[k], lw=1.0, alpha=0.7)
    if locked:  # joint j of the model sits at the start of its segment: frame j // step_width
        joints = sorted({index // arm.step_width for index in locked})
        ax.scatter(*points[-1][joints].T, color="black", s=24, depthshade=False)
    box = np.concatenate([solution, origin[None], tips, 1.15 * r_tips - 0.15 * r_origin])
    start_extent = float((points[0].max(0) - points[0].min(0)).max())
    if start_extent <= 2.0 * float((box.max(0) - box.min(0)).max()):  # a start of the arm's size stays in view
        box = np.concatenate([box, points[0]])
    _equal_limits(ax, box)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    unit = arm.unit
    ax.set_xlabel(f"x ({unit})", fontsize=8)
    ax.set_ylabel(f"y ({unit})", fontsize=8)
    ax.set_zlabel(f"z ({unit})", fontsize=8)
    ax.tick_params(labelsize=7)


def make_reach_figure(
    arm: Arm,
    targets: np.ndarray,
    result: SolveResult,
    title: str,
    locked: Sequence[int] = (),
    pos_tol: float = 1e-3,
    rot_tol: float = 0.01,
) -> Figure:
    """The arm moving to each of ``targets (N, 9)`` as ``result`` traced it (``trace_q`` required;
    ``trace_pos_err`` / ``trace_rot_err`` add the error column); ``locked`` joint values are marked."""
    if result.trace_q is None:
        raise ValueError("make_reach_figure needs a result solved with trace_q=True")
    n = len(targets)
    errors = result.trace_pos_err is not None and result.trace_rot_err is not None
    fig = plt.figure(figsize=(4.3 * n + (4.0 if errors else 0.0), 5.0))
    grid = fig.add_gridspec(2, n + int(errors), width_ratios=[1.0] * n + ([0.85] if errors else []))
    last = len(result.trace_q) - 1
    stops = np.clip(np.asarray(result.iterations, dtype=np.int64), 1, last)
    for i in range(n):
        ax = fig.add_subplot(grid[:, i], projection="3d")
        _draw_panel(ax, arm, result.trace_q[:, i], np.asarray(targets[i]), int(stops[i]), locked)
        ok = bool(result.converged[i])
        text = panel_title(arm, i, ok, int(result.iterations[i]), float(result.pos_err[i]), float(result.rot_err[i]))
        ax.set_title(text, fontsize=9, color=REACHED if ok else FAILED)
    if errors:
        assert result.trace_pos_err is not None and result.trace_rot_err is not None
        end = min(last, max(10, int(1.1 * stops.max()) + 1))
        steps = np.arange(end + 1)
        unit = arm.unit
        factor = arm.scale if unit == "m" else 1.0
        panels = [
            (result.trace_pos_err * factor, pos_tol * factor, f"pos err ({unit})"),
            (result.trace_rot_err, rot_tol, "rot err (rad)"),
        ]
        for row, (trace, tol, label) in enumerate(panels):
            ax = fig.add_subplot(grid[row, n])
            for i in range(n):
                ok = bool(result.converged[i])
                ax.plot(
                    steps,
                    np.maximum(trace[: end + 1, i], MSE_FLOOR),
                    color=REACHED if ok else FAILED,
                    lw=1.3,
                    ls=("-", "--", ":")[i % 3],
                    label=f"target {i + 1}",
                )
            ax.axhline(tol, color="0.3", lw=0.9, ls="-.", label="success tolerance")
            ax.set_yscale("log")
            ax.set_ylabel(label, fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(True, which="both", alpha=0.3)
            if row == 1:
                ax.set_xlabel("iteration", fontsize=8)
            else:
                ax.legend(fontsize=7, loc="upper right")
                ax.set_title("errors of the best pose so far", fontsize=9)
    handles = [
        Line2D([], [], color="0.45", ls="--", marker="o", ms=2.5, label="start"),
        Line2D([], [], color=plt.get_cmap("Blues")(0.45), lw=1.0, label="iterates (light: early)"),
        Line2D([], [], color="tab:blue", lw=2.4, marker="o", ms=2.5, label="solution"),
        Line2D([], [], color="tab:orange", lw=1.2, label="end-effector path"),
        Line2D([], [], color="black", marker="*", ls="", ms=8, label="target; frame x y z = red green blue"),
        Line2D([], [], color="tab:red", lw=1.0, alpha=0.7, label="reached frame (thin)"),
    ]
    if locked:
        handles.append(Line2D([], [], color="black", marker="o", ls="", ms=4, label="locked joints"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=11)
    fig.subplots_adjust(bottom=0.1, top=0.84, wspace=0.4, hspace=0.3)
    return fig


def reach_figure(
    arm: Arm,
    targets: np.ndarray,
    result: SolveResult,
    path: Path,
    title: str,
    locked: Sequence[int] = (),
    pos_tol: float = 1e-3,
    rot_tol: float = 0.01,
) -> None:
    """:func:`make_reach_figure`, saved to ``path``."""
    _save(make_reach_figure(arm, targets, result, title, locked, pos_tol, rot_tol), path)
