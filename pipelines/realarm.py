"""``make realarm`` helpers (issue 11): the "real" Panda, its measurements and targets, the report.

The real arm is PyBullet's Franka Panda with a seeded calibration error: every joint origin on the path
base → ``panda_hand`` (fixed joints included) moved by ``SHIFT_M`` (1 mm) in a random direction and
turned by ``TURN_DEG`` (0.15°) about a random axis. The user has the nominal URDF and measurements of
the real arm; every row of the report is judged on the real arm (the plant).

Subcommands (``python -m pipelines.realarm SUB ...``):

- ``perturb --out REAL.urdf``: write the perturbed URDF (fixed seed);
- ``measure --real REAL.urdf --samples N --out FILE.csv``: measurements as a tracker would give them
  (joint columns by name, then ``x, y, z, qx, qy, qz, qw`` in metres);
- ``targets --real REAL.urdf --n N --out FILE.parquet``: reachable targets of the real arm (a 9-wide
  ``pose`` column in the nominal arm's lengths);
- ``scale``: print the nominal arm's length (the measured dataset's ``--arm-length``, so that the
  nominal model's outputs mean the same on the measured arm);
- ``report --dir OUT --real REAL.urdf --out REPORT_DIR``: the table and figure of every row.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

NOMINAL = "franka_panda/panda.urdf"
EE_LINK = "panda_hand"
SHIFT_M = 1e-3
TURN_DEG = 0.15
PERTURB_SEED = 11
MEASURE_SEED = 1
TARGET_SEED = 2
POS_TOL, ROT_TOL = 1e-3, 0.01


def nominal_arm() -> Any:
    from dcmik_cli.arms import urdf_arm

    return urdf_arm(NOMINAL, ee_link=EE_LINK)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def perturb(out: Path, seed: int = PERTURB_SEED) -> dict[str, Any]:
    """Write the perturbed Panda to ``out``; returns what was moved (for the report)."""
    from scipy.spatial.transform import Rotation

    from dcmik_cli.arms import resolve_urdf_path

    arm = nominal_arm()
    tree = ET.parse(resolve_urdf_path(NOMINAL))
    joints = {j.get("name"): j for j in tree.getroot().iter("joint")}
    # the path base -> ee: walk up from the ee link through each joint's parent
    child_of = {j.find("child").get("link"): j for j in joints.values()}  # type: ignore[union-attr]
    path, link = [], EE_LINK
    while link in child_of:
        j = child_of[link]
        path.append(j)
        link = j.find("parent").get("link")  # type: ignore[union-attr]
    path.reverse()
    rng = np.random.default_rng(seed)
    shifts = SHIFT_M * _unit(rng.normal(size=(len(path), 3)))
    axes = _unit(rng.normal(size=(len(path), 3)))
    for j, shift, axis in zip(path, shifts, axes, strict=True):
        origin = j.find("origin")
        if origin is None:
            origin = ET.SubElement(j, "origin", xyz="0 0 0", rpy="0 0 0")
        xyz = np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
        rpy = np.array([float(v) for v in origin.get("rpy", "0 0 0").split()])
        R = Rotation.from_euler("xyz", rpy) * Rotation.from_rotvec(np.deg2rad(TURN_DEG) * axis)
        origin.set("xyz", " ".join(f"{v:.9f}" for v in xyz + shift))
        origin.set("rpy", " ".join(f"{v:.9f}" for v in R.as_euler("xyz")))
    out.parent.mkdir(parents=True, exist_ok=True)
    tree.write(out, encoding="unicode")
    return {
        "joints": [j.get("name") for j in path],
        "seed": seed,
        "shift_m": SHIFT_M,
        "turn_deg": TURN_DEG,
        "dof": arm.dof,
    }


def real_plant(real: Path) -> Any:
    from dcmik_cli.plants import plant_from_spec

    return plant_from_spec(str(real), nominal_arm(), EE_LINK)


def measure(real: Path, samples: int, out: Path, seed: int = MEASURE_SEED) -> None:
    """``samples`` uniform joint vectors of the real arm and its measured poses, as a CSV a tracker gives."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    arm = nominal_arm()
    q = arm.sample_joints(samples, np.random.default_rng(seed))
    with real_plant(real) as plant:
        pose = np.asarray(plant.measure_metres(q))
    cols = {name: q[:, j] for j, name in enumerate(arm.joint_names)}
    cols.update({c: pose[:, k] for k, c in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw"))})
    out.parent.mkdir(parents=True, exist_ok=True)
    pacsv.write_csv(pa.table(cols), out)


def targets(real: Path, n: int, out: Path, seed: int = TARGET_SEED) -> None:
    """``n`` reachable targets of the real arm: a Parquet ``pose`` column (nominal arm lengths)."""
    from dcmik_cli.datasets import FORMAT_VERSION, write_parquet

    arm = nominal_arm()
    q = arm.sample_joints(n, np.random.default_rng(seed))
    with real_plant(real) as plant:
        pose = plant.poses(q)
    write_parquet(out, [{"q": q, "pose": pose}], {"format": FORMAT_VERSION, "kind": "targets", "real": str(real)})


# --- the report -------------------------------------------------------------------------------
ROWS = [  # (row, label, solution file stem, what it is)
    (
        "a",
        "exact, nominal URDF",
        "a-exact",
        "dcmik's exact solver on the nominal URDF, no plant: the calibration error",
    ),
    ("b", "lm, nominal model + plant", "b-lm", "damped Gauss-Newton on the nominal model, feedback from the real arm"),
    (
        "b",
        "gradient, nominal model + plant",
        "b-gradient",
        "the paper's method on the nominal model, real-arm feedback",
    ),
    (
        "c",
        "lm, fine-tuned model + plant",
        "c-lm",
        "the nominal model fine-tuned on the measurements, real-arm feedback",
    ),
    (
        "d",
        "lm, measurements-only model + plant",
        "d-lm",
        "a model trained on the measurements alone, real-arm feedback",
    ),
    ("e", "fd on the plant", "e-fd", "model-free: damped Gauss-Newton on a finite-difference Jacobian of the real arm"),
]


def judge_on_plant(solutions: Path, real: Path) -> dict[str, Any]:
    """Success and errors of a solution file measured on the real arm (for row (a), solved without it)."""
    import torch

    from dcmik_cli.kinematics import pose_errors
    from dcmik_cli.solutions import read_solutions

    s = read_solutions(solutions)
    with real_plant(real) as plant:
        u = plant.poses(s.q)
    pe, re = pose_errors(torch.from_numpy(u), torch.from_numpy(s.target))
    ok = (pe <= POS_TOL) & (re <= ROT_TOL)
    return {"success": float(ok.double().mean()), "pos_err": pe.numpy(), "rot_err": re.numpy()}


def report(folder: Path, real: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dcmik_cli.solutions import read_solutions

    info = json.loads((folder / "perturbation.json").read_text())
    results: list[dict[str, Any]] = []
    for row, label, stem, what in ROWS:
        path = folder / f"{stem}.parquet"
        if not path.is_file():
            continue
        s = read_solutions(path)
        meta = s.meta
        if meta.get("judged_on") == "plant":
            success, pe, re = float(s.converged.mean()), s.pos_err, s.rot_err
            import pyarrow.parquet as pq

            queries = pq.read_table(path, columns=["plant_queries"]).column(0).to_numpy()
        else:
            j = judge_on_plant(path, real)
            success, pe, re, queries = j["success"], j["pos_err"], j["rot_err"], np.zeros(len(s.q))
        results.append(
            {
                "row": row,
                "label": label,
                "what": what,
                "stem": stem,
                "success": success,
                "queries_median": float(np.median(queries)),
                "queries_p95": float(np.percentile(queries, 95)),
                "queries_total": int(np.sum(queries)),
                "pos_err_median": float(np.median(pe)),
                "pos_err_p95": float(np.percentile(pe, 95)),
                "rot_err_median": float(np.median(re)),
                "seconds": float(meta["seconds"]),
                "targets": len(s.q),
                "solver": meta["solver"],
                "model": meta.get("model"),
                "pos_err": pe,
            }
        )
    out.mkdir(parents=True, exist_ok=True)
    scale = nominal_arm().scale
    fig, ax = plt.subplots(figsize=(7, 4))
    for r in results:
        err = np.sort(np.asarray(r["pos_err"]) * scale * 1e3)
        ax.plot(err, np.arange(1, len(err) + 1) / len(err), label=f"({r['row']}) {r['label']}")
    ax.axvline(POS_TOL * scale * 1e3, color="k", ls="--", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("position error on the real arm (mm)")
    ax.set_ylabel("fraction of targets")
    ax.legend(fontsize=7)
    ax.set_title("Panda with a 1 mm / 0.15° calibration error: error of the answer on the real arm")
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=110)
    plt.close(fig)
    fd = next((r for r in results if r["row"] == "e"), None)
    lines = [
        "# Arms known only by measurement (`make realarm`, issue 11)",
        "",
        f"Generated by `pipelines/realarm.py` on {time.strftime('%Y-%m-%d %H:%M')} ({platform.machine()}, "
        "2 shared CPU cores, loaded by other jobs: seconds are indicative only).",
        "",
        f"The *real* arm is PyBullet's Franka Panda with a seeded calibration error (seed {info['seed']}): every "
        f"joint origin on the path to `panda_hand` ({', '.join(info['joints'])}) moved by {info['shift_m'] * 1e3:g} mm "
        f"and turned by {info['turn_deg']:g}° about random directions (`out/realarm/real.urdf`). The user has the "
        "nominal URDF and 2,000 measurements of the real arm (joint values and the measured end-effector pose). "
        f"{results[0]['targets'] if results else 0:,} reachable targets of the real arm; every row is judged on "
        f"the real arm at 1e-3 arm lengths ({POS_TOL * scale * 1e3:.2f} mm) and 0.01 rad. Plant queries: joint "
        "rows passed to the real arm per target (all starts), what a real arm would be moved through.",
        "",
        "| row | solver | success | plant queries median | p95 | pos err median (mm) | pos err p95 (mm) | seconds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| ({r['row']}) | {r['label']} | **{100 * r['success']:.1f} %** | {r['queries_median']:g} | "
            f"{r['queries_p95']:g} | {r['pos_err_median'] * scale * 1e3:.3f} | {r['pos_err_p95'] * scale * 1e3:.3f} | "
            f"{r['seconds']:.1f} |"
        )
    lines += ["", "![errors](errors.png)", "", "## Goals", ""]
    for r in results:
        if r["row"] not in ("b", "c"):
            continue
        ok_s = r["success"] >= 0.99
        ratio = r["queries_median"] / fd["queries_median"] if fd and fd["queries_median"] else float("nan")
        ok_q = ratio <= 0.2
        lines.append(
            f"- ({r['row']}) {r['label']}: success {100 * r['success']:.1f} % — **{'met' if ok_s else 'missed'}** "
            f"(≥ 99 %); median plant queries {r['queries_median']:g} = {ratio:.2f} × fd's "
            f"{fd['queries_median'] if fd else float('nan'):g} — **{'met' if ok_q else 'missed'}** (≤ 0.2)."
        )
    lines += ["", "## Rows", ""]
    for r in results:
        cfg = r["solver"]
        keys = (
            "method",
            "iterations",
            "restarts",
            "eta",
            "momentum",
            "damping",
            "feedback",
            "metric_every",
            "inner_steps",
            "lazy_restarts",
        )
        lines.append(
            f"- ({r['row']}) {r['what']}: "
            + ", ".join(f"{k}={cfg[k]}" for k in keys if k in cfg)
            + (f"; model `{r['model']}`" if r["model"] else "")
        )
    lines += [
        "",
        "## Reading",
        "",
        "- Row (a) is the calibration error as it is: the exact solver on the nominal URDF is sure of itself",
        "  and lands millimetres from the target on the real arm.",
        "- The learned rows are steered by the real arm's measured pose (eq. 4), so the nominal model's own",
        "  bias drops out; what it must still get right is the direction of a step (its Jacobian). Plant rows",
        "  are the cost: every row sets `--lazy-restarts` (a target's random restarts wake only when its first",
        "  start stalls; `fd` runs with the same rule, so the yardstick is fair), and the learned solvers take",
        "  `--inner-steps` model-only steps between two measured poses, towards eq. 4's desired output held",
        "  fixed: the model, corrected by one measurement, stands in for the arm between measurements.",
        "- An earlier run of this pipeline (a 30-epoch nominal model, restarts from the first iteration, one",
        "  model step per measurement) reached 93.1 % for (b) lm at 62 median plant queries against fd's 174:",
        "  the nominal model's accuracy (now 100 epochs) and the two settings above made the difference.",
        "- Row (d) shows why the nominal model matters: 2,000 measurements alone do not teach the arm.",
    ]
    (out / "README.md").write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(
        json.dumps([{k: v for k, v in r.items() if k != "pos_err"} for r in results], indent=1)
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipelines.realarm")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("perturb")
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("measure")
    p.add_argument("--real", type=Path, required=True)
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("targets")
    p.add_argument("--real", type=Path, required=True)
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--out", type=Path, required=True)
    sub.add_parser("scale")
    p = sub.add_parser("report")
    p.add_argument("--dir", type=Path, required=True)
    p.add_argument("--real", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    if a.cmd == "perturb":
        info = perturb(a.out)
        a.out.with_name("perturbation.json").write_text(json.dumps(info, indent=1))
    elif a.cmd == "measure":
        measure(a.real, a.samples, a.out)
    elif a.cmd == "targets":
        targets(a.real, a.n, a.out)
    elif a.cmd == "scale":
        print(repr(nominal_arm().scale))
    else:
        report(a.dir, a.real, a.out)


if __name__ == "__main__":
    main()
