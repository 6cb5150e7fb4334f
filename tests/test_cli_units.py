"""Issue 10's must-shows through the command line: ``dcmik solve`` in metres and quaternions.

Every answer is read back from the file ``--out`` wrote (the CSV's joint columns by name, with the
standard library's ``csv``) and checked with PyBullet loading the URDF from ``pybullet_data`` itself —
not with dcmik's kinematics, arm length or quaternion code. The quaternions written into target files
come from scipy. The CLI runs in this process (``main``) for speed; one bad-input case also runs as
``python -m dcmik_cli`` to see the real stderr of the real entry point.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pybullet as pb
import pybullet_data
import pytest
from cli_run import dcmik_in_process
from scipy.spatial.transform import Rotation

PANDA = ("franka_panda/panda.urdf", "panda_hand")
IIWA = ("kuka_iiwa/model.urdf", "lbr_iiwa_link_7")
DOWN = np.array([0.0, 0.0, -1.0])
TARGET = (0.5, 0.1, 0.4)  # metres; with (1, 0, 0, 0) the link's z axis points down


def run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """``dcmik solve ARGS`` in this process; returns (exit status, stdout, stderr)."""
    return dcmik_in_process(capsys, "solve", *args)


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def joints(rows: list[dict[str, str]], names: list[str]) -> np.ndarray:
    """The joint values ``(N, dof)`` of solution CSV rows, by joint name."""
    return np.array([[float(row[n]) for n in names] for row in rows])


class Bullet:
    """A URDF from ``pybullet_data`` in its own DIRECT client: the independent reference. The root link
    sits at the world origin, so world frames are base frames (both arms' base is the URDF root)."""

    def __init__(self, urdf: str) -> None:
        self.client = pb.connect(pb.DIRECT)
        self.body = pb.loadURDF(
            os.path.join(pybullet_data.getDataPath(), urdf), useFixedBase=True, physicsClientId=self.client
        )
        self.joint: dict[str, int] = {}
        self.link: dict[str, int] = {}
        self.info = [pb.getJointInfo(self.body, i, physicsClientId=self.client)
                     for i in range(pb.getNumJoints(self.body, physicsClientId=self.client))]  # fmt: skip
        for i, info in enumerate(self.info):
            self.joint[info[1].decode()] = i
            self.link[info[12].decode()] = i

    def path(self, link: str) -> list[str]:
        """The movable joints from the root to ``link``, root first (side branches such as fingers not)."""
        names, i = [], self.link[link]
        while i >= 0:
            if self.info[i][2] != pb.JOINT_FIXED:
                names.append(self.info[i][1].decode())
            i = self.info[i][16]  # the parent link's index
        return names[::-1]

    def limits(self, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
        info = [pb.getJointInfo(self.body, self.joint[n], physicsClientId=self.client) for n in names]
        return np.array([i[8] for i in info]), np.array([i[9] for i in info])

    def frames(self, names: list[str], q: np.ndarray, link: str) -> tuple[np.ndarray, np.ndarray]:
        """Position ``(N, 3)`` (m) and rotation ``(N, 3, 3)`` of ``link`` at joints ``q (N, len(names))``."""
        p, R = np.empty((len(q), 3)), np.empty((len(q), 3, 3))
        for k, values in enumerate(q):  # PyBullet takes one configuration at a time
            for name, value in zip(names, values, strict=True):
                pb.resetJointState(self.body, self.joint[name], float(value), physicsClientId=self.client)
            state = pb.getLinkState(
                self.body, self.link[link], computeForwardKinematics=True, physicsClientId=self.client
            )
            p[k] = state[4]
            R[k] = np.reshape(pb.getMatrixFromQuaternion(state[5]), (3, 3))
        return p, R

    def close(self) -> None:
        pb.disconnect(physicsClientId=self.client)


@pytest.fixture(scope="module")
def bullet() -> Iterator[dict[str, Bullet]]:
    sims = {PANDA[0]: Bullet(PANDA[0]), IIWA[0]: Bullet(IIWA[0])}
    yield sims
    for sim in sims.values():
        sim.close()


def joint_names(rows: list[dict[str, str]]) -> list[str]:
    """The joint columns of a solution CSV: those before ``target_x``."""
    header = list(rows[0])
    return header[: header.index("target_x")]


def angle(R: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """The rotation angle ``(N,)`` between ``R (N, 3, 3)`` and ``R_ref (N, 3, 3)``."""
    c = (np.trace(np.swapaxes(R_ref, 1, 2) @ R, axis1=1, axis2=2) - 1) / 2
    return np.arccos(np.clip(c, -1.0, 1.0))


# --- 1. one target in metres and a quaternion, on the Panda and the iiwa --------------------------
@pytest.mark.parametrize(("urdf", "ee"), [PANDA, IIWA], ids=["panda", "iiwa"])
def test_gripper_down_at_half_a_metre(
    capsys: pytest.CaptureFixture[str], bullet: dict[str, Bullet], tmp_path: Path, urdf: str, ee: str
) -> None:
    out = tmp_path / "sol.csv"
    code, stdout, err = run(capsys, "--urdf", urdf, "--ee-link", ee, "--method", "exact",
                            "--pose", "0.5,0.1,0.4,1,0,0,0", "--restarts", "4", "--pos-tol-m", "1e-4",
                            "--out", str(out))  # fmt: skip
    assert code == 0, err
    rows = read_csv(out)
    assert len(rows) == 1 and rows[0]["converged"] == "true"
    sim = bullet[urdf]
    names = joint_names(rows)
    assert names == sim.path(ee)  # every joint on the way to the link, named as in the URDF, in order
    q = joints(rows, names)
    p, R = sim.frames(names, q, ee)
    assert np.linalg.norm(p[0] - TARGET) < 1e-3  # within 1 mm, by PyBullet
    assert math.acos(min(1.0, float(R[0, :, 2] @ DOWN))) < 0.01  # z axis down within 0.01 rad
    assert np.linalg.norm(p[0] - TARGET) < 1e-4 + 1e-7  # and within the asked --pos-tol-m
    lo, hi = sim.limits(names)
    assert ((q >= lo) & (q <= hi)).all()
    # the file's own account of the answer agrees with PyBullet
    achieved = np.array([float(rows[0][c]) for c in ("x", "y", "z")])
    np.testing.assert_allclose(achieved, p[0], atol=1e-6)
    assert float(rows[0]["pos_err_m"]) == pytest.approx(np.linalg.norm(p[0] - TARGET), abs=1e-6)
    assert "success" in stdout and "100.0 %" in stdout


# --- 2. a metre CSV and the equivalent 9-vector Parquet solve the same ----------------------------
def test_metre_csv_solves_like_the_nine_vector_parquet(
    capsys: pytest.CaptureFixture[str], bullet: dict[str, Bullet], tmp_path: Path
) -> None:
    urdf, ee = PANDA
    sim = bullet[urdf]
    names = sim.path(ee)
    lo, hi = sim.limits(names)
    # The CSV's quaternion and PyBullet's matrix give axes equal to ~1e-16, not bit for bit; the middle
    # half of every joint's range keeps each solve a few well-conditioned steps from the middle start,
    # so that rounding stays ~1e-13 in q (a long search through a near-singular region can amplify it
    # to 1e-4 — measured on full-range targets — with both answers correct).
    q_true = np.random.default_rng(7).uniform(lo + (hi - lo) / 4, hi - (hi - lo) / 4, (100, len(names)))
    p, R = sim.frames(names, q_true, ee)
    quat = Rotation.from_matrix(R).as_quat()  # x, y, z, w
    metres = tmp_path / "targets.csv"
    with metres.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["x", "y", "z", "qx", "qy", "qz", "qw"])
        w.writerows([[repr(float(v)) for v in row] for row in np.hstack([p, quat])])
    # The 9-vector divides the position by the arm length: the one number taken from dcmik (the
    # metadata of the CSV's answer); the Parquet is otherwise made without dcmik.
    out_csv, out_pq = tmp_path / "from-csv.parquet", tmp_path / "from-pq.parquet"
    common = ["--urdf", urdf, "--ee-link", ee, "--method", "exact", "--iterations", "100"]
    code, _, err = run(capsys, *common, "--targets", str(metres), "--out", str(out_csv))
    assert code == 0, err
    scale = json.loads(pq.read_schema(out_csv).metadata[b"dcmik"])["arm_length_m"]
    assert 1.0 < scale < 1.5  # the Panda is about 1.3 m long
    nine = np.hstack([p / scale, R[:, :, 2], R[:, :, 0]])
    vectors = tmp_path / "targets.parquet"
    pq.write_table(pa.table({"pose": pa.FixedSizeListArray.from_arrays(pa.array(nine.ravel()), 9)}), vectors)
    code, _, err = run(capsys, *common, "--targets", str(vectors), "--out", str(out_pq))
    assert code == 0, err
    a, b = pq.read_table(out_csv), pq.read_table(out_pq)
    np.testing.assert_allclose(np.stack(a["target"].to_numpy(zero_copy_only=False)), nine, atol=1e-12)
    q_a = np.stack(a["q"].to_numpy(zero_copy_only=False))
    q_b = np.stack(b["q"].to_numpy(zero_copy_only=False))
    np.testing.assert_allclose(q_a, q_b, atol=1e-9)
    assert a["converged"].to_pylist() == b["converged"].to_pylist()
    assert np.mean(a["converged"].to_pylist()) >= 0.9
    # and the converged answers are where asked, by PyBullet (the default success: 1e-3 arm lengths)
    ok = np.array(a["converged"].to_pylist())
    p_sol, R_sol = sim.frames(names, q_a[ok], ee)
    assert np.linalg.norm(p_sol - p[ok], axis=1).max() < 1e-3 * scale + 1e-7
    assert angle(R_sol, R[ok]).max() < 0.01 + 1e-7


# --- 3. a trajectory: --sequential against one batch ----------------------------------------------
def test_sequential_line_keeps_joint_steps_small(
    capsys: pytest.CaptureFixture[str], bullet: dict[str, Bullet], tmp_path: Path
) -> None:
    urdf, ee = IIWA
    line = np.linspace([0.5, -0.3, 0.4], [0.5, 0.3, 0.4], 50)  # 1.2 cm apart, gripper down
    targets = tmp_path / "line.csv"
    with targets.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["x", "y", "z", "qx", "qy", "qz", "qw"])
        w.writerows([[repr(float(v)) for v in row] + [1, 0, 0, 0] for row in line])
    steps, summaries = {}, {}
    for mode in ("batch", "sequential"):
        out = tmp_path / f"{mode}.csv"
        # the batch with restarts: from the default start alone 44 of 50 converge (issue 23's start, near the
        # iiwa's singular middle); the point here is the branches, not the start
        extra = ["--sequential"] if mode == "sequential" else ["--restarts", "3"]
        code, stdout, err = run(capsys, "--urdf", urdf, "--ee-link", ee, "--method", "exact",
                                "--targets", str(targets), *extra, "--out", str(out))  # fmt: skip
        assert code == 0, err
        rows = read_csv(out)
        assert len(rows) == 50 and all(r["converged"] == "true" for r in rows)
        names = joint_names(rows)
        q = joints(rows, names)
        p, R = bullet[urdf].frames(names, q, ee)
        assert np.linalg.norm(p - line, axis=1).max() < 1e-3 * 1.3  # 1e-3 arm lengths of a 1.26 m arm
        assert np.arccos(np.clip(R[:, :, 2] @ DOWN, -1, 1)).max() < 0.01 + 1e-7
        steps[mode] = np.abs(np.diff(q, axis=0)).max()
        summaries[mode] = stdout
    assert steps["sequential"] < 0.2  # measured 0.03 rad
    assert steps["batch"] > 0.2  # measured 4.9 rad: neighbours solved on different branches
    shown = re.search(r"largest joint step \(rad\)\s*│\s*([0-9.e+-]+)", summaries["sequential"])
    assert shown is not None, summaries["sequential"]
    assert float(shown.group(1)) == pytest.approx(steps["sequential"], rel=5e-3)
    assert "largest joint step" not in summaries["batch"]
    assert "joint values" not in summaries["batch"]  # 50 targets: no joint table


# --- 4. bad units input: exit 2, one line, nothing written ----------------------------------------
def _nine_vector_file(path: Path) -> None:
    z = np.array([0.0, 0.0, -1.01])  # 1 % too long: not a rotation
    x = np.array([1.0, 0.0, 0.0])
    pose = np.concatenate([[0.4, 0.1, 0.3], z, x])[None]
    pq.write_table(pa.table({"pose": pa.FixedSizeListArray.from_arrays(pa.array(pose.ravel()), 9)}), path)


PANDA_ARGS = ["--urdf", PANDA[0], "--ee-link", PANDA[1], "--method", "exact"]
BAD = {
    "five-number pose": ([*PANDA_ARGS, "--pose", "0.5,0.1,0.4,1,0"], "--pose"),
    "zero quaternion": ([*PANDA_ARGS, "--pose", "0.5,0.1,0.4,0,0,0,0"], "zero quaternion"),
    "non-unit 9-vector": ([*PANDA_ARGS, "--targets", "{nine}"], "unit length"),
    "unknown --out extension": ([*PANDA_ARGS, "--pose", "0.5,0.1,0.4,1,0,0,0", "--out", "{dir}/sol.txt"], ".txt"),
    "several leaves, no --ee-link": (["--urdf", PANDA[0], "--method", "exact", "--pose", "0.5,0.1,0.4"],
                                     "panda_leftfinger, panda_rightfinger"),
    "mixed 3- and 7-number poses": ([*PANDA_ARGS, "--pose", "0.5,0.1,0.4", "--pose", "0.5,0,0.4,1,0,0,0"], "mix"),
    "--pos-tol with --pos-tol-m": ([*PANDA_ARGS, "--pose", "0.5,0.1,0.4", "--pos-tol", "1e-3", "--pos-tol-m", "1e-3"],
                                   "--pos-tol-m"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD))
def test_bad_units_input_is_one_line_and_touches_nothing(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, case: str
) -> None:
    args, phrase = BAD[case]
    nine = tmp_path / "nine.parquet"
    _nine_vector_file(nine)
    existing = tmp_path / "sol.csv"
    existing.write_bytes(b"panda_joint1\n0.123\n")  # a previous answer that must survive
    (tmp_path / "sol.txt").write_bytes(b"an --out with an unknown extension that exists already\n")
    args = [a.format(nine=nine, dir=tmp_path) for a in args]
    if "--out" not in args:
        args += ["--out", str(existing)]
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    code, stdout, err = run(capsys, *args)
    assert code == 2, (stdout, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert phrase in lines[0], lines[0]
    assert "Traceback" not in err and stdout == ""
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert after == before  # nothing written, nothing touched


def test_bad_pose_through_the_real_entry_point(tmp_path: Path) -> None:
    out = tmp_path / "sol.csv"
    proc = subprocess.run(
        [sys.executable, "-m", "dcmik_cli", "solve", *PANDA_ARGS, "--pose", "0.5,0.1,0.4,1,0", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("error: --pose"), proc.stderr
    assert proc.stdout == "" and list(tmp_path.iterdir()) == []


# --- 5. position-only targets ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "how", [["--pose", "0.5,0.1,0.4"], ["--position-only", "--pose", "0.5,0.1,0.4,0,0,0,1"]], ids=["3-number", "flag"]
)
def test_position_only_ignores_orientation(
    capsys: pytest.CaptureFixture[str], bullet: dict[str, Bullet], tmp_path: Path, how: list[str]
) -> None:
    urdf, ee = PANDA
    out = tmp_path / "sol.csv"
    code, stdout, err = run(capsys, *PANDA_ARGS, *how, "--pos-tol-m", "1e-4", "--out", str(out))
    assert code == 0, err
    (row,) = read_csv(out)
    assert row["converged"] == "true" and row["position_only"] == "true"
    names = joint_names([row])
    p, R = bullet[urdf].frames(names, joints([row], names), ee)
    assert np.linalg.norm(p[0] - TARGET) < 1e-4 + 1e-7  # the position, by PyBullet
    # the orientation error is reported, truly (by PyBullet, against the identity a 3-number pose
    # stands for, or the flag's quaternion (0, 0, 0, 1)) ...
    rot_err = float(row["rot_err"])
    assert rot_err == pytest.approx(float(angle(R, np.eye(3)[None])[0]), abs=1e-6)
    # ... but not judged: the hand is far from pointing up, and the target still counts as reached
    assert rot_err > 0.1
    assert "100.0 %" in stdout and "rot err" not in stdout


# --- 6. every joint value of a few targets in the summary -----------------------------------------
CELL = re.compile(r"([+-]\d+\.\d{4}) rad\s+([+-]\d+\.\d{2})°")


def shown_joints(stdout: str, names: list[str]) -> dict[str, list[tuple[float, float]]]:
    """(rad, deg) of every target per joint, from the joint tables (several when they are wide)."""
    shown: dict[str, list[tuple[float, float]]] = {n: [] for n in names}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("│").split("│")]
        if cells and cells[0] in shown:
            for cell in cells[1:]:
                m = CELL.fullmatch(cell)
                assert m is not None, line  # one value per cell, on one line
                shown[cells[0]].append((float(m.group(1)), float(m.group(2))))
    return shown


@pytest.mark.parametrize("n", [1, 10])
def test_summary_lists_every_joint_in_radians_and_degrees(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, n: int
) -> None:
    out = tmp_path / "sol.csv"
    poses = [f"0.5,{float(y)!r},0.4,1,0,0,0" for y in np.linspace(-0.2, 0.2, n) + (0.1 if n == 1 else 0)]
    code, stdout, err = run(capsys, *PANDA_ARGS, *(a for p in poses for a in ("--pose", p)), "--restarts", "2",
                            "--out", str(out))  # fmt: skip
    assert code == 0, err
    rows = read_csv(out)
    names = joint_names(rows)
    q = joints(rows, names)
    shown = shown_joints(stdout, names)
    for j, name in enumerate(names):
        assert len(shown[name]) == n, (name, stdout)
        for i, (rad, deg) in enumerate(shown[name]):
            assert rad == pytest.approx(q[i, j], abs=5e-5 + 1e-12)
            assert deg == pytest.approx(math.degrees(q[i, j]), abs=5e-3 + 1e-9)


# --- the README's "Your own arm in five minutes" --------------------------------------------------
def test_readme_shows_the_python_example_that_test_api_runs() -> None:
    """The README's Python block is ``tests/test_api.py::README_EXAMPLE``, which that test executes."""
    import ast

    tree = ast.parse((Path(__file__).parent / "test_api.py").read_text())
    example = next(
        node.value.value
        for node in tree.body
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", None) == "README_EXAMPLE"
    )
    readme = (Path(__file__).parent.parent / "README.md").read_text()
    section = readme[readme.index("## Your own arm in five minutes") :]
    section = section[: section.index("\n## ", 1)]
    assert f"```python\n{example}```" in section
    for command in ("dcmik info", "dcmik solve --urdf", "dcmik gen-data", "dcmik train", "dcmik solve --model"):
        assert f"$ {command}" in section, command
