# ruff: noqa: E501 - the report's Markdown table rows and sentences read better unbroken
"""Planned poses against random ones for the geometric calibration (``reports/realarm/planning.md``).

The plant is ``make realarm``'s **geometric** Panda (:mod:`pipelines.realarm`: every origin on the path
moved by 1 mm and turned by 0.15°, seed 11), measured with its tracker noise (0.05 mm, 0.3 mrad per
axis). For each seed, three designs are measured and calibrated end to end through the command line:

- ``planned 100``: ``dcmik plan-poses --count 100 --seed S`` (default pool: 2,000 candidates), and the
  same from a pool of 20,000 (``--candidates 20000``);
- ``random 100`` and ``random 300``: uniform joint vectors within the limits (their own seed);

each measured (noise seeded per design and seed), calibrated by ``dcmik calibrate --out CAL.urdf`` (the
geometric calibration) with ``--holdout`` of 5 rows whatever the design's size (the fewest calibrate
takes), and judged on 200 random poses of the plant it never saw (noise-free): position (mm) and
rotation (mrad) error of the calibrated URDF, median and p95. The linear theory of the same fit is
shown beside: the D-optimality ``log det M`` of each design (the index plan-poses maximises) and the
predicted mean variance of the held-out poses' whitened position residual, ``mean_t tr(J_t M⁻¹ J_tᵀ)``.

Usage: ``python -m pipelines.plan_study --out-dir out/plan --report reports/realarm/planning.md --seeds 0 1 2 3 4``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipelines import realarm

HOLDOUT_ROWS = 5
BIG_POOLS = ("2000", "20000", "limits")  # the first seed's bounds; the others' on the default pool alone
TEST_POSES = 200
DESIGNS = (  # (name, rows, how)
    ("planned 100", 100, "plan"),
    ("planned 100, pool 20,000", 100, "plan-20000"),
    ("random 100", 100, "random"),
    ("random 300", 300, "random"),
)


def _cli(*args: str) -> None:
    from dcmik_cli.cli.app import main

    try:
        main(list(args))
    except SystemExit as exc:
        if exc.code:
            raise RuntimeError(f"dcmik {' '.join(args)} exited {exc.code}") from None


def _read_joints(path: Path) -> np.ndarray:
    import pyarrow.csv as pacsv

    t = pacsv.read_csv(path)
    return np.stack([t.column(n).to_numpy() for n in realarm.nominal_arm().joint_names], 1)


def _measure(plant: Any, q: np.ndarray, seed: list[int]) -> np.ndarray:
    """The plant's poses at ``q`` with realarm's tracker noise (metres, quaternion x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    pose = np.asarray(plant.measure_metres(q)).copy()
    rng = np.random.default_rng(seed)
    pose[:, :3] += rng.normal(0.0, realarm.NOISE_POS, size=(len(q), 3))
    turn = Rotation.from_rotvec(rng.normal(0.0, realarm.NOISE_ROT, size=(len(q), 3)))
    pose[:, 3:] = (turn * Rotation.from_quat(pose[:, 3:])).as_quat()
    return pose


def _errors(urdf: Path, q: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    import torch

    from dcmik_cli.geometry.arms import urdf_arm
    from dcmik_cli.geometry.units import geodesic_angle, quat_to_matrix

    arm = urdf_arm(urdf, ee_link=realarm.EE_LINK)
    with torch.no_grad():
        R, p = arm.end_effector(torch.from_numpy(q))
    pos = np.linalg.norm(p.numpy() * arm.scale - truth[:, :3], axis=1)
    diff = np.linalg.norm(R.numpy() - quat_to_matrix(truth[:, 3:]), axis=(1, 2))
    rot = geodesic_angle(diff)
    return {
        "pos_median_mm": float(np.median(pos) * 1e3),
        "pos_p95_mm": float(np.percentile(pos, 95) * 1e3),
        "rot_median_mrad": float(np.median(rot) * 1e3),
        "rot_p95_mrad": float(np.percentile(rot, 95) * 1e3),
    }


def _theory(chain: Any, q: np.ndarray, test_blocks: np.ndarray) -> dict[str, float]:
    from dcmik_cli.calibration.planning import PlanConfig, d_optimality, identification_blocks, information

    blocks = identification_blocks(chain, q, PlanConfig().calibration())
    minv = np.linalg.inv(information(blocks))
    v = np.einsum("nip,pq,niq->ni", test_blocks, minv, test_blocks)
    return {"log_det": d_optimality(blocks), "predicted_pos_var": float(v[:, :3].sum(1).mean())}


def _default_pool(chain: Any, seed: int) -> np.ndarray:
    """``(C, 6, P)``: the identification blocks of plan-poses' default pool for ``seed`` (its candidates)."""
    from dcmik_cli.calibration.planning import MIN_CANDIDATES, PlanConfig, identification_blocks

    q = realarm.nominal_arm().sample_joints(MIN_CANDIDATES, np.random.default_rng(seed))
    return identification_blocks(chain, q, PlanConfig().calibration())


def _i_optimal_ceiling(B: np.ndarray, count: int, test_blocks: np.ndarray) -> float:
    """The linear theory's value of a greedy selection from the pool ``B`` (:func:`_default_pool`) that
    minimises the predicted variance itself (I-optimality on the held-out poses, the criterion the study
    judges by) instead of the D-optimality; batched over the candidates."""
    from dcmik_cli.calibration.planning import information

    target = _target(test_blocks)
    minv, taken, eye = np.eye(B.shape[-1]), np.zeros(len(B), bool), np.eye(6)
    for _ in range(count):
        S = eye + B @ minv @ B.transpose(0, 2, 1)
        A = B @ (minv @ target @ minv) @ B.transpose(0, 2, 1)
        drop = np.where(taken, -np.inf, np.einsum("nij,nji->n", np.linalg.inv(S), A))
        c = int(np.argmax(drop))
        taken[c] = True
        U = minv @ B[c].T
        minv = minv - U @ np.linalg.inv(eye + B[c] @ U) @ U.T
    return float(np.trace(target @ np.linalg.inv(information(B[taken]))))


def _target(test_blocks: np.ndarray) -> np.ndarray:
    """``(P, P)``: the held-out poses' mean position information, ``mean_t T_tᵀ T_t`` of their position rows."""
    pos = test_blocks[:, :3]
    return np.einsum("nip,niq->pq", pos, pos) / len(pos)


def i_optimal_bound(blocks: np.ndarray, target: np.ndarray, count: int, iterations: int = 400) -> dict[str, float]:
    """A certified lower bound on the predicted variance ``tr(A M(S)⁻¹)`` of *any* design ``S`` of ``count``
    rows from the pool ``blocks (C, 6, P)`` (a row may repeat), ``A = target (P, P)``, ``M(S) = I + Σ_S J_iᵀ J_i``.

    The continuous relaxation ``φ(w) = tr(A (I + count Σ_i w_i J_iᵀ J_i)⁻¹)`` over the simplex is convex
    and takes every exact design's value at ``w = counts / count``, so its minimum bounds them all. Any
    ``w`` gives a bound by convexity (the Frank–Wolfe gap): ``φ* ≥ φ(w) + min_i g_i − g·w`` with
    ``g = ∇φ``, ``g_i = −count ‖J_i K^{1/2}‖²``, ``K = M⁻¹ A M⁻¹``. The weights are improved by the
    multiplicative update ``w_i ← w_i d_i / Σ w d`` (``d = −g / count``), and the best bound seen is kept.
    Returns ``{"bound", "relaxed"}``: the bound and the relaxation's value at the last weights (a
    design measure no exact design beats by more than their gap)."""
    C, _, P = blocks.shape
    assert target.shape == (P, P), (target.shape, P)
    w, eye, bound, phi = np.full(C, 1.0 / C), np.eye(P), -np.inf, np.inf
    rows = blocks.reshape(C * 6, P)
    for _ in range(iterations):
        weighted = rows * np.repeat(np.sqrt(w), 6)[:, None]
        Minv = np.linalg.inv(eye + count * (weighted.T @ weighted))
        phi = float(np.trace(target @ Minv))
        d = ((rows @ (Minv @ target @ Minv)) * rows).sum(1).reshape(C, 6).sum(1)
        bound = max(bound, phi - count * (d.max() - d @ w))
        w = w * d / (w @ d)
    return {"bound": float(bound), "relaxed": phi}


def _bounds(
    chain: Any, seed: int, count: int, test_blocks: np.ndarray, pools: tuple[str, ...], default: np.ndarray
) -> dict[str, float]:
    """:func:`i_optimal_bound` of ``count`` poses on each pool named in ``pools``: ``"2000"`` (plan-poses'
    default pool for ``seed``, its blocks ``default``: :func:`_default_pool`), ``"20000"`` (uniform) and
    ``"limits"`` (20,000 joint vectors with each joint at its lower or upper limit with probability 0.35
    each, else uniform, and 5,000 uniform: a pool that reaches the corners a uniform draw rarely visits)."""
    from dcmik_cli.calibration.planning import PlanConfig, identification_blocks

    arm = realarm.nominal_arm()
    rng = np.random.default_rng([31, seed])
    out: dict[str, float] = {}
    for name in pools:
        if name == "2000":
            out[name] = i_optimal_bound(default, _target(test_blocks), count)["bound"]
            continue
        if name == "20000":
            q = arm.sample_joints(20_000, rng)
        else:
            lo, hi = np.asarray(arm.lower), np.asarray(arm.upper)
            q = lo + rng.random((20_000, arm.dof)) * (hi - lo)
            at = rng.random(q.shape)
            q = np.concatenate([np.where(at < 0.35, lo, np.where(at > 0.65, hi, q)), arm.sample_joints(5_000, rng)])
        blocks = identification_blocks(chain, q, PlanConfig().calibration())
        out[name] = i_optimal_bound(blocks, _target(test_blocks), count)["bound"]
    return out


def run(folder: Path, seeds: list[int]) -> dict[str, Any]:
    from dcmik_cli.calibration.calibrate import calibration_chain
    from dcmik_cli.calibration.planning import PlanConfig, identification_blocks
    from dcmik_cli.geometry.arms import resolve_urdf_path

    folder.mkdir(parents=True, exist_ok=True)
    real = folder / "real.urdf"
    info = realarm.perturb(real)
    plant_json = folder / "plant.json"
    plant_json.write_text(json.dumps(realarm.plant_spec("geometric", real), indent=1) + "\n")
    arm = realarm.nominal_arm()
    chain = calibration_chain(resolve_urdf_path(realarm.NOMINAL).read_text(), realarm.EE_LINK, None, realarm.NOMINAL)
    rows: list[dict[str, Any]] = []
    ceilings: dict[int, float] = {}
    bounds: dict[int, dict[str, float]] = {}
    with realarm.open_plant(plant_json) as plant:
        for seed in seeds:
            out = folder / f"seed{seed}"
            out.mkdir(exist_ok=True)
            q_test = arm.sample_joints(TEST_POSES, np.random.default_rng([1000, seed]))
            truth = np.asarray(plant.measure_metres(q_test))
            test_blocks = identification_blocks(chain, q_test, PlanConfig().calibration())
            pool = _default_pool(chain, seed)  # the greedy ceiling's and the first bound's candidates
            ceilings[seed] = _i_optimal_ceiling(pool, 100, test_blocks)
            pools = BIG_POOLS if seed == seeds[0] else ("2000",)
            bounds[seed] = _bounds(chain, seed, 100, test_blocks, pools, pool)
            print(json.dumps({"seed": seed, "i_optimal_pred_var": ceilings[seed], "bounds": bounds[seed]}), flush=True)
            for d, (name, n, how) in enumerate(DESIGNS):
                stem = name.replace(" ", "-").replace(",", "")
                t0 = time.perf_counter()
                if how.startswith("plan"):
                    joints = out / f"{stem}-joints.csv"
                    extra = ["--candidates", how.split("-")[1]] if "-" in how else []
                    if not joints.is_file():
                        _cli(
                            "plan-poses",
                            "--urdf",
                            realarm.NOMINAL,
                            "--ee-link",
                            realarm.EE_LINK,
                            "--count",
                            str(n),
                            "--seed",
                            str(seed),
                            *extra,
                            "--out",
                            str(joints),
                        )
                    q = _read_joints(joints)
                else:
                    q = arm.sample_joints(n, np.random.default_rng([7, seed, n]))
                plan_s = time.perf_counter() - t0
                pose = _measure(plant, q, [realarm.NOISE_SEED, seed, d])
                meas = out / f"{stem}-measurements.csv"
                realarm._write_poses(meas, q, pose)
                cal = out / f"{stem}-cal.urdf"
                report = out / f"{stem}-cal.json"
                holdout = HOLDOUT_ROWS / n
                _cli(
                    "calibrate",
                    "--urdf",
                    realarm.NOMINAL,
                    "--ee-link",
                    realarm.EE_LINK,
                    "--measurements",
                    str(meas),
                    "--holdout",
                    repr(holdout),
                    "--out",
                    str(cal),
                    "--report",
                    str(report),
                )
                row = {
                    "seed": seed,
                    "design": name,
                    "rows": n,
                    "fitted": json.loads(report.read_text())["fit_rows"],
                    "plan_seconds": plan_s,
                }
                row.update(_errors(cal, q_test, truth))
                row.update(_theory(chain, q, test_blocks))
                rows.append(row)
                print(json.dumps(row), flush=True)
    nominal = _errors(resolve_urdf_path(realarm.NOMINAL), q_test, truth)
    return {
        "rows": rows,
        "seeds": seeds,
        "perturbation": info,
        "nominal_last_seed": nominal,
        "i_optimal_pred_var": ceilings,
        "i_optimal_bound": bounds,
    }


def _mean(rows: list[dict[str, Any]], design: str, key: str) -> float:
    return float(np.mean([r[key] for r in rows if r["design"] == design]))


def write_report(results: dict[str, Any], path: Path, command: str) -> None:
    rows, seeds = results["rows"], results["seeds"]
    lines = [
        "# Planned poses vs random ones for the geometric calibration (`dcmik plan-poses`)",
        "",
        f"Generated by `{command}` on {time.strftime('%Y-%m-%d %H:%M')} ({platform.machine()}, 2 CPU cores shared with other "
        "engineers' jobs). Plant: `make realarm`'s **geometric** Panda (`franka_panda/panda.urdf`, `panda_hand`; every origin on the "
        f"path moved by {realarm.SHIFT_M * 1e3:g} mm and turned by {realarm.TURN_DEG:g}°, seed {realarm.PERTURB_SEED}), tracker noise "
        f"σ {realarm.NOISE_POS * 1e3:g} mm and {realarm.NOISE_ROT * 1e3:g} mrad per axis. Each design is measured with noise, calibrated by "
        f"`dcmik calibrate --out CAL.urdf` (geometric; `--holdout` of {HOLDOUT_ROWS} rows for every design) and judged on {TEST_POSES} "
        "random poses of the plant it never saw (noise-free). `planned 100`: `dcmik plan-poses --count 100 --seed S` (default pool "
        "2,000); `random N`: uniform joint vectors within the limits. Theory: `log det M` is the D-optimality plan-poses maximises; "
        "`pred. var` the linearised fit's mean predicted variance of a held-out pose's whitened position residual (units of σ², "
        "smaller is better; the error scales as its square root).",
        "",
        "## Mean over seeds " + ", ".join(str(s) for s in seeds),
        "",
        "| design | pos err median (mm) | pos err p95 (mm) | rot err median (mrad) | rot err p95 (mrad) | log det M | pred. var |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, _n, _how in DESIGNS:
        cells = [
            _mean(rows, name, k)
            for k in ("pos_median_mm", "pos_p95_mm", "rot_median_mrad", "rot_p95_mrad", "log_det", "predicted_pos_var")
        ]
        lines.append(
            f"| {name} | " + " | ".join(f"{c:.4f}" if i < 4 else f"{c:.4g}" for i, c in enumerate(cells)) + " |"
        )
    nominal = results["nominal_last_seed"]
    lines += [
        "",
        f"The nominal URDF on the last seed's held-out poses: {nominal['pos_median_mm']:.3f} mm median, {nominal['pos_p95_mm']:.3f} mm p95, "
        f"{nominal['rot_median_mrad']:.3f} mrad median.",
        "",
        "## Per seed",
        "",
        "| seed | design | rows fitted | pos err median / p95 (mm) | rot err median / p95 (mrad) | log det M | pred. var | plan s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['design']} | {r['fitted']} | {r['pos_median_mm']:.4f} / {r['pos_p95_mm']:.4f} | "
            f"{r['rot_median_mrad']:.4f} / {r['rot_p95_mrad']:.4f} | {r['log_det']:.1f} | {r['predicted_pos_var']:.4g} | "
            f"{r['plan_seconds']:.1f} |"
        )
    p_med, r_med = _mean(rows, "planned 100", "pos_median_mm"), _mean(rows, "random 300", "pos_median_mm")
    p_p95, r_p95 = _mean(rows, "planned 100", "pos_p95_mm"), _mean(rows, "random 300", "pos_p95_mm")
    met = p_med <= r_med and p_p95 <= r_p95
    lines += [
        "",
        "## Goal",
        "",
        f"100 planned poses calibrate the geometry at least as well as 300 random ones: **{'met' if met else 'missed'}** — "
        f"held-out position error {p_med:.4f} / {p_p95:.4f} mm (median / p95, mean over seeds) planned vs {r_med:.4f} / {r_p95:.4f} mm "
        f"from 300 random and {_mean(rows, 'random 100', 'pos_median_mm'):.4f} / {_mean(rows, 'random 100', 'pos_p95_mm'):.4f} mm from 100 random.",
        "",
    ]
    ceiling = float(np.mean(list(results["i_optimal_pred_var"].values())))
    bounds = {str(k): v for k, v in results["i_optimal_bound"].items()}
    default_bound = float(np.mean([b["2000"] for b in bounds.values()]))
    first = bounds[str(seeds[0])]
    r300 = _mean(rows, "random 300", "predicted_pos_var")
    lines += [
        "Why: under the linearised fit the held-out error is the square root of the predicted variance, and that of the 100 planned "
        f"poses ({_mean(rows, 'planned 100', 'predicted_pos_var'):.4g} σ²) is {1 - _mean(rows, 'planned 100', 'predicted_pos_var') / _mean(rows, 'random 100', 'predicted_pos_var'):.0%} below "
        f"100 random poses' ({_mean(rows, 'random 100', 'predicted_pos_var'):.4g}) but about three times 300 random poses' "
        f"({r300:.4g}). A greedy selection of 100 poses from the same default pool that minimises "
        f"this very predicted variance (I-optimality on the held-out poses, not what plan-poses maximises) reaches {ceiling:.4g} σ² "
        "(mean over the seeds).",
        "",
        "No design of 100 poses can do better than a bound that this study certifies: the predicted variance of any 100 poses "
        "from a pool (repeats allowed) is at least the minimum of its convex relaxation over design weights, and every set of "
        "weights gives a lower bound on that minimum by convexity (the Frank–Wolfe gap; `pipelines.plan_study.i_optimal_bound`, "
        "checked against every design of a small pool in `tests/test_plan_bound.py`). "
        f"On plan-poses' default pool the bound is {default_bound:.4f} σ² (mean over the seeds); on seed {seeds[0]}'s held-out poses it is "
        f"{first['2000']:.4g} on the default pool, {first.get('20000', float('nan')):.4g} on 20,000 uniform poses and "
        f"{first.get('limits', float('nan')):.4g} on 20,000 poses with joints pushed to their limits (and 5,000 uniform). "
        f"300 random poses reach {r300:.4g}: {min(min(b.values()) for b in bounds.values()) / r300:.1f} times below the lowest bound, "
        f"so 100 poses, however chosen, have a predicted position error about {np.sqrt(min(min(b.values()) for b in bounds.values()) / r300):.2f} "
        "times that of 300 random ones on this arm. The goal cannot be met by planning: a pose of the Panda carries about as much "
        f"information as any other (seed {seeds[0]}'s bound moves by {(max(first.values()) - min(first.values())) / min(first.values()):.1%} "
        "between the default pool, 20,000 candidates and the joint limits), "
        "and 300 measurements are three times the information.",
        "",
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    path.with_suffix(".json").write_text(json.dumps(results, indent=1) + "\n")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipelines.plan_study")
    ap.add_argument("--out-dir", type=Path, default=Path("out/plan"))
    ap.add_argument("--report", type=Path, default=Path("reports/realarm/planning.md"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    a = ap.parse_args(argv)
    command = "python -m pipelines.plan_study --seeds " + " ".join(str(s) for s in a.seeds)
    write_report(run(a.out_dir, a.seeds), a.report, command)


if __name__ == "__main__":
    main()
