"""Single-call latency for `make bench`: one target per call through each library's Python
API, as code that calls IK in a control loop does, timed in CPU time (``time.process_time``) over
``calls`` calls after a warm-up; the solvers take turns call by call, so each meets the same spells of
a shared host.

Two kinds of start: ``near`` (a known solution moved by a small random offset, about what the previous
cycle of a control loop hands over: a few iterations) and ``random`` (uniform within the limits).
dcmik goes through :class:`dcmik_cli.application.api.IK` (``exact``, and ``lm`` with a learned model), with the
bench's settings for one call per target (:func:`latency_solvers`: ``LATENCY_EXACT``, ``LATENCY_LM`` of
:mod:`pipelines.bench_settings`, one per start kind where they differ) and its tolerances, passed as a caller
writes them (the settings that differ from the defaults, the keywords made once); both take IK.solve's
per-call path: one compiled call, the settings' fixed work done once per IK. Each row records its
keywords, which the report prints. roboticstoolbox and pinocchio as in :mod:`pipelines.bench_anchors`.
Success is judged by the bench's one check (:func:`pipelines.bench_ik.evaluate`). :func:`call_profile`
takes one call apart for the report.

``python -m pipelines.bench_latency [--profile] [--repeats N]`` runs these rows alone (a minute), in
rounds, and prints their medians.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dcmik_cli.geometry.arms import Arm
from dcmik_cli.geometry.units import pose9_to_metres
from dcmik_cli.solving.solvers import SolveConfig
from pipelines.bench_ik import POS_TOL, ROT_TOL, evaluate, make_targets
from pipelines.bench_settings import LATENCY_EXACT, LATENCY_LM, LATENCY_LM_EXACT_START

NEAR_OFFSET = 0.05  # rad (or m): the standard deviation of the near start's offset from a solution
LATENCY_SEED = 2121
LM_EXACT_START = "dcmik-lm-exact-start"  # lm begun at the exact solve's answer (--exact-start)

OneCall = Callable[[int], np.ndarray]  # call i -> q (dof,)


def _starts(arm: Arm, q_true: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    lo, hi = arm.limits()
    if kind == "near":
        return np.clip(q_true + rng.normal(0.0, NEAR_OFFSET, q_true.shape), lo, hi)
    return arm.sample_joints(len(q_true), rng)


def dcmik_settings(arm: Arm, config: SolveConfig, every: bool = False) -> dict[str, Any]:
    """``IK.solve``'s keywords for the bench's settings and tolerances (the start aside): those a caller
    writes, the settings that differ from SolveConfig's defaults (``every``: all of them)."""
    skip = ("method", "restarts", "seed", "iterations", "trace", "trace_q", "lock", "pos_tol")
    default = {f.name: f.default for f in dataclasses.fields(SolveConfig)}
    options = {
        k: v
        for k, v in config.to_json().items()
        if k not in skip and (every or k == "lazy_restarts" or v != default.get(k, not v))
    }
    given = {"restarts": config.restarts, "iterations": config.iterations, "seed": config.seed}
    return {"method": config.method, **given, "pos_tol_m": POS_TOL * arm.scale, **options, "rot_tol": ROT_TOL}


def dcmik_calls(arm: Arm, config: SolveConfig, model: Any, targets: torch.Tensor, starts: np.ndarray) -> OneCall:
    """``IK.solve`` of one pose per call, the bench's settings and tolerances (the keywords made once, as
    a control loop that passes the same settings every cycle makes them; checked once to finish to the
    same settings as every field given)."""
    from dcmik_cli.application.api import IK

    ik = IK(arm, model)
    xyz, quat = pose9_to_metres(arm, targets.numpy())
    poses = np.concatenate([xyz, quat], axis=1)
    kw = dcmik_settings(arm, config)
    a, b = (ik.solve(poses[0], start=starts[0], **k) for k in (kw, dcmik_settings(arm, config, every=True)))
    if a.meta["solver"] != b.meta["solver"]:
        raise AssertionError(f"the latency keywords finish otherwise: {a.meta['solver']} != {b.meta['solver']}")
    return lambda i: ik.solve(poses[i], start=starts[i], **kw).q[0]


def rtb_calls(arm: Arm, targets: torch.Tensor, starts: np.ndarray) -> OneCall:
    from pipelines.bench_anchors import Rtb, _frames, rtb_tol

    r, T, tol = Rtb(arm), _frames(arm, targets), rtb_tol(arm, POS_TOL, ROT_TOL)
    return lambda i: r.solve(T[i], starts[i], tol)


def pinocchio_calls(arm: Arm, targets: torch.Tensor, starts: np.ndarray) -> OneCall:
    from pipelines.bench_anchors import Pin, _frames

    p, T, rng = Pin(arm), _frames(arm, targets), np.random.default_rng(0)
    return lambda i: p.solve(T[i], starts[i], POS_TOL * arm.scale, ROT_TOL, rng)


def latency_solvers(settings: dict[str, SolveConfig], model: Any) -> dict[str, tuple[Any, Any]]:
    """The latency rows' dcmik solvers of an arm's bench settings (``dcmik-<method>`` -> SolveConfig):
    exact with :data:`~pipelines.bench_settings.LATENCY_EXACT`, lm (where there is a model) with
    :data:`~pipelines.bench_settings.LATENCY_LM`, one setting per start kind, and lm begun at exact's answer
    (:data:`LM_EXACT_START`, :data:`~pipelines.bench_settings.LATENCY_LM_EXACT_START`)."""
    out: dict[str, tuple[Any, Any]] = {
        "dcmik-exact": (dataclasses.replace(settings["dcmik-exact"], **LATENCY_EXACT), None)
    }
    if model is not None and "dcmik-lm" in settings:
        for name, per_kind in (("dcmik-lm", LATENCY_LM), (LM_EXACT_START, LATENCY_LM_EXACT_START)):
            out[name] = ({k: dataclasses.replace(settings["dcmik-lm"], **v) for k, v in per_kind.items()}, model)
    return out


def config_for(config: SolveConfig | dict[str, SolveConfig], kind: str) -> SolveConfig:
    """A latency row's settings: one for both start kinds, or one per kind (``{"near": ..., "random": ...}``)."""
    return config[kind] if isinstance(config, dict) else config


def latency_rows(
    arm_label: str,
    arm: Arm,
    dcmik: dict[str, tuple[SolveConfig | dict[str, SolveConfig], Any]],
    anchors: bool,
    calls: int = 100,
    warmup: int = 5,
    log: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """``{arm, solver, start, cpu_ms_per_call, success, calls[, settings]}`` for every solver and start kind.
    ``dcmik``: bench row name -> (settings (:func:`config_for`), model or None); ``settings``: the
    keywords of its ``IK.solve`` call; ``anchors``: add roboticstoolbox and pinocchio."""
    q_true, targets = make_targets(arm, calls + warmup, LATENCY_SEED)
    rows = []
    for kind in ("near", "random"):
        starts = _starts(arm, q_true, kind, np.random.default_rng(LATENCY_SEED + 1))
        configs = {name: config_for(config, kind) for name, (config, _) in dcmik.items()}
        fns = {name: dcmik_calls(arm, configs[name], model, targets, starts) for name, (_, model) in dcmik.items()}
        if anchors:
            fns["roboticstoolbox"] = rtb_calls(arm, targets, starts)
            fns["pinocchio"] = pinocchio_calls(arm, targets, starts)
        for fn in fns.values():
            for i in range(warmup):
                fn(calls + i)
        cpu = dict.fromkeys(fns, 0.0)
        qs: dict[str, list[np.ndarray]] = {name: [] for name in fns}
        for i in range(calls):  # in turns, call by call
            for name, fn in fns.items():
                t0 = time.process_time()
                q = fn(i)
                cpu[name] += time.process_time() - t0
                qs[name].append(q)
        for name in fns:
            check = evaluate(arm, np.array(qs[name]), targets[:calls])
            row = {
                "arm": arm_label,
                "solver": name,
                "start": kind,
                "cpu_ms_per_call": round(1e3 * cpu[name] / calls, 4),
                "success": round(check.success_rate, 4),
                "calls": calls,
            }
            if name in configs:
                kw = dcmik_settings(arm, configs[name])
                row["settings"] = {k: float(f"{v:.5g}") if isinstance(v, float) else v for k, v in kw.items()}
            rows.append(row)
            if log is not None:
                ms = row["cpu_ms_per_call"]
                log(f"  latency {arm_label} {name} {kind}: {ms:.3f} ms/call, success {row['success']}")
    return rows


def latency_profiles(
    arm_label: str,
    arm: Arm,
    dcmik: dict[str, tuple[SolveConfig | dict[str, SolveConfig], Any]],
    reps: int = 5,
    kinds: tuple[str, ...] = ("near",),
) -> list[dict[str, Any]]:
    """:func:`call_profile` of every dcmik latency row of the start ``kinds``, for the report: near a seed,
    where the call's own work is most of it (from a random start the C solve is; there the stages, each a
    difference of two loops over solves of uneven cost, are within its noise)."""
    return [
        {"arm": arm_label, **call_profile(arm, config_for(config, kind), model, kind, reps=reps)}
        for name, (config, model) in dcmik.items()
        if name != LM_EXACT_START  # two compiled calls, each the exact's and the lm's rows' own
        for kind in kinds
    ]


def _per_call_us(fn: OneCall, calls: int, reps: int) -> float:
    """CPU microseconds per call, the least of ``reps`` rounds of ``calls`` calls (a shared host's other
    work only adds, and the stages are told apart by differences)."""
    rounds = []
    for _ in range(reps):
        t0 = time.process_time()
        for i in range(calls):
            fn(i)
        rounds.append(1e6 * (time.process_time() - t0) / calls)
    return min(rounds)


def call_profile(
    arm: Arm, config: SolveConfig, model: Any, kind: str, calls: int = 100, reps: int = 9, top: int = 8
) -> dict[str, Any]:
    """Where one ``IK.solve`` call of the latency rows goes (``kind``: ``near`` or ``random``), each stage
    alone in a tight loop over the rows' targets (CPU µs per call, median of ``reps`` rounds): the whole call;
    the per-call path's compiled call with its buffers (``fast_exact.MetresSolve.run``, as ``IK.solve`` makes
    it: the answer's views wait until a field other than ``q`` is read), and with its answer; the kernel
    alone (the :mod:`ctypes` call on a filled argument struct: the C solve); an empty ctypes call (the
    kernel's refusal of zero targets). Their differences are the API's checks and answer, the buffers and
    result, the C solve. Then cProfile's functions with the most own time over the same calls (the least
    of ``reps`` rounds each)."""
    import cProfile
    import ctypes
    import io
    import pstats

    from dcmik_cli.application.api import IK
    from dcmik_cli.kernels import fastkin

    q_true, targets = make_targets(arm, calls, LATENCY_SEED)
    starts = np.ascontiguousarray(_starts(arm, q_true, kind, np.random.default_rng(LATENCY_SEED + 1)))
    xyz, quat = pose9_to_metres(arm, targets.numpy())
    poses = np.ascontiguousarray(np.concatenate([xyz, quat], axis=1))
    ik, kw = IK(arm, model), dcmik_settings(arm, config)

    def whole(i: int) -> Any:
        return ik.solve(poses[i], start=starts[i], **kw)

    whole(0)
    plans = [p for p in ik._plans.values() if p is not None]
    if not plans:  # the reference path: nothing compiled to take apart
        return {}
    plan, d = plans[0], arm.dof
    rows, views = [poses[i : i + 1] for i in range(calls)], [starts[i : i + 1] for i in range(calls)]
    f, n, t = np.empty(d + 27), np.empty(5, dtype=np.int64), np.empty(2 * (config.iterations + 1))
    args = fastkin.SolveArgs.from_buffer_copy(plan._args)
    args.N, args.W, args.R, args.tlen = 1, 7, 1, config.iterations + 1
    args.fb, args.nb, args.tb = f.ctypes.data, n.ctypes.data, t.ctypes.data
    at_p, at_b, ref = poses.ctypes.data, starts.ctypes.data, ctypes.byref(args)
    empty = fastkin.SolveArgs.from_buffer_copy(args)
    empty.N, empty_ref = 0, ctypes.byref(empty)

    def kernel(i: int) -> Any:
        args.targets, args.b = at_p + 56 * i, at_b + 8 * d * i
        return plan._kernel(ref)

    stages = {
        "IK.solve": whole,
        "MetresSolve call": lambda i: plan(rows[i], views[i]),
        "MetresSolve run": lambda i: plan.run(rows[i], views[i]),  # the call without its answer (IK.solve's)
        "kernel (ctypes call, C solve)": kernel,
        "empty ctypes call": lambda i: plan._kernel(empty_ref),
    }
    us = {name: _per_call_us(fn, calls, reps) for name, fn in stages.items()}
    least: dict[Any, float] = {}  # each function's own time, the least of reps rounds (as the stages)
    for _ in range(reps):
        pr = cProfile.Profile()
        pr.enable()
        for i in range(calls):
            whole(i)
        pr.disable()
        for k, v in pstats.Stats(pr, stream=io.StringIO()).stats.items():  # type: ignore[attr-defined]
            least[k, v[1]] = min(least.get((k, v[1]), v[2]), v[2])
    own = sorted(least.items(), key=lambda kv: -kv[1])[:top]
    functions = [
        {"function": f"{Path(k[0]).name}:{k[2]}", "calls": n / calls, "own_us": 1e6 * t / calls} for (k, n), t in own
    ]
    return {"kind": kind, "solver": f"dcmik-{config.method}", "stages_us": us, "cprofile": functions, "calls": calls}


def profile_lines(profiles: list[dict[str, Any]]) -> list[str]:
    """The report's table of :func:`call_profile`'s stages, one column per profile."""
    profiles = [p for p in profiles if "stages_us" in p]
    if not profiles:
        return []
    head = [f"{p.get('arm', '')} `{p['solver']}` {p['kind']}".strip() for p in profiles]
    lines = ["| stage (CPU µs per call) | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    parts = [
        ("whole `IK.solve`", lambda s: s["IK.solve"]),
        ("API: checks, settings lookup, `IKSolution`", lambda s: s["IK.solve"] - s["MetresSolve run"]),
        ("buffer, struct", lambda s: s["MetresSolve run"] - s["kernel (ctypes call, C solve)"]),
        (
            "(the answer's views, made when a field but `q` is first read)",
            lambda s: s["MetresSolve call"] - s["MetresSolve run"],
        ),
        ("C solve", lambda s: s["kernel (ctypes call, C solve)"] - s["empty ctypes call"]),
        ("ctypes call", lambda s: s["empty ctypes call"]),
    ]
    for label, value in parts:
        lines.append(f"| {label} | " + " | ".join(f"{value(p['stages_us']):.1f}" for p in profiles) + " |")
    return lines


def latency_notes(rows: list[dict[str, Any]], profiles: list[dict[str, Any]]) -> list[str]:
    """The report's lines under the latency table: each dcmik row's settings (the keywords of its call)
    and the profile of one call (:func:`profile_lines`, :func:`call_profile`'s cProfile)."""
    lines = ["Settings: the keywords of each dcmik call (the start aside), as a control loop passes them:", ""]
    said: dict[tuple[str, str, str], list[str]] = {}
    for r in rows:
        if "settings" in r:
            text = ", ".join(f"{k}={v}" for k, v in r["settings"].items())
            said.setdefault((r["arm"], r["solver"], text), []).append(r["start"])
    lines += [f"- {arm} `{solver}` ({' and '.join(kinds)}): {text}" for (arm, solver, text), kinds in said.items()]
    table = profile_lines(profiles)
    if not table:
        return lines
    lines += [
        "",
        "One call near a seed taken apart (`pipelines/bench_latency.py`'s `call_profile`): each stage alone in "
        "a tight loop over the same targets, CPU µs per call, the least of 5 rounds of 100 calls, the stages "
        "told apart by differences (so less than the table's calls, which meet the caches the other libraries' "
        "turns left; from a random start the C solve is most of a call). Before and after the per-call path "
        "was trimmed: `reports/bench/studies/latency_profile.txt`.",
        "",
        *table,
        "",
    ]
    for p in profiles:
        if "cprofile" in p:
            top = ", ".join(f"`{f['function']}` {f['own_us']:.1f}" for f in p["cprofile"][:5])
            lines.append(f"- cProfile, {p['arm']} `{p['solver']}` {p['kind']} (own µs per call): {top}")
    return lines


def main(argv: list[str] | None = None) -> None:
    """The latency rows alone, ``repeats`` times, and their medians (a quick look between bench runs)."""
    import argparse
    import json
    import statistics

    from dcmik_cli.geometry.arms import urdf_arm
    from pipelines.bench_anchors import ur5_arm
    from pipelines.bench_settings import PANDA_EE, PANDA_SETTINGS, PANDA_URDF, UR5_SETTINGS

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--panda-model", default="out/bench/panda-model.pt")
    ap.add_argument("--calls", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--arms", default="franka_panda,ur5")
    ap.add_argument("--no-anchors", action="store_true")
    ap.add_argument("--rows", action=argparse.BooleanOptionalAction, default=True, help="the latency rows")
    ap.add_argument("--profile", action="store_true", help="and the profile of one call (call_profile)")
    ap.add_argument("--json", help="write the rows and profiles there")
    args = ap.parse_args(argv)
    from dcmik_cli.learning.checkpoint import load_checkpoint

    arms = []
    if "franka_panda" in args.arms:
        model = load_checkpoint(args.panda_model).model if args.panda_model else None
        arms.append(("franka_panda", urdf_arm(PANDA_URDF, PANDA_EE), latency_solvers(PANDA_SETTINGS, model)))
    if "ur5" in args.arms:
        arms.append(("ur5", ur5_arm(), latency_solvers(UR5_SETTINGS, None)))
    runs: dict[tuple[str, str, str], list[float]] = {}
    rows: list[dict[str, Any]] = []
    profiles: list[dict[str, Any]] = []
    for _ in range(args.repeats):  # the arms in turns, each round
        for label, arm, dcmik in arms:
            if args.rows:
                new = latency_rows(label, arm, dcmik, not args.no_anchors, calls=args.calls)
                rows += new
                for r in new:
                    runs.setdefault((r["arm"], r["solver"], r["start"]), []).append(r["cpu_ms_per_call"])
            if args.profile:
                profiles += latency_profiles(label, arm, dcmik)
    for (label, name, kind), ms in runs.items():
        print(f"{label:13s} {name:16s} {kind:7s} median {statistics.median(ms):.4f} ms  runs {json.dumps(ms)}")
    print("\n".join(latency_notes(rows[: len(runs)], profiles)))
    if args.json:
        Path(args.json).write_text(json.dumps({"latency": rows, "latency_profile": profiles}, indent=1))


if __name__ == "__main__":
    main()
