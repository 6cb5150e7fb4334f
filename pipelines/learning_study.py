"""Calibrate, then learn the rest: the open-loop error against the poses measured (``reports/realarm/learning.md``).

Two "real" Pandas (``--plant PLANT.json`` of :mod:`dcmik_cli.solving.plants.joint_errors`), both with
tracker noise σ 0.05 mm / 0.3 mrad per axis (:mod:`pipelines.realarm`'s):

- ``all``: ``make realarm``'s plant — origin errors 1 mm / 0.15° (seed 11), transmission harmonics 1-3
  of each joint's own angle (0.05-0.2° per joint), compliance 1e-4 rad/N·m under the links' gravity torque;
- ``payload``: another geometric twin (seed :data:`B_PERTURB_SEED`), own harmonics 1-3 as above, a
  **coupled** transmission (each joint 2-7 turned by the first harmonic of its lower neighbour's angle,
  0.03-0.1°), a **per-joint** compliance (0.5-2 × 1e-4 rad/N·m), a **tip payload** of
  :data:`PAYLOAD_KG` kg off the hand's axis, and two terms outside the calibration's model (left to the
  residual): a 4th harmonic of joints 2 and 4 and a 2nd harmonic of joint 2's angle in joint 4.

For every plant, design (``planned``: ``dcmik plan-poses --count N --seed 0``; ``random``: uniform joint
vectors) and size N: measure on the plant with noise, ``dcmik calibrate --out geo.urdf`` (geometric
only), ``dcmik calibrate --out cal.json`` (geometry + joint terms), ``dcmik gen-data --measurements``
and ``dcmik train --prior cal.json`` (the residual DCM, default settings); each judged **open loop** on
:data:`TEST_POSES` random joint vectors of the plant that no fit saw: the model's (or calibrated
arm's) pose against the plant's noise-free pose at the same joints, position (mm) and rotation (mrad).

The logged moves (``moves``): planned 100 fitted; then twice, a batch of :data:`MOVE_TARGETS` targets
solved on the plant by ``dcmik solve --urdf cal.json --method exact --plant PLANT.json
--measurements-out moves.csv`` (model-first, 0.1 mm / 1 mrad), tracker noise added to the logged poses
(the simulated plant is noise-free), and ``calibrate`` / ``gen-data`` / ``train --prior`` refitted on
every file so far.

Usage: ``python -m pipelines.learning_study cells --plant all --sizes 50 100 300 1000 --designs planned random``;
``... moves --plant all``; ``... floor --plant payload --design random --rows 1000`` (the same joints measured
without noise); ``... report --out reports/realarm/learning.md`` (``make realarm-learning``). The
shrinkage sweep (``learning.md``, "Shrinkage"): ``cells ... --residual-shrink K ...`` retrains each cell's
residual with every K on the same measurements and prior (``W/shrink-K/``); ``synthetic --sizes N ...
--residual-shrink K ...``: the nominal Panda as its own plant (``none``: the prior is the truth;
``harmonics``: two harmonics of every joint's angle, a residual to learn), tracker noise as above.
Every step is a file under ``--out-dir`` (default ``out/learn``); a rerun skips what is done.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipelines import realarm
from pipelines.plan_study import _cli, _measure, _read_joints

TEST_POSES = 200
TEST_SEED = 2000
PLAN_SEED = 0
RANDOM_SEED = 7
MOVE_TARGETS = 200
MOVE_ROUNDS = 2
MOVE_START = 100  # planned poses before the first logged batch
B_PERTURB_SEED, B_SEED = 21, 22
PAYLOAD_KG, PAYLOAD_CENTRE = 2.0, (0.02, -0.01, 0.08)
B_COMPLIANCE = (0.5e-4, 2e-4)
B_COUPLED_DEG = (0.03, 0.1)
B_OUTSIDE_DEG = 0.02  # amplitude of each term the calibration cannot express
PLANTS = ("all", "payload")
DESIGNS = ("planned", "random")


def payload_spec(real: Path, seed: int = B_SEED) -> dict[str, Any]:
    """The second plant (see the module docstring) on the geometric twin ``real``."""
    spec = realarm.plant_spec("transmission", real, seed=seed)
    spec["urdf"] = str(real.resolve())
    spec["ee_link"] = realarm.EE_LINK
    spec["note"] = "learning study plant 'payload'"
    names = realarm.nominal_arm().joint_names
    rng = np.random.default_rng([seed, 1])
    coupled: dict[str, list[list[Any]]] = {}
    for lower, name in itertools.pairwise(names):
        amp = np.deg2rad(rng.uniform(*B_COUPLED_DEG))
        coupled[name] = [[lower, 1, float(amp), float(rng.uniform(0, 2 * np.pi))]]
    outside = np.deg2rad(B_OUTSIDE_DEG)
    coupled[names[3]].append([names[1], 2, float(outside), float(rng.uniform(0, 2 * np.pi))])
    for j in (1, 3):
        spec["transmission"][names[j]].append([4, float(outside), float(rng.uniform(0, 2 * np.pi))])
    spec["coupled"] = coupled
    spec["compliance"] = {n: float(rng.uniform(*B_COMPLIANCE)) for n in names}
    spec["payload"] = {"mass": PAYLOAD_KG, "centre": list(PAYLOAD_CENTRE)}
    return spec


def plant_file(folder: Path, plant: str) -> Path:
    """``folder/PLANT/plant.json`` (written once, with its geometric twin)."""
    out = folder / plant / "plant.json"
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    real = out.parent / "real.urdf"
    info = realarm.perturb(real, seed=realarm.PERTURB_SEED if plant == "all" else B_PERTURB_SEED)
    (out.parent / "perturbation.json").write_text(json.dumps(info, indent=1) + "\n")
    spec = realarm.plant_spec("all", real) if plant == "all" else payload_spec(real)
    out.write_text(json.dumps(spec, indent=1) + "\n")
    return out


def test_set(folder: Path, plant: str) -> tuple[np.ndarray, np.ndarray]:
    """The held-out joints and the plant's noise-free poses there (the same for every row of a plant)."""
    q = realarm.nominal_arm().sample_joints(TEST_POSES, np.random.default_rng([TEST_SEED, PLANTS.index(plant)]))
    with realarm.open_plant(plant_file(folder, plant)) as p:
        return q, np.asarray(p.measure_metres(q))


def errors(model: str | Path, q: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Open loop: the pose of ``model`` (a URDF, a calibrated ``.json`` or a ``.pt``) at ``q`` against ``truth``."""
    from dcmik_cli.application.api import IK
    from dcmik_cli.geometry.units import geodesic_angle, quat_to_matrix

    m = str(model)
    ik = IK.from_model(m) if m.endswith(".pt") else IK.from_urdf(m, ee_link=realarm.EE_LINK)
    xyz, quat = ik.fk(q)
    pos = np.linalg.norm(xyz - truth[:, :3], axis=1) * 1e3
    diff = np.linalg.norm(quat_to_matrix(quat) - quat_to_matrix(truth[:, 3:]), axis=(1, 2))
    rot = 1e3 * geodesic_angle(diff)
    out = {}
    for name, v in (("pos", pos), ("rot", rot)):
        out[f"{name}_median"] = float(np.median(v))
        out[f"{name}_p95"] = float(np.percentile(v, 95))
        out[f"{name}_max"] = float(v.max())
    return out


def _timed(*args: str) -> float:
    t0 = time.perf_counter()
    _cli(*args)
    return time.perf_counter() - t0


def planned_joints(folder: Path, n: int) -> np.ndarray:
    """``dcmik plan-poses --count n --seed 0`` (planned once on the nominal URDF, shared by the plants)."""
    path = folder / "plans" / f"planned-{n}.csv"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        part = path.with_name(f"planning-{n}-{os.getpid()}.csv")  # renamed when whole: the plants' runs share it
        seconds = _timed(
            "plan-poses",
            "--urdf",
            realarm.NOMINAL,
            "--ee-link",
            realarm.EE_LINK,
            "--count",
            str(n),
            "--seed",
            str(PLAN_SEED),
            "--out",
            str(part),
        )
        path.with_suffix(".json").write_text(json.dumps({"seconds": seconds}) + "\n")
        part.replace(path)
    return _read_joints(path)


def calibrate(measurements: list[Path], out: Path) -> tuple[float, dict[str, Any]]:
    """``dcmik calibrate`` of the files to ``out`` (its report beside it); seconds and the report."""
    report = out.with_name(out.stem + "-report.json")
    files = [a for m in measurements for a in ("--measurements", str(m))]
    seconds = _timed(
        "calibrate",
        "--urdf",
        realarm.NOMINAL,
        "--ee-link",
        realarm.EE_LINK,
        *files,
        "--out",
        str(out),
        "--report",
        str(report),
    )
    return seconds, json.loads(report.read_text())


def train(
    measurements: list[Path], prior: Path, out: Path, shrink: float | None = None
) -> tuple[float, dict[str, Any]]:
    """``dcmik gen-data --measurements`` (every file) and ``dcmik train --prior`` with the defaults (or
    ``--residual-shrink shrink``)."""
    import torch

    data = out.with_suffix(".parquet")
    _cli("gen-data", *[a for m in measurements for a in ("--measurements", str(m))], "--out", str(data))
    extra = [] if shrink is None else ["--residual-shrink", repr(shrink)]
    if prior.suffix == ".urdf":  # a URDF prior names its hand (the synthetic runs' nominal Panda)
        extra += ["--prior-ee-link", realarm.EE_LINK]
    seconds = _timed("train", "--data", str(data), "--prior", str(prior), *extra, "--out", str(out))
    ck = torch.load(out, map_location="cpu", weights_only=True)
    stop = (ck.get("train_config") or {}).get("early_stopping") or {}
    shrinkage = (ck.get("train_config") or {}).get("shrinkage")
    return seconds, {"best_epoch": stop.get("best_epoch"), "epochs_run": stop.get("epochs_run"), "shrinkage": shrinkage}


def fit_all(measurements: list[Path], where: Path) -> dict[str, Any]:
    """Geometric and physical calibration and the residual of ``measurements``, into folder ``where``; a
    calibration that ``calibrate`` refuses is recorded as refused (its message in the log), and the
    residual then not trained."""
    out: dict[str, Any] = {"refused": []}
    for name, file in (("geometric", "geo.urdf"), ("calibrate", "cal.json")):
        try:
            out[f"seconds_{name}"], report = calibrate(measurements, where / file)
        except RuntimeError:
            out["refused"].append(name)
            out[f"seconds_{name}"], report = None, {}
    out.update({k: report.get(k) for k in ("terms_kept", "identifiable", "stages")})
    if "calibrate" not in out["refused"]:
        out["seconds_train"], stop = train(measurements, where / "cal.json", where / "residual.pt")
        out.update(stop)
    return out


def judge(where: Path, q: np.ndarray, truth: np.ndarray) -> dict[str, dict[str, float] | None]:
    models = {"geometric": where / "geo.urdf", "joint terms": where / "cal.json", "residual": where / "residual.pt"}
    out: dict[str, dict[str, float] | None] = {"nominal": errors(realarm.NOMINAL, q, truth)}
    out.update({k: errors(m, q, truth) if m.is_file() else None for k, m in models.items()})
    return out


def cell(folder: Path, plant: str, design: str, n: int) -> dict[str, Any]:
    """One plant, design and size: measured, fitted and judged (cached in its folder's ``row.json``)."""
    where = folder / plant / f"{design}-{n}"
    done = where / "row.json"
    if done.is_file():
        return json.loads(done.read_text())
    where.mkdir(parents=True, exist_ok=True)
    if design == "planned":
        q = planned_joints(folder, n)
    else:
        q = realarm.nominal_arm().sample_joints(n, np.random.default_rng([RANDOM_SEED, PLANTS.index(plant), n]))
    with realarm.open_plant(plant_file(folder, plant)) as p:
        pose = _measure(p, q, [realarm.NOISE_SEED, PLANTS.index(plant), DESIGNS.index(design), n])
    meas = where / "measurements.csv"
    realarm._write_poses(meas, q, pose)
    row: dict[str, Any] = {"plant": plant, "design": design, "rows": n, **fit_all([meas], where)}
    row["errors"] = judge(where, *test_set(folder, plant))
    done.write_text(json.dumps(row, indent=1) + "\n")
    return row


def shrunk_cell(folder: Path, plant: str, design: str, n: int, shrink: float) -> dict[str, Any]:
    """The cell's residual trained again with ``--residual-shrink shrink`` on the same measurements and
    prior (``PLANT/DESIGN-N/shrink-K/row.json``), judged as the cell's: the sweep that chose the default K."""
    base = cell(folder, plant, design, n)
    where = folder / plant / f"{design}-{n}" / f"shrink-{shrink:g}"
    done = where / "row.json"
    if done.is_file():
        return json.loads(done.read_text())
    where.mkdir(parents=True, exist_ok=True)
    row: dict[str, Any] = {"plant": plant, "design": design, "rows": n, "residual_shrink": shrink}
    meas, prior = where.parent / "measurements.csv", where.parent / "cal.json"
    row["seconds_train"], stop = train([meas], prior, where / "residual.pt", shrink)
    row.update(stop)
    q, truth = test_set(folder, plant)
    row["errors"] = {"joint terms": base["errors"]["joint terms"], "residual": errors(where / "residual.pt", q, truth)}
    done.write_text(json.dumps(row, indent=1) + "\n")
    return row


class _Twin:
    """The nominal Panda as its own plant: exact (``residual`` ``none``, the prior is the truth) or its joints
    turned by two harmonics of their own angles (``harmonics``: 3 and 2 mrad, a residual the DCM can learn)."""

    def __init__(self, residual: str) -> None:
        self.arm, self.residual = realarm.nominal_arm(), residual

    def measure_metres(self, q: np.ndarray) -> np.ndarray:
        import torch

        from dcmik_cli.geometry.units import matrix_to_quat

        if self.residual == "harmonics":
            q = q + 0.003 * np.sin(2 * q) + 0.002 * np.cos(3 * q + 0.5)
        with torch.no_grad():
            R, p = self.arm.end_effector(torch.from_numpy(q))
        return np.concatenate([p.numpy() * self.arm.scale, matrix_to_quat(R.numpy())], 1)


def synthetic(folder: Path, residual: str, n: int, shrink: float) -> dict[str, Any]:
    """``n`` noisy poses of :class:`_Twin` (``residual``), ``train --prior`` the nominal URDF with
    ``--residual-shrink shrink``, judged open loop on :data:`TEST_POSES` noise-free poses, with the largest
    correction ``max |Δp|`` (mm) the model adds to its prior there (``synthetic/RESIDUAL-N/shrink-K/row.json``)."""
    where = folder / "synthetic" / f"{residual}-{n}"
    done = where / f"shrink-{shrink:g}" / "row.json"
    if done.is_file():
        return json.loads(done.read_text())
    twin, meas = _Twin(residual), where / "measurements.csv"
    if not meas.is_file():
        q = twin.arm.sample_joints(n, np.random.default_rng([RANDOM_SEED, 9, n]))
        realarm._write_poses(meas, q, _measure(twin, q, [realarm.NOISE_SEED, 9, n]))
    done.parent.mkdir(parents=True, exist_ok=True)
    model = done.parent / "residual.pt"
    row: dict[str, Any] = {"residual": residual, "rows": n, "residual_shrink": shrink}
    row["seconds_train"], stop = train([meas], Path(realarm.NOMINAL), model, shrink)
    row.update(stop)
    q = twin.arm.sample_joints(TEST_POSES, np.random.default_rng([TEST_SEED, 9]))
    truth = twin.measure_metres(q)
    row["errors"] = {"prior": errors(realarm.NOMINAL, q, truth), "residual": errors(model, q, truth)}
    from dcmik_cli.application.api import IK

    dp = IK.from_model(str(model)).fk(q)[0] - IK.from_urdf(realarm.NOMINAL, ee_link=realarm.EE_LINK).fk(q)[0]
    row["max_correction_mm"] = float(np.linalg.norm(dp, axis=1).max() * 1e3)
    done.write_text(json.dumps(row, indent=1) + "\n")
    return row


def _noisy_copy(raw: Path, out: Path, seed: list[int]) -> int:
    """The moves ``solve --measurements-out`` logged, with the tracker's noise added; rows written."""
    import pyarrow.csv as pacsv
    from scipy.spatial.transform import Rotation

    t = pacsv.read_csv(raw)
    names = realarm.nominal_arm().joint_names
    q = np.stack([t.column(n).to_numpy() for n in names], 1)
    pose = np.stack([t.column(c).to_numpy() for c in ("x", "y", "z", "qx", "qy", "qz", "qw")], 1)
    rng = np.random.default_rng(seed)
    pose[:, :3] += rng.normal(0.0, realarm.NOISE_POS, size=(len(q), 3))
    pose[:, 3:] = (
        Rotation.from_rotvec(rng.normal(0.0, realarm.NOISE_ROT, size=(len(q), 3))) * Rotation.from_quat(pose[:, 3:])
    ).as_quat()
    realarm._write_poses(out, q, pose)
    return len(q)


def moves(folder: Path, plant: str) -> list[dict[str, Any]]:
    """Item 4: planned :data:`MOVE_START`, then :data:`MOVE_ROUNDS` batches of logged moves, refitted on all."""
    base = folder / plant / "moves"
    plant_json = plant_file(folder, plant)
    q_test, truth = test_set(folder, plant)
    stages: list[dict[str, Any]] = []
    start = cell(folder, plant, "planned", MOVE_START)
    files = [folder / plant / f"planned-{MOVE_START}" / "measurements.csv"]
    prior = folder / plant / f"planned-{MOVE_START}"
    stages.append({"stage": 0, "files": [str(f) for f in files], "rows": MOVE_START, **start})
    for k in range(1, MOVE_ROUNDS + 1):
        where = base / f"round{k}"
        done = where / "row.json"
        logged = where / "moves.csv"
        if done.is_file():
            row = json.loads(done.read_text())
        else:
            where.mkdir(parents=True, exist_ok=True)
            targets = where / "targets.csv"
            q = realarm.nominal_arm().sample_joints(MOVE_TARGETS, np.random.default_rng([5000, PLANTS.index(plant), k]))
            with realarm.open_plant(plant_json) as p:
                realarm._write_poses(targets, None, np.asarray(p.measure_metres(q)))
            raw = where / "moves-raw.csv"
            raw.unlink(missing_ok=True)
            t0 = time.perf_counter()
            _cli(
                "solve",
                "--urdf",
                str(prior / "cal.json"),
                "--ee-link",
                realarm.EE_LINK,
                "--method",
                "exact",
                "--targets",
                str(targets),
                "--plant",
                str(plant_json),
                "--plant-ee-link",
                realarm.EE_LINK,
                "--pos-tol-m",
                "1e-4",
                "--rot-tol",
                "1e-3",
                "--measurements-out",
                str(raw),
                "--out",
                str(where / "solve.parquet"),
            )
            solve_s = time.perf_counter() - t0
            added = _noisy_copy(raw, logged, [realarm.NOISE_SEED, PLANTS.index(plant), 100 + k])
            fit = fit_all([*files, logged], where)
            row = {"stage": k, "files": [str(f) for f in [*files, logged]], "logged": added, "seconds_solve": solve_s}
            row["rows"] = stages[-1]["rows"] + added
            row.update(fit)
            row["errors"] = judge(where, q_test, truth)
            done.write_text(json.dumps(row, indent=1) + "\n")
        files.append(logged)
        prior = where
        stages.append(row)
        print(json.dumps({"plant": plant, "stage": k, "rows": row["rows"]}), flush=True)
    (base / "stages.json").write_text(json.dumps(stages, indent=1) + "\n")
    return stages


def floor(folder: Path, plant: str, design: str, n: int) -> dict[str, Any]:
    """The cell's joints measured without noise, calibrated and learned with the same commands: what is left
    is the models' own error (terms the calibration cannot express, a residual short of data), not the
    tracker's (``PLANT/DESIGN-N/noise-free/row.json``)."""
    where = folder / plant / f"{design}-{n}" / "noise-free"
    done = where / "row.json"
    if done.is_file():
        return json.loads(done.read_text())
    cell(folder, plant, design, n)
    where.mkdir(parents=True, exist_ok=True)
    q = _read_joints(where.parent / "measurements.csv")
    with realarm.open_plant(plant_file(folder, plant)) as p:
        realarm._write_poses(where / "measurements.csv", q, np.asarray(p.measure_metres(q)))
    row: dict[str, Any] = {"plant": plant, "design": design, "rows": n, "noise": False}
    row.update(fit_all([where / "measurements.csv"], where))
    row["errors"] = judge(where, *test_set(folder, plant))
    done.write_text(json.dumps(row, indent=1) + "\n")
    return row


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipelines.learning_study")
    ap.add_argument("--out-dir", type=Path, default=Path("out/learn"))
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("cells")
    p.add_argument("--plant", choices=PLANTS, required=True)
    p.add_argument("--sizes", type=int, nargs="+", required=True)
    p.add_argument("--designs", choices=DESIGNS, nargs="+", default=list(DESIGNS))
    p.add_argument("--residual-shrink", type=float, nargs="+", help="retrain each cell's residual with these K")
    p = sub.add_parser("synthetic")
    p.add_argument("--residual", choices=("none", "harmonics"), nargs="+", default=["none", "harmonics"])
    p.add_argument("--sizes", type=int, nargs="+", required=True)
    p.add_argument("--residual-shrink", type=float, nargs="+", required=True)
    p = sub.add_parser("moves")
    p.add_argument("--plant", choices=PLANTS, required=True)
    p = sub.add_parser("floor")
    p.add_argument("--plant", choices=PLANTS, required=True)
    p.add_argument("--design", choices=DESIGNS, default="random")
    p.add_argument("--rows", type=int, default=1000)
    p = sub.add_parser("report")
    p.add_argument("--out", type=Path, default=Path("reports/realarm/learning.md"))
    p.add_argument("--command", default="make realarm-learning")
    p.add_argument("--note", default="", help="a sentence on how this run was made, after the header")
    a = ap.parse_args(argv)
    if a.cmd == "cells":
        for n in a.sizes:
            for design in a.designs:
                for k in a.residual_shrink or [None]:
                    row = (
                        cell(a.out_dir, a.plant, design, n)
                        if k is None
                        else shrunk_cell(a.out_dir, a.plant, design, n, k)
                    )
                    brief = {key: row[key] for key in ("plant", "design", "rows")} | {
                        "K": k,
                        "best_epoch": row.get("best_epoch"),
                    }
                    print(json.dumps(brief | (row["errors"]["residual"] or {"refused": row["refused"]})), flush=True)
    elif a.cmd == "synthetic":
        for residual, n, k in itertools.product(a.residual, a.sizes, a.residual_shrink):
            row = synthetic(a.out_dir, residual, n, k)
            brief = {
                key: row[key] for key in ("residual", "rows", "residual_shrink", "best_epoch", "max_correction_mm")
            }
            print(
                json.dumps(
                    brief
                    | {f"prior_{key}": v for key, v in row["errors"]["prior"].items() if "median" in key}
                    | row["errors"]["residual"]
                ),
                flush=True,
            )
    elif a.cmd == "moves":
        moves(a.out_dir, a.plant)
    elif a.cmd == "floor":
        floor(a.out_dir, a.plant, a.design, a.rows)
    else:
        from pipelines.learning_report import write_report

        write_report(a.out_dir, a.out, a.command, a.note)


if __name__ == "__main__":
    main()
