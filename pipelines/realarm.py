# ruff: noqa: E501 - the report's Markdown table rows and sentences read better unbroken
"""``make realarm`` helpers: arms that differ from their URDF, and which method wins.

The nominal arm is PyBullet's Franka Panda (``panda_hand``). The *plants* (the real arms, each a
``--plant PLANT.json`` of :mod:`dcmik_cli.solving.plants.joint_errors`) are

- ``geometric``: every joint origin on the path moved by ``SHIFT_M`` (1 mm) and turned by ``TURN_DEG``
  (0.15°) about random directions (``real.urdf``, seed ``PERTURB_SEED``) — what a URDF can express;
- ``transmission``: the nominal URDF, each joint's angle the commanded one plus harmonics 1-3 of it,
  ``TRANSMISSION_DEG`` (0.05-0.2°) in all per joint;
- ``compliance``: the nominal URDF, each joint giving way by ``COMPLIANCE`` (1e-4 rad/N·m) times its
  gravity torque (PyBullet's inverse dynamics at rest);
- ``all``: transmission and compliance on top of the geometric error.

The user has the nominal URDF and ``N`` measurements (the budget) of the plant with tracker noise
(``NOISE_POS`` 0.05 mm per axis, ``NOISE_ROT`` 0.3 mrad per axis). Every row of the report is judged
on the plant (noise-free) in metres.

Subcommands (``python -m pipelines.realarm SUB ...``):

- ``perturb --out REAL.urdf``: the geometric twin (fixed seed);
- ``plant --kind K --real REAL.urdf --out PLANT.json``: a plant file;
- ``measure --plant PLANT.json --samples N --out FILE.csv``: noisy measurements, as a tracker gives them;
- ``targets --plant PLANT.json --n N --out FILE.csv``: reachable targets of the plant (metres, quaternion);
- ``scale``: the nominal arm's length (the measured datasets' ``--arm-length``);
- ``report --dir OUT --cases P/N ... --out REPORT_DIR``: one table per plant and budget, and the goals.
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
TRANSMISSION_DEG = (0.05, 0.2)
COMPLIANCE = 1e-4
NOISE_POS, NOISE_ROT = 5e-5, 3e-4
PERTURB_SEED, TRANSMISSION_SEED, MEASURE_SEED, NOISE_SEED, TARGET_SEED = 11, 12, 1, 3, 2
TOLERANCES = {"loose": (1.32e-3, 0.01), "tight": (1e-4, 1e-3)}  # metres, radians
PLANTS = ("geometric", "transmission", "compliance", "all")


def nominal_arm() -> Any:
    from dcmik_cli.geometry.arms import urdf_arm

    return urdf_arm(NOMINAL, ee_link=EE_LINK)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def perturb(out: Path, seed: int = PERTURB_SEED) -> dict[str, Any]:
    """Write the geometric twin of the Panda to ``out``; returns what was moved (for the report)."""
    from scipy.spatial.transform import Rotation

    from dcmik_cli.geometry.arms import resolve_urdf_path

    arm = nominal_arm()
    tree = ET.parse(resolve_urdf_path(NOMINAL))
    joints = {j.get("name"): j for j in tree.getroot().iter("joint")}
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


def plant_spec(kind: str, real: Path, seed: int = TRANSMISSION_SEED) -> dict[str, Any]:
    """The JSON object of plant ``kind`` (see the module docstring)."""
    from dcmik_cli.geometry.arms import resolve_urdf_path

    if kind not in PLANTS:
        raise SystemExit(f"unknown plant {kind!r}; one of {', '.join(PLANTS)}")
    geometric = kind in ("geometric", "all")
    spec: dict[str, Any] = {
        "urdf": str(real.resolve()) if geometric else str(resolve_urdf_path(NOMINAL)),
        "ee_link": EE_LINK,
        "note": f"make realarm plant {kind!r}",
    }
    if kind in ("transmission", "all"):
        rng = np.random.default_rng(seed)
        transmission = {}
        for name in nominal_arm().joint_names:
            total = np.deg2rad(rng.uniform(*TRANSMISSION_DEG))  # the joint's error budget, split over 3 harmonics
            share = rng.dirichlet(np.ones(3))
            transmission[name] = [
                [n, float(total * s), float(rng.uniform(0, 2 * np.pi))] for n, s in zip((1, 2, 3), share, strict=True)
            ]
        spec["transmission"] = transmission
    if kind in ("compliance", "all"):
        spec["compliance"] = COMPLIANCE
    return spec


def open_plant(plant: Path) -> Any:
    from dcmik_cli.solving.plants import plant_from_spec

    return plant_from_spec(str(plant), nominal_arm(), EE_LINK)


def _write_poses(path: Path, q: np.ndarray | None, pose: np.ndarray) -> None:
    import pyarrow as pa
    import pyarrow.csv as pacsv

    cols = {} if q is None else {name: q[:, j] for j, name in enumerate(nominal_arm().joint_names)}
    cols.update({c: pose[:, k] for k, c in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw"))})
    path.parent.mkdir(parents=True, exist_ok=True)
    pacsv.write_csv(pa.table(cols), path)


def measure(plant: Path, samples: int, out: Path, seed: int = MEASURE_SEED) -> None:
    """``samples`` uniform joint vectors and the plant's poses with tracker noise, as a CSV."""
    from scipy.spatial.transform import Rotation

    q = nominal_arm().sample_joints(samples, np.random.default_rng(seed))
    with open_plant(plant) as p:
        pose = np.asarray(p.measure_metres(q))
    rng = np.random.default_rng([NOISE_SEED, samples])
    pose[:, :3] += rng.normal(0.0, NOISE_POS, size=(samples, 3))
    turn = Rotation.from_rotvec(rng.normal(0.0, NOISE_ROT, size=(samples, 3)))
    pose[:, 3:] = (turn * Rotation.from_quat(pose[:, 3:])).as_quat()
    _write_poses(out, q, pose)


def targets(plant: Path, n: int, out: Path, seed: int = TARGET_SEED) -> None:
    """``n`` reachable targets of the plant (its noise-free poses of uniform joints), metres and quaternions."""
    q = nominal_arm().sample_joints(n, np.random.default_rng(seed))
    with open_plant(plant) as p:
        pose = np.asarray(p.measure_metres(q))
    _write_poses(out, None, pose)


# --- the report -------------------------------------------------------------------------------
ROWS = [  # (stem, label, where the solution files are: "plant" (one per plant) or "budget")
    ("exact-nominal", "exact, nominal URDF", "plant"),
    ("exact-cal", "exact, calibrated URDF", "budget"),
    ("fd", "fd (finite differences on the plant)", "plant"),
    ("dcm-nominal", "DCM lm, nominal model (paper)", "plant"),
    ("dcm-finetuned", "DCM lm, fine-tuned on the measurements", "budget"),
    ("dcm-measured", "DCM lm, measurements only", "budget"),
    ("res-nominal-lm", "residual DCM over nominal URDF, lm", "budget"),
    ("res-nominal-gradient", "residual DCM over nominal URDF, gradient", "budget"),
    ("res-cal-lm", "residual DCM over calibrated URDF, lm", "budget"),
    ("res-cal-gradient", "residual DCM over calibrated URDF, gradient", "budget"),
]


# moves per target: each row with both plant policies at 0.1 mm / 0.001 rad and default settings
MOVE_ROWS = [
    ("exact-nominal", "exact, nominal URDF", "plant"),
    ("exact-cal", "exact, calibrated URDF", "budget"),
    ("res-nominal-lm", "residual DCM over nominal URDF, lm", "budget"),
    ("res-cal-lm", "residual DCM over calibrated URDF, lm", "budget"),
    ("res-cal-gradient", "residual DCM over calibrated URDF, gradient", "budget"),
    ("fd", "fd (finite differences on the plant; model-first: on the nominal URDF)", "plant"),
]
POLICIES = ("model-first", "per-step")


def judge(solutions: Path, plant: Any, target_csv: Path) -> dict[str, Any]:
    """A solution file's answers measured on the plant: position (m) and rotation (rad) errors against the
    targets, success at both tolerances, plant queries per target and seconds."""
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    from dcmik_cli.geometry.units import geodesic_angle, quat_to_matrix
    from dcmik_cli.solving.solutions import read_solutions

    s = read_solutions(solutions)
    got = np.asarray(plant.measure_metres(s.q))
    t = pacsv.read_csv(target_csv)
    want = np.stack([t.column(c).to_numpy() for c in ("x", "y", "z", "qx", "qy", "qz", "qw")], 1)
    pos = np.linalg.norm(got[:, :3] - want[:, :3], axis=1)
    diff = np.linalg.norm(quat_to_matrix(got[:, 3:]) - quat_to_matrix(want[:, 3:]), axis=(1, 2))
    rot = geodesic_angle(diff)
    names = pq.read_schema(solutions).names
    queries = (
        pq.read_table(solutions, columns=["plant_queries"]).column(0).to_numpy()
        if "plant_queries" in names
        else np.zeros(len(pos))
    )
    out_of_moves = (
        pq.read_table(solutions, columns=["out_of_moves"]).column(0).to_numpy(zero_copy_only=False)
        if "out_of_moves" in names
        else None
    )
    out = {
        "queries_max": int(np.max(queries)) if len(queries) else 0,
        "queries_total": int(np.sum(queries)),
        # the plant's own count of the rows it was asked for (less any targets it measured), as the solve wrote it
        "plant_queries_meta": None
        if s.meta.get("plant_rows") is None
        else int(s.meta["plant_rows"]) - int(s.meta.get("plant_target_queries") or 0),
        "plant_policy": s.meta.get("plant_policy"),
        "out_of_moves": None if out_of_moves is None else int(np.sum(out_of_moves)),
        "pos_median_mm": float(np.median(pos) * 1e3),
        "pos_p95_mm": float(np.percentile(pos, 95) * 1e3),
        "rot_median_mrad": float(np.median(rot) * 1e3),
        "queries_median": float(np.median(queries)),
        "queries_p95": float(np.percentile(queries, 95)),
        "seconds": float(s.meta.get("seconds", float("nan"))),
        "targets": len(pos),
    }
    for name, (pt, rt) in TOLERANCES.items():
        out[f"success_{name}"] = float(((pos <= pt) & (rot <= rt)).mean())
    return out


def case_results(folder: Path, plant_name: str, budget: str) -> dict[str, Any]:
    """Every row's open-loop and in-loop results of one plant and budget (missing files are skipped)."""
    plant_dir = folder / plant_name
    rows = []
    with open_plant(plant_dir / "plant.json") as plant:
        for stem, label, level in ROWS:
            where = plant_dir if level == "plant" else plant_dir / budget
            row: dict[str, Any] = {"stem": stem, "label": label}
            for mode in ("open", "loose", "tight"):
                path = where / f"{stem}-{mode}.parquet"
                if path.is_file():
                    row[mode] = judge(path, plant, plant_dir / "targets.csv")
            if len(row) > 2:
                rows.append(row)
    moves = []
    with open_plant(plant_dir / "plant.json") as plant:
        for stem, label, level in MOVE_ROWS:
            where = plant_dir if level == "plant" else plant_dir / budget
            row = {"stem": stem, "label": label}
            for policy in POLICIES:
                path = where / f"{stem}-moves-{policy}.parquet"
                if path.is_file():
                    row[policy] = judge(path, plant, plant_dir / "targets.csv")
            if len(row) > 2:
                moves.append(row)
    cal = plant_dir / budget / "cal.json"
    return {
        "moves": moves,
        "plant": plant_name,
        "budget": int(budget),
        "rows": rows,
        "calibration": json.loads(cal.read_text()) if cal.is_file() else None,
    }


def _cell(r: dict[str, Any] | None, key: str, fmt: str) -> str:
    return "—" if r is None or key not in r else format(r[key], fmt)


def table(case: dict[str, Any]) -> list[str]:
    lines = [
        f"### {case['plant']} plant, {case['budget']:,} measurements",
        "",
        "| method | open loop: pos err median / p95 (mm) | open ok 1.32 mm | open ok 0.1 mm | in loop 1.32 mm/0.01 rad: ok, queries median / p95, s | in loop 0.1 mm/0.001 rad: ok, queries median / p95, s |",
        "|---|---|---|---|---|---|",
    ]
    for r in case["rows"]:
        o = r.get("open")
        open_err = "—" if o is None else f"{o['pos_median_mm']:.3f} / {o['pos_p95_mm']:.3f}"
        cells = [r["label"], open_err, _pct(o, "success_loose"), _pct(o, "success_tight")]
        for mode in ("loose", "tight"):
            x = r.get(mode)
            key = f"success_{mode}"
            cells.append(
                "—"
                if x is None
                else f"{100 * x[key]:.1f} %, {x['queries_median']:g} / {x['queries_p95']:g}, {x['seconds']:.1f}"
            )
        lines.append("| " + " | ".join(cells) + " |")
    cal = case.get("calibration")
    if cal:
        b, a = cal["holdout_before"], cal["holdout_after"]
        lines += [
            "",
            f"Calibration ({cal['fit_rows']:,} rows fitted, {cal['holdout_rows']:,} held out, {cal['parameters']} parameters, "
            f"{cal['identifiable']} identifiable): held-out position error median {b['pos_median_mm']:.3f} → {a['pos_median_mm']:.3f} mm "
            f"(p95 {b['pos_p95_mm']:.3f} → {a['pos_p95_mm']:.3f}), rotation {1e3 * b['rot_median_rad']:.3f} → {1e3 * a['rot_median_rad']:.3f} mrad; "
            f"moved most: {', '.join(m['parameter'] + ' ' + format(m['value'] * 1e3, '+.3f') + (' mm' if m['unit'] == 'm' else ' mrad') for m in cal['moved'][:4])}.",
        ]
    return [*lines, ""]


def moves_table(case: dict[str, Any]) -> list[str]:
    """The moves table of one plant and budget: success and moves per target, both policies."""
    if not case.get("moves"):
        return []
    lines = [
        f"#### Moves per target: {case['plant']} plant, {case['budget']:,} measurements, 0.1 mm / 0.001 rad, default settings",
        "",
        "| method | policy | success | moves median / p95 / max | total (per target) | out of moves | plant's own count | s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in case["moves"]:
        for policy in POLICIES:
            x = r.get(policy)
            if x is None:
                continue
            per = x["queries_total"] / max(x["targets"], 1)
            out = "—" if x["out_of_moves"] is None else f"{x['out_of_moves']}"
            lines.append(
                f"| {r['label']} | {x.get('plant_policy') or policy} | {100 * x['success_tight']:.1f} % | "
                f"{x['queries_median']:g} / {x['queries_p95']:g} / {x['queries_max']} | {x['queries_total']:,} ({per:.2f}) | "
                f"{out} | {x['plant_queries_meta']} | {x['seconds']:.1f} |"
            )
    return [*lines, ""]


def moves_goals(cases: list[dict[str, Any]]) -> list[str]:
    """The moves goals on the transmission + compliance + geometric plant, met / missed / not run."""
    out = ["## Goals: moves per target", ""]
    found = False
    for case in cases:
        if case["plant"] != "all":
            continue
        for stem in ("exact-cal", "res-cal-lm"):
            row = next((r for r in case.get("moves", []) if r["stem"] == stem), None)
            x = None if row is None else row.get("model-first")
            if x is None:
                continue
            found = True
            per = x["queries_total"] / max(x["targets"], 1)
            ok = (
                x["success_tight"] >= 0.995
                and x["queries_median"] <= 2
                and x["queries_p95"] <= 3
                and x["queries_max"] <= 10
                and per <= 2.5
            )
            same = x["plant_queries_meta"] == x["queries_total"]
            out.append(
                f"- {case['budget']:,} measurements, {row['label']}, model-first, default settings: {100 * x['success_tight']:.1f} % "
                f"(≥ 99.5 %), moves median {x['queries_median']:g} (≤ 2) / p95 {x['queries_p95']:g} (≤ 3) / max {x['queries_max']} (≤ 10), "
                f"{per:.2f} per target (≤ 2.5): {'**met**' if ok else '**missed**'}; the plant's own count {x['plant_queries_meta']} "
                f"= the solution's plant_queries {x['queries_total']}: {'**met**' if same else '**missed**'}."
            )
    if not found:
        out.append("- transmission + compliance + geometric plant: not run.")
    return [*out, ""]


def _pct(r: dict[str, Any] | None, key: str) -> str:
    return "—" if r is None else f"{100 * r[key]:.1f} %"


def _row(case: dict[str, Any], stem: str) -> dict[str, Any]:
    return next((r for r in case["rows"] if r["stem"] == stem), {})


def goals(cases: list[dict[str, Any]]) -> list[str]:
    """The issue's must-shows, each met / missed / not run, with the numbers."""
    by = {(c["plant"], c["budget"]): c for c in cases}
    out = ["## Goals", ""]

    def verdict(ok: bool) -> str:
        return "**met**" if ok else "**missed**"

    g = by.get(("geometric", 3000))
    if g and _row(g, "exact-cal").get("open"):
        o = _row(g, "exact-cal")["open"]
        out.append(
            f"- geometric plant, 3,000 measurements: calibrated URDF open-loop median position error {o['pos_median_mm']:.4f} mm "
            f"(≤ 0.05) {verdict(o['pos_median_mm'] <= 0.05)}; open-loop success at 1.32 mm / 0.01 rad {100 * o['success_loose']:.1f} % (≥ 99 %) "
            f"{verdict(o['success_loose'] >= 0.99)}."
        )
        r = _row(g, "res-cal-lm").get("open")
        if r:
            ratio = r["pos_median_mm"] / o["pos_median_mm"]
            out.append(
                f"- geometric plant, 3,000 measurements: residual DCM over the calibrated URDF, open-loop median {r['pos_median_mm']:.4f} mm = "
                f"{ratio:.2f} × the calibrated URDF's (≤ 1.5) {verdict(ratio <= 1.5)}."
            )
    else:
        out.append("- geometric plant, 3,000 measurements: not run.")
    a = by.get(("all", 10000))
    if a and _row(a, "exact-cal").get("open") and _row(a, "res-cal-lm").get("open"):
        c, r = _row(a, "exact-cal"), _row(a, "res-cal-lm")
        ratio = r["open"]["pos_median_mm"] / c["open"]["pos_median_mm"]
        out.append(
            f"- transmission + compliance + geometric, 10,000 measurements: residual DCM over the calibrated URDF, open-loop median "
            f"{r['open']['pos_median_mm']:.4f} mm = {ratio:.2f} × the calibrated URDF's {c['open']['pos_median_mm']:.4f} mm (≤ 1/3) {verdict(ratio <= 1 / 3)}."
        )
        t, tc, tn = r.get("tight"), c.get("tight"), _row(a, "exact-nominal").get("tight")
        if t and tc and tn:
            out.append(
                f"- same plant, in the loop at 0.1 mm / 0.001 rad: residual DCM over calibrated (lm) {100 * t['success_tight']:.1f} % (≥ 99 %) "
                f"{verdict(t['success_tight'] >= 0.99)}, median plant queries {t['queries_median']:g} vs exact+plant on the calibrated URDF "
                f"{tc['queries_median']:g} (no higher) {verdict(t['queries_median'] <= tc['queries_median'])} and on the nominal URDF "
                f"{tn['queries_median']:g} (at most half) {verdict(t['queries_median'] <= 0.5 * tn['queries_median'])}."
            )
    else:
        out.append("- transmission + compliance + geometric, 10,000 measurements: not run.")
    return [*out, ""]


MOVES_TEXT = (
    "**Moves per target.** Each row solves the plant's 200 reachable targets at 0.1 mm / 0.001 rad with the default settings (no restart "
    "or iteration flags: 3 restarts, 500 iterations, 10 moves at most) under both plant policies: **model-first** (the default with a "
    "plant) searches on the model — the learned residual, or the nominal / calibrated URDF's kinematics for `exact` and `fd` — and moves "
    "the plant only to each unsolved target's best model answer, re-aimed by the measured error (docs/design.md §6.6); **per-step** is the "
    "paper's loop, a measured pose at every search step (eq. 4; its restarts lazy). Moves are plant queries (joint rows passed to the "
    "plant) per target; *the plant's own count* is the total of rows the plant itself counted (`Plant.queries`, the solution metadata's `plant_rows`), against the sum of the solution's per-target `plant_queries`; the success "
    "column is re-measured on the plant from the answers' joints. Seconds: model-first's are mostly its searches on the model, run "
    "by the compiled kernels where they take them (exact's, its random streams keyed by the target) and by the reference loop "
    "elsewhere (fd, the residuals); on an arm whose move costs seconds the moves dominate."
)


def moves_report(folder: Path, cases: list[str], out: Path, settings: str) -> None:
    """``reports/realarm/moves.md`` (and ``moves.json``): the moves tables and goals alone (``make realarm-moves``)."""
    results = [case_results(folder, *case.split("/")) for case in cases]
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# A real arm in few moves: search on the model, move the arm only to answers (`make realarm-moves`)",
        "",
        f"Generated by `pipelines/realarm.py` on {time.strftime('%Y-%m-%d %H:%M')} ({platform.machine()}, 2 CPU cores shared "
        "with other engineers' jobs: seconds are indicative only). Settings of this run: "
        + settings
        + ". The plants and "
        "budgets are those of [README.md](README.md) (`all`: transmission error and compliance under gravity on top of 1 mm / 0.15° "
        "origin errors; the calibrated URDF and the residual DCMs fitted to N noisy measurements).",
        "",
        MOVES_TEXT,
        "",
    ]
    for case in results:
        lines += moves_table(case)
    lines += moves_goals(results)
    (out / "moves.md").write_text("\n".join(lines) + "\n")
    (out / "moves.json").write_text(
        json.dumps([{k: c[k] for k in ("plant", "budget", "moves")} for c in results], indent=1) + "\n"
    )


def report(folder: Path, cases: list[str], out: Path, settings: str) -> None:
    results = []
    for case in cases:
        plant_name, budget = case.split("/")
        results.append(case_results(folder, plant_name, budget))
    info = json.loads((folder / "perturbation.json").read_text())
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Arms that differ from their URDF: calibrate, learn the rest, and which method wins (`make realarm`)",
        "",
        f"Generated by `pipelines/realarm.py` on {time.strftime('%Y-%m-%d %H:%M')} ({platform.machine()}, 2 CPU cores shared "
        "with other engineers' jobs: seconds are indicative only). Settings of this run: " + settings + ".",
        "",
        f"The nominal arm is PyBullet's Franka Panda (`{NOMINAL}`, end effector `{EE_LINK}`). Plants: **geometric** — every origin "
        f"on the path ({', '.join(info['joints'])}) moved by {info['shift_m'] * 1e3:g} mm and turned by {info['turn_deg']:g}° (seed {info['seed']}); "
        f"**transmission** — the nominal URDF, each joint's angle the commanded one plus harmonics 1-3 of it, {TRANSMISSION_DEG[0]:g}-{TRANSMISSION_DEG[1]:g}° "
        f"per joint; **compliance** — each joint gives way by {COMPLIANCE:g} rad/N·m × its gravity torque (PyBullet inverse dynamics at rest); "
        "**all** — both on the geometric twin. The user has the nominal URDF and N measurements of the plant with tracker noise "
        f"(σ {NOISE_POS * 1e3:g} mm, {NOISE_ROT * 1e3:g} mrad per axis). Every answer is judged on the plant (noise-free) at 1.32 mm / 0.01 rad "
        "and at 0.1 mm / 0.001 rad: **open loop** is the answer of a solve that never queries the plant; **in the loop** the plant's "
        "measured pose steers the solve (eq. 4), which stops at the tolerance; plant queries are joint rows passed to the plant per target "
        "(all starts). A dash: not run (see the settings above); `fd` has no open loop.",
        "",
    ]
    for case in results:
        lines += table(case)
        lines += moves_table(case)
    lines += moves_goals(results)
    lines += goals(results)
    (out / "README.md").write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipelines.realarm")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("perturb")
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("plant")
    p.add_argument("--kind", choices=PLANTS, required=True)
    p.add_argument("--real", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("measure")
    p.add_argument("--plant", type=Path, required=True)
    p.add_argument("--samples", type=int, required=True)
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("targets")
    p.add_argument("--plant", type=Path, required=True)
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--out", type=Path, required=True)
    sub.add_parser("scale")
    p = sub.add_parser("report")
    p.add_argument("--dir", type=Path, required=True)
    p.add_argument("--cases", nargs="+", required=True)
    p.add_argument("--settings", default="")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--moves-only", action="store_true", help="the moves tables alone, to OUT/moves.md")
    a = ap.parse_args(argv)
    if a.cmd == "perturb":
        info = perturb(a.out)
        a.out.with_name("perturbation.json").write_text(json.dumps(info, indent=1))
    elif a.cmd == "plant":
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(plant_spec(a.kind, a.real), indent=1) + "\n")
    elif a.cmd == "measure":
        measure(a.plant, a.samples, a.out)
    elif a.cmd == "targets":
        targets(a.plant, a.n, a.out)
    elif a.cmd == "scale":
        print(repr(nominal_arm().scale))
    elif a.moves_only:
        moves_report(a.dir, a.cases, a.out, a.settings)
    else:
        report(a.dir, a.cases, a.out, a.settings)


if __name__ == "__main__":
    main()
