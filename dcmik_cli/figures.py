"""Figures of an evaluation: the paper's Fig. 3 (pose MSE over iterations) and Fig. 4 (the arm
moving to its target). Matplotlib with the Agg backend: no screen needed."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from dcmik_cli.arms import Arm
from dcmik_cli.io import atomic_path
from dcmik_cli.kinematics import joint_positions, pose_to_rotation


def _save(fig: plt.Figure, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def convergence_figure(curves: Mapping[str, Sequence[float]], path: Path, title: str) -> None:
    """Pose MSE (log scale) over iterations, one curve per solver or per arm (the paper's Fig. 3)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, curve in curves.items():
        values = np.maximum(np.asarray(curve, dtype=np.float64), 1e-16)
        ax.plot(np.arange(len(values)), values, label=name, lw=1.6)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("pose MSE (true kinematics)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    _save(fig, path)


def _draw_frame(ax: plt.Axes, pose: np.ndarray, length: float, style: str = "-", alpha: float = 1.0) -> None:
    R = pose_to_rotation(torch.from_numpy(pose)).numpy()
    p = pose[:3]
    for k, colour in enumerate(("tab:red", "tab:green", "tab:blue")):
        end = p + length * R[:, k]
        ax.plot(*zip(p, end, strict=True), color=colour, ls=style, lw=2.0, alpha=alpha)


def _draw_arm(ax: plt.Axes, points: np.ndarray, colour: str, alpha: float, lw: float) -> None:
    ax.plot(points[:, 0], points[:, 1], points[:, 2], "-o", color=colour, alpha=alpha, lw=lw, ms=2.5)


def reach_figure(
    arm: Arm,
    traces: Sequence[np.ndarray],
    targets: Sequence[np.ndarray],
    path: Path,
    titles: Sequence[str],
    locked: Sequence[int] = (),
) -> None:
    """The arm moving from its start (grey) through the solver's iterates to the final pose (blue),
    with the target frame drawn dashed (the paper's Fig. 4). ``traces[i]``: ``(iterations + 1, dof)``."""
    n = len(traces)
    fig = plt.figure(figsize=(4.2 * n, 4.4))
    for i, (trace, target) in enumerate(zip(traces, targets, strict=True)):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        frames = np.unique(np.linspace(0, len(trace) - 1, 8).round().astype(int))
        points = joint_positions(arm, torch.from_numpy(trace[frames])).numpy()
        for k, pts in enumerate(points):
            last = k == len(points) - 1
            _draw_arm(ax, pts, "tab:blue" if last else "0.5", 1.0 if last or k == 0 else 0.25, 2.2 if last else 1)
        _draw_frame(ax, np.asarray(target), 0.12, style="--", alpha=0.9)
        if locked:  # mark the joints whose values are locked (joint j sits at the start of segment j)
            joints = sorted({index // arm.step_width for index in locked})
            ax.scatter(*points[-1][joints].T, color="black", s=22, depthshade=False)
        reach = 1.05 * max(1.0, float(np.abs(target[:3]).max()))
        ax.set_xlim(-reach, reach)
        ax.set_ylim(-reach, reach)
        ax.set_zlim(-0.2 * reach if arm.stands_on_floor else -reach, reach)
        ax.set_title(titles[i], fontsize=9)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
    _save(fig, path)
