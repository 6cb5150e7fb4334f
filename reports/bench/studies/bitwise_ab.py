"""Every output array of the compiled solves, written by one tree and compared bit for bit with another's:
the check that a change to the kernels' or the per-call path's bookkeeping (fastkin.cpp's allocation, the
API's per-call work) left every answer as it was.

Run from the repository root, once in the tree before and once after (each with its own build)::

    PYTHONPATH=. .venv/bin/python reports/bench/studies/bitwise_ab.py write /tmp/before.npz MODEL.pt
    PYTHONPATH=. .venv/bin/python reports/bench/studies/bitwise_ab.py write /tmp/after.npz MODEL.pt
    PYTHONPATH=. .venv/bin/python reports/bench/studies/bitwise_ab.py compare /tmp/before.npz /tmp/after.npz

Cases: the Panda (exact; lm with the ``.pt`` and its exported ``.safetensors``, the plain library's) and the
UR5 (exact); starts near a solution, uniform random and the default; through ``IK.solve``'s per-call path
one pose per call (the latency rows' settings), batches of 5, positions only; through the application
layer (``IK._reference_solve``: the extension's torch ops, or the plain library's nine-vector solves for
the exported model, gradient included) batches of 40 with 7 lazy restarts. Every numpy field of each
``IKSolution`` and its ``SolveResult`` is kept; ``compare`` says how many arrays and which differ.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from dcmik_cli.application.api import IK
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.geometry.units import pose9_to_metres
from dcmik_cli.learning.checkpoint import load_checkpoint
from pipelines.bench_anchors import ur5_arm
from pipelines.bench_ik import make_targets

CALLS = 120  # one-pose calls per case
BATCH = 40  # poses of an application-layer case
EXACT = {"method": "exact", "restarts": 3, "iterations": 200, "patience": 5, "seed": 1}
LM = {"method": "lm", "restarts": 3, "iterations": 100, "patience": 5, "seed": 1}


def arrays(prefix: str, sol: object) -> dict[str, np.ndarray]:
    out = {}
    for name in ("q", "converged", "pos_err_m", "rot_err", "xyz", "quat", "iterations"):
        out[f"{prefix}/{name}"] = np.asarray(getattr(sol, name))
    for f in dataclasses.fields(sol.result):  # type: ignore[attr-defined]
        v = getattr(sol.result, f.name)  # type: ignore[attr-defined]
        if isinstance(v, np.ndarray):
            out[f"{prefix}/result.{f.name}"] = v
    return out


def starts(arm, q_true: np.ndarray, kind: str, seed: int) -> np.ndarray | None:
    rng = np.random.default_rng(seed)
    lo, hi = arm.limits()
    if kind == "near":
        return np.clip(q_true + rng.normal(0.0, 0.05, q_true.shape), lo, hi)
    if kind == "random":
        return arm.sample_joints(len(q_true), rng)
    return None


def cases(model_pt: str) -> dict[str, np.ndarray]:
    panda = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
    model = load_checkpoint(model_pt).model
    st = Path(tempfile.mkdtemp()) / "panda.safetensors"
    subprocess.run(
        [sys.executable, "-m", "dcmik_cli.cli.app", "export", "--model", model_pt, "--out", str(st)], check=True
    )
    lms = [{**LM, "jacobian_every": 6}, {**LM, "jacobian_every": 1}]
    solvers = [  # made in turn: an IK sets torch's thread count
        ("panda-exact", lambda: IK(panda), [EXACT]),
        ("ur5-exact", lambda: IK(ur5_arm()), [EXACT]),
        ("panda-lm-pt", lambda: IK(panda, model), lms),
        ("panda-lm-st", lambda: IK.from_model(st), lms),
        ("panda-exact-2-threads", lambda: IK(panda, threads=2), [EXACT]),  # the extension's rows on 2 threads
    ]
    out: dict[str, np.ndarray] = {}
    for label, make, settings in solvers:
        ik = make()
        arm = ik.arm
        q_true, targets = make_targets(arm, CALLS, 4040)
        xyz, quat = pose9_to_metres(arm, targets.numpy())
        poses = np.concatenate([xyz, quat], axis=1)
        for s, kw in enumerate(settings):
            for kind in ("near", "random", "default"):
                q0 = starts(arm, q_true, kind, 4041)
                for i in range(CALLS):  # the per-call path, one pose
                    sol = ik.solve(poses[i], start=None if q0 is None else q0[i], **kw)
                    out.update(arrays(f"{label}/{s}/{kind}/one/{i}", sol))
                for i in range(0, 30, 5):  # batches of 5, and positions only
                    b = None if q0 is None else q0[i : i + 5]
                    out.update(arrays(f"{label}/{s}/{kind}/five/{i}", ik.solve(poses[i : i + 5], start=b, **kw)))
                    sol = ik.solve(poses[i : i + 5, :3], start=b, **kw)
                    out.update(arrays(f"{label}/{s}/{kind}/xyz/{i}", sol))
                b = None if q0 is None else q0[:BATCH]
                app = {**kw, "restarts": 7, "lazy_restarts": True}
                sol = ik._reference_solve(poses[:BATCH], start=b, **app)
                out.update(arrays(f"{label}/{s}/{kind}/app", sol))
        plans = sorted({type(p).__name__ for p in ik._plans.values()})
        assert "None" not in plans and "NoneType" not in plans, (label, plans)  # the per-call path ran
        print(label, "per-call plans:", plans)
        if label == "panda-lm-st":  # the plain library's gradient solve
            for kind in ("near", "random"):
                q0 = starts(arm, q_true, kind, 4041)
                kw = {"method": "gradient", "iterations": 100, "restarts": 3, "seed": 1, "metric_every": 1}
                sol = ik._reference_solve(poses[:BATCH], start=q0[:BATCH], **kw)
                out.update(arrays(f"{label}/gradient/{kind}/app", sol))
    return out


def compare(a_path: str, b_path: str) -> int:
    a, b = np.load(a_path), np.load(b_path)
    keys = sorted(set(a.files) | set(b.files))
    bad = [k for k in keys if k not in a.files or k not in b.files or a[k].tobytes() != b[k].tobytes()]
    bad += [k for k in keys if k not in bad and (a[k].dtype != b[k].dtype or a[k].shape != b[k].shape)]
    print(f"{len(keys)} arrays, {len(bad)} differ")
    for k in bad[:20]:
        print("  differs:", k)
    return 1 if bad else 0


if __name__ == "__main__":
    if sys.argv[1] == "write":
        data = cases(sys.argv[3])
        np.savez(sys.argv[2], **data)
        print(f"{len(data)} arrays written to {sys.argv[2]}")
    else:
        sys.exit(compare(sys.argv[2], sys.argv[3]))
