"""Smoke test of `make bench`'s pieces on a few targets. pytorch_kinematics and scipy are in the `test`
extra: without them this module fails to import (it never skips)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytorch_kinematics  # noqa: F401  (the bench's reference; a missing `test` extra fails here, never skips)
from scipy.spatial.transform import Rotation

from dcmik_cli.geometry.arms import chain_arm, urdf_arm
from dcmik_cli.solving.solvers import SOLVERS, SolveConfig
from pipelines import bench, bench_goals, bench_settings
from pipelines.bench_ik import (
    Solver,
    bench_solver,
    bench_solvers,
    dcmik_solver,
    dcmik_solvers,
    evaluate,
    make_targets,
    matrix_to_quaternion_xyzw,
    pk_solver,
    pybullet_solver,
)
from pipelines.bench_report import render
from pipelines.bench_urdf import EE_LINK, chain_urdf, verify_chain_urdf


def test_chain_urdf_matches_the_analytic_chain() -> None:
    diffs = verify_chain_urdf(3, samples=20)
    assert diffs["dcmik_urdf"] < 1e-12
    assert diffs["pytorch_kinematics"] < 1e-6


def test_evaluate_accepts_the_true_joints_and_rejects_others() -> None:
    arm = chain_arm(2)
    q, targets = make_targets(arm, 5, seed=3)
    assert evaluate(arm, q, targets).success.all()
    check = evaluate(arm, np.tile(arm.middle(), (5, 1)), targets)
    assert not check.success.any()
    assert check.outside_limits == 0


def test_quaternion_round_trip() -> None:
    R = Rotation.random(20, random_state=0).as_matrix()
    quat = matrix_to_quaternion_xyzw(R)
    assert np.allclose(Rotation.from_quat(quat).as_matrix(), R, atol=1e-12)


def test_every_solver_runs_on_a_few_panda_targets() -> None:
    arm = urdf_arm(bench_settings.PANDA_URDF, bench_settings.PANDA_EE)
    _, targets = make_targets(arm, 4, seed=bench_settings.TARGET_SEED)
    solvers = [
        dcmik_solver("dcmik-exact", arm, SolveConfig(method="exact", iterations=30, restarts=2, seed=1)),
        pk_solver(arm, arm.urdf or "", bench_settings.PANDA_EE, seed=0),
        pybullet_solver(arm, seed=0, restarts=2),
    ]
    for solver in solvers:
        row, check = bench_solver(solver, arm, targets, runs=1, warmup=1)
        assert row["targets"] == 4 and row["seconds"] > 0
        assert check.outside_limits == 0
        assert row["success"] >= 0.5, (solver.name, row)


def test_solvers_take_turns_within_their_runs_and_budget() -> None:
    arm = chain_arm(2)
    q, targets = make_targets(arm, 3, seed=0)
    calls: list[tuple[str, int]] = []

    def solver(name: str) -> Solver:
        return Solver(name, lambda t: calls.append((name, len(t))) or q[: len(t)])

    rows = bench_solvers([(solver("a"), 3), (solver("b"), 2), (solver("c"), 3)], arm, targets, warmup=1)
    timed = [name for name, n in calls if n == 3]
    assert [name for name, n in calls if n == 1] == ["a", "b", "c"]  # every warm-up comes first
    assert timed == ["a", "b", "c", "a", "b", "c", "a", "c"]  # turns, each solver within its runs
    assert [r["runs"] for r, _ in rows] == [3, 2, 3] and all(r["success"] == 1.0 for r, _ in rows)
    calls.clear()
    ((row, _),) = bench_solvers([(solver("d"), 3)], arm, targets, warmup=0, budget_s=0.0)
    assert row["runs"] == 1 and len(calls) == 1  # the budget stops it after the one run it always gets


def test_pytorch_kinematics_solves_the_chain_urdf() -> None:
    arm = chain_arm(3)
    _, targets = make_targets(arm, 4, seed=1)
    row, _ = bench_solver(pk_solver(arm, chain_urdf(3), EE_LINK, seed=0), arm, targets, runs=1, warmup=0)
    assert row["success"] >= 0.5


def test_the_bench_runs_every_dcmik_method_the_library_has() -> None:
    assert dcmik_solvers() == tuple(SOLVERS)
    for settings in (bench_settings.PANDA_SETTINGS, bench_settings.CHAIN_SETTINGS):
        assert [c.method for c in settings.values()] == list(SOLVERS)
        assert list(settings) == [f"dcmik-{m}" for m in SOLVERS]


def test_success_is_judged_at_the_solvers_own_tolerance() -> None:
    arm = urdf_arm(bench_settings.PANDA_URDF, bench_settings.PANDA_EE)
    q, targets = make_targets(arm, 6, seed=bench_settings.TARGET_SEED)
    off = q + 1e-4  # every joint 1e-4 rad off: well inside the bench's threshold, outside 1e-5 m / 1e-4 rad
    tight = bench_settings.tight_settings(arm, bench_settings.PANDA_SETTINGS)
    assert list(tight) == ["dcmik-exact-tight", "dcmik-lm-tight"]
    cfg = tight["dcmik-exact-tight"]
    assert np.isclose(cfg.pos_tol * arm.scale, 1e-5) and cfg.rot_tol == 1e-4
    assert cfg.iterations == bench_settings.PANDA_SETTINGS["dcmik-exact"].iterations
    assert evaluate(arm, off, targets).success.all()
    assert not evaluate(arm, off, targets, cfg.pos_tol, cfg.rot_tol).success.any()
    solver = dcmik_solver("dcmik-exact-tight", arm, cfg)
    assert (solver.pos_tol, solver.rot_tol) == (cfg.pos_tol, cfg.rot_tol)
    row, check = bench_solver(solver, arm, targets, runs=1, warmup=0)
    assert row["pos_tol"] == cfg.pos_tol and row["settings"]["rot_tol"] == 1e-4
    # the row's success is the tight check of its q, recomputed here independently
    assert row["success"] == evaluate(arm, solver.run(targets), targets, cfg.pos_tol, cfg.rot_tol).success_rate
    assert (check.pos_err[check.success] <= cfg.pos_tol).all()


def test_each_setting_choice_holds_the_bench_setting_once() -> None:
    """The validation comparison must contain the setting the bench rows use, exactly once per method."""
    for arm_name, settings in (
        ("franka_panda", bench_settings.PANDA_SETTINGS),
        ("chain40", bench_settings.CHAIN_SETTINGS),
    ):
        chosen: dict[str, int] = {}
        for method, changes in bench_settings.SETTING_CHOICES[arm_name]:
            base = settings[f"dcmik-{method}"]
            variant = SolveConfig(**{**base.to_json(), "lock": tuple(base.lock), **changes})
            chosen[method] = chosen.get(method, 0) + (variant == base)
        assert set(chosen.values()) == {1}, (arm_name, chosen)
    assert bench_settings.VALIDATION_SEED != bench_settings.TARGET_SEED


def test_chain_learned_rows_run_within_50_iterations() -> None:
    for name in ("dcmik-lm", "dcmik-gradient"):
        assert bench_settings.CHAIN_SETTINGS[name].iterations == 50


def _row(solver: str, arm: str = "franka_panda", success: float = 0.9, seconds: float = 1.0) -> dict:
    return {
        "arm": arm,
        "solver": solver,
        "targets": 10,
        "success": success,
        "seconds": seconds,
        "pos_err_median": 1e-4,
        "rot_err_median": 1e-4,
        "pos_err_p95": 1e-3,
        "rot_err_p95": 1e-3,
        "outside_limits": 0,
        "settings": {"iterations": 5},
    }


def test_report_renders_every_section() -> None:
    res = {
        "machine": {
            "date": "today",
            "cpu": "cpu",
            "cores": 2,
            "torch_threads": 1,
            "load_average_at_start": [0, 0, 0],
            "python": "3",
            "torch": "2",
            "pytorch_kinematics": "0",
            "pybullet": "3",
            "platform": "p",
            "cpu_during_run": {"busy_cores": 1.5, "steal": 0.25},
        },
        "criterion": {"pos_err_max_arm_lengths": 1e-3, "rot_err_max_rad": 0.01},
        "targets": {"count": 10, "seed": 0},
        "runs": 1,
        "ik": [
            _row("dcmik-exact"),
            _row("dcmik-lm", success=0.995, seconds=0.9),  # met: >= 99 % in <= pk's 1 s
            _row("dcmik-gradient", success=0.98, seconds=2.5),  # missed: slower than 2x pk
            _row("pytorch_kinematics"),
            {**_row("dcmik-lm-tight", success=0.5), "pos_tol": 7.6e-6, "rot_tol": 1e-4},
            _row("dcmik-exact", "chain40"),
            {**_row("dcmik-lm", "chain40", 1.0, 5.0), "settings": {"iterations": 50}},  # met
            {**_row("dcmik-gradient", "chain40", 0.98, 5.0), "settings": {"iterations": 50}},  # missed: 98 %
            _row("pytorch_kinematics", "chain40", 0.9, 10.0),
        ],
        "jacobian_every": [
            {"jacobian_every": k, "targets": 200, "success": 0.99, "seconds": 1.0, "pos_err_median": 1e-4}
            for k in (1, 3, 5)
        ],
        "settings": {
            "franka_panda": [
                {"method": "lm", "changes": {"patience": p}, "chosen": p == 5, "targets": 300, "success": 0.99}
                | {"seconds": 1.0, "pos_err_median": 1e-4}
                for p in (5, 10)
            ]
        },
        "fk_check": {"chain40_urdf": {"dcmik_urdf": 1e-15, "pytorch_kinematics": 1e-8}},
        "skipped": [{"arm": "chain40", "solver": "dcmik-lm", "reason": "no model"}],
        "training": [
            {"cell": c, "samples_per_s": 100.0, "batch": 128, "hidden": 72, "threads": 1, "joints": 20}
            for c in ("dcm", "torch-lstm")
        ]
        + [
            {
                "cell": "dcm",
                "model": "dcm",
                "processes": n,
                "samples_per_s": rate,
                "batch": 128,
                "per_process_batch": 128 // n,
                "threads": 1,
                "joints": 20,
                "train_rows": 1000,
                "busy_cores": 1.1 * n,
                "steal": 0.1 * (n - 1),
            }
            for n, rate in ((1, 1000.0), (2, 1500.0))  # 1.5x: missed
        ],
        "scaling": [
            {
                "joints": j,
                "dof": 3 * j,
                "targets": 10,
                "exact_s_per_iter": s,
                "gradient_s_per_iter": 0.02,
                "train_dcm_samples_per_s": rate,
                "train_torch_lstm_samples_per_s": 20.0,
            }
            for j, s, rate in ((40, 0.01, 100.0), (80, 0.03, 50.0))  # exact 3.0x: missed; training 2.0x: met
        ],
    }
    res["goals"] = bench_goals.goals(res)
    # issue 12's eight, then issue 21's (test below), all "not run" here: these rows lack roboticstoolbox
    assert [g["met"] for g in res["goals"]][:8] == [True, False, True, False, True, False, True, False]
    assert not any(g["met"] for g in res["goals"][8:])
    assert "3.00x" in res["goals"][5]["detail"] and "1.50x" in res["goals"][7]["detail"]
    res["startup"] = [{"command": "dcmik --version", "wall_s": 0.61, "cpu_s": 0.52, "runs": 5}]
    text = render(res)
    for heading in ("IK on the Franka Panda", "40-joint universal chain", "Training throughput", "Scaling", "Goals"):
        assert heading in text
    assert "## Start-up" in text and "| `dcmik --version` | 0.610 | 0.520 |" in text
    assert "jacobian_every" in text and "× one process" in text and "judged at 1e-05 m, 1e-04 rad" in text
    assert "How the settings were chosen" in text and "**patience=5**" in text and "patience=10 |" in text
    assert "25% of CPU time stolen" in text and "2.20 busy cores, 10% stolen" in res["goals"][7]["detail"]
    # the ddp rows stay out of the throughput ratio: dcm 100 vs torch-lstm 100
    assert "100 vs 100 samples/s = 1.00x" in res["goals"][4]["detail"]


def test_bench_writes_its_files(tmp_path: Path) -> None:
    assert bench.main(["--out", str(tmp_path), "--skip", "panda,chain,training,scaling", "--threads", "2"]) == 0
    assert (tmp_path / "bench.json").is_file() and (tmp_path / "README.md").is_file()


def test_pybullet_ids_name_the_arms_joints_and_links() -> None:
    from dcmik_cli.geometry.arms.pybullet import PyBulletArm, pb

    arm = urdf_arm(bench_settings.PANDA_URDF, bench_settings.PANDA_EE)
    with PyBulletArm(arm) as sim:
        ids = sim.ids
        info = [pb.getJointInfo(ids.body, j, physicsClientId=ids.client) for j in ids.joints]
        assert [i[1].decode() for i in info] == list(arm.joint_names)
        assert pb.getJointInfo(ids.body, ids.ee, physicsClientId=ids.client)[12].decode() == bench_settings.PANDA_EE
        assert ids.base == -1  # the Panda's base is the URDF's root
        R, p = sim.link_frame(ids.ee)
        pose = sim.poses(np.zeros((1, arm.dof)))[0]  # base at the world origin: the same frame
        np.testing.assert_allclose(p / arm.scale, pose[:3], atol=1e-12)
        np.testing.assert_allclose(R[:, 2], pose[3:6], atol=1e-12)


def test_the_chain_skip_reason_quotes_the_scaling_tables_training_speed() -> None:
    cost = {"lm": 2.5, "gradient": 0.25}
    reason = bench.chain_skip_reason(cost, 1000, [{"joints": 40, "train_dcm_samples_per_s": 700.0}])
    assert "at the 700 samples/s measured below, 140 epochs of 18,000 samples take 60 min" in reason
    assert "2.5 s per `lm` iteration" in reason and "0.25 s per plain `gradient`" in reason
    assert "1000 targets" in reason
    bare = bench.chain_skip_reason(cost, 1000, [{"joints": 20, "train_dcm_samples_per_s": 700.0}])
    assert "samples/s measured below" not in bare and "pretraining on shorter chains)" in bare


def test_latency_rows_of_dcmik_through_the_api() -> None:
    """The latency table's dcmik rows (pipelines/bench_latency.py) on a few calls: no bench extra needed."""
    from pipelines.bench_latency import latency_rows

    arm = urdf_arm(bench_settings.PANDA_URDF, bench_settings.PANDA_EE)
    rows = latency_rows(
        "franka_panda",
        arm,
        {"dcmik-exact": (bench_settings.PANDA_SETTINGS["dcmik-exact"], None)},
        False,
        calls=4,
        warmup=1,
    )
    assert [(r["solver"], r["start"]) for r in rows] == [("dcmik-exact", "near"), ("dcmik-exact", "random")]
    assert all(r["cpu_ms_per_call"] > 0 and r["calls"] == 4 for r in rows)
    assert rows[0]["success"] == 1.0


def test_anchors_solve_a_few_targets_on_the_panda_and_a_ur5() -> None:
    """roboticstoolbox's ik_LM and pinocchio (the bench extra; skipped without it) load the arm, agree
    with dcmik's kinematics (checked when they are built) and solve at the bench's and the tight standard."""
    import pytest

    pytest.importorskip("roboticstoolbox")
    pytest.importorskip("pinocchio")
    from pipelines.bench_anchors import anchor_solvers, ur5_arm, ur5_path
    from pipelines.bench_ik import TIGHT_POS_M, TIGHT_ROT
    from pipelines.bench_latency import latency_rows

    ur5 = ur5_arm() if ur5_path() else urdf_arm(Path(__file__).parent / "data" / "ur5.urdf", ee_link="tool0")
    for arm in (urdf_arm(bench_settings.PANDA_URDF, bench_settings.PANDA_EE), ur5):
        _, targets = make_targets(arm, 3, seed=bench_settings.TARGET_SEED)
        for tight in (None, (TIGHT_POS_M / arm.scale, TIGHT_ROT)):
            for row, check in bench_solvers(anchor_solvers(arm, 1, tight), arm, targets, warmup=1):
                assert check.outside_limits == 0 and row["success"] == 1.0, row
    rows = latency_rows("ur5", ur5, {}, True, calls=2, warmup=1)
    assert {r["solver"] for r in rows} == {"roboticstoolbox", "pinocchio"}


def test_issue_21_goals_judge_roboticstoolbox_latency_and_the_default_solve() -> None:
    rtb, tight = "roboticstoolbox", "roboticstoolbox-tight"
    ik = [
        _row("dcmik-exact", success=1.0, seconds=0.5),  # met: 100 % in half rtb's seconds
        _row(rtb, seconds=1.0),
        _row("dcmik-exact-tight", success=0.998, seconds=0.5),  # missed: 99.8 %
        _row(tight, seconds=1.0),
        _row("dcmik-lm", success=0.995, seconds=2.0),  # missed: twice rtb's seconds
        _row(bench_settings.DEFAULT_LABEL, success=0.99),  # met
        _row("dcmik-exact", "ur5", 1.0, 0.2),
        _row(rtb, "ur5", 1.0, 0.3),
        _row("dcmik-exact-tight", "ur5", 1.0, 0.4),  # missed: slower
        _row(tight, "ur5", 1.0, 0.3),
        _row(bench_settings.DEFAULT_LABEL, "ur5", success=0.985),  # missed
    ]
    latency = [
        {"arm": arm, "solver": s, "start": start, "cpu_ms_per_call": ms, "success": 1.0}
        for arm, s, start, ms in (
            ("franka_panda", "dcmik-exact", "near", 0.19),  # met: <= 0.2 ms, 1.9x
            ("franka_panda", rtb, "near", 0.1),
            ("franka_panda", "dcmik-exact", "random", 9.0),  # not judged: random starts
            ("franka_panda", "dcmik-lm", "near", 2.5),  # missed
            ("ur5", "dcmik-exact", "near", 0.15),  # missed: 7.5x rtb
            ("ur5", rtb, "near", 0.02),
        )
    ]
    startup = [
        {"command": "dcmik --version", "wall_s": 0.6, "cpu_s": 0.5, "runs": 5},
        {"command": "dcmik solve --urdf franka_panda/panda.urdf ...", "wall_s": 1.2, "cpu_s": 1.0, "runs": 5},
    ]
    goals = bench_goals.compiled_goals({"ik": ik, "latency": latency, "startup": startup})
    assert [g["met"] for g in goals] == [True, False, False, True, True, False, False, True, False, False, False]
    assert "one-target exact solve 1.20 s wall, 1.00 s CPU" in goals[10]["detail"]
    startup[1]["wall_s"] = 0.9
    assert bench_goals.compiled_goals({"startup": startup})[10]["met"]
    assert "99.9%" in goals[0]["goal"] and "99.8% in 0.50 s" in goals[1]["detail"]
    assert "2.00× its seconds" in goals[2]["detail"] and "7.50×" in goals[8]["detail"]
    assert "not run" in bench_goals.compiled_goals({})[0]["detail"]


def test_latency_goals_judge_each_row_against_roboticstoolbox_in_the_same_table() -> None:
    rtb = "roboticstoolbox"
    latency = [
        {"arm": arm, "solver": s, "start": start, "cpu_ms_per_call": ms, "success": 1.0}
        for arm, s, start, ms in (
            ("franka_panda", "dcmik-exact", "near", 0.03),  # met: 0.03 <= 0.04
            ("franka_panda", rtb, "near", 0.04),
            ("ur5", "dcmik-exact", "near", 0.03),  # missed: 1.5x
            ("ur5", rtb, "near", 0.02),
            ("franka_panda", "dcmik-lm", "near", 0.11),  # missed: > 0.1 ms
            ("franka_panda", "dcmik-exact", "random", 0.2),  # met
            ("franka_panda", rtb, "random", 0.3),
            ("franka_panda", "dcmik-lm", "random", 0.9),  # missed: 3x
            ("franka_panda", "dcmik-lm-exact-start", "random", 0.25),  # met: 0.25 <= 0.3
        )
    ]
    goals = bench_goals.latency_goals({"latency": latency})
    assert [g["met"] for g in goals] == [True, False, False, True, False, False, True]
    assert "`dcmik-lm-exact-start`" in goals[6]["goal"] and "0.83×" in goals[6]["detail"]
    assert "0.030 ms vs 0.020 ms = 1.50×" in goals[1]["detail"] and "0.110 ms" in goals[2]["detail"]
    assert goals[4]["detail"] == "not run" and "3.00×" in goals[5]["detail"]
    assert "<= 0.1 ms" in goals[2]["goal"] and "from a random start" in goals[5]["goal"]


def test_the_latency_section_prints_each_rows_settings_and_the_profile_of_one_call() -> None:
    from pipelines.bench_latency import latency_notes

    rows = [
        {"arm": "ur5", "solver": "dcmik-exact", "start": k, "settings": {"method": "exact", "restarts": 3}}
        for k in ("near", "random")
    ]
    rows.append({"arm": "ur5", "solver": "dcmik-lm", "start": "near", "settings": {"jacobian_every": 6}})
    stages = {
        "IK.solve": 20.0,
        "MetresSolve call": 14.5,
        "MetresSolve run": 12.0,
        "kernel (ctypes call, C solve)": 5.0,
        "empty ctypes call": 0.5,
    }
    prof = {"arm": "ur5", "solver": "dcmik-exact", "kind": "near", "stages_us": stages, "cprofile": []}
    text = "\n".join(latency_notes(rows, [prof, {"arm": "ur5"}]))  # a profile of the reference path: none
    assert "- ur5 `dcmik-exact` (near and random): method=exact, restarts=3" in text
    assert "- ur5 `dcmik-lm` (near): jacobian_every=6" in text
    assert "| whole `IK.solve` | 20.0 |" in text and "| API: checks, settings lookup, `IKSolution` | 8.0 |" in text
    assert "| buffer, struct | 7.0 |" in text and "| C solve | 4.5 |" in text
    assert "| (the answer's views, made when a field but `q` is first read) | 2.5 |" in text


def test_the_default_row_is_what_a_user_gets_without_asking() -> None:
    from dcmik_cli.solving.solvers.config import USER_LAZY_RESTARTS, USER_RESTARTS

    (config,) = bench_settings.DEFAULT_SETTINGS.values()
    assert config == SolveConfig(method="exact", restarts=USER_RESTARTS, lazy_restarts=USER_LAZY_RESTARTS)
    assert config != SolveConfig(method="exact")  # SolveConfig's own default is one start


def test_startup_rows_time_fresh_processes() -> None:
    """The start-up table's rows (pipelines/bench_startup.py) on one run of each command."""
    from pipelines.bench_startup import startup_rows

    rows = startup_rows(runs=1)
    assert [r["command"].split()[:2] for r in rows] == [["dcmik", "--version"], ["dcmik", "solve"]]
    assert all(r["wall_s"] > 0 and r["cpu_s"] > 0 and r["runs"] == 1 for r in rows)
