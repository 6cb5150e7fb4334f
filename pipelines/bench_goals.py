"""The bench's goals and its plain-language analysis, both read from one run's results only.

:func:`goals` judges every goal met or missed with its numbers; :func:`analysis` reads the profiles and
the goals. Both take the finished results of :func:`pipelines.bench.main` (what ``bench.json`` holds) and
change nothing in them; :mod:`pipelines.bench_report` renders them.
"""

from __future__ import annotations

from typing import Any

from pipelines.bench_report import STAGES as PROFILED_STAGES
from pipelines.bench_settings import CHAIN_ITERATIONS, DEFAULT_LABEL, LM_JACOBIAN_EVERY, tight_label
from pipelines.bench_startup import STARTUP_GOAL_S


def _goal(goal: str, met: bool, detail: str, **extra: Any) -> dict[str, Any]:
    return {"goal": goal, "met": bool(met), "detail": detail, **extra}


def _percent(x: float) -> str:
    """99 % as ``99%``, 99.9 % as ``99.9%``."""
    return f"{x:.1%}".replace(".0%", "%")


def _solve_goal(
    rows: dict[str, dict[str, Any]], name: str, success: float, ref: str, factor: float, where: str, extra: str = ""
) -> dict[str, Any]:
    """``name`` ≥ ``success`` in at most ``factor`` × the seconds of ``ref`` (same arm, same targets)."""
    times = "" if factor == 1 else f"{factor:g}× "
    goal = f"{where} `{name}` >= {_percent(success)}{extra} in at most {times}`{ref}`'s seconds"
    r, pk = rows.get(name), rows.get(ref)
    if r is None or pk is None:
        return _goal(goal, False, f"not run ({name if r is None else ref} missing)")
    ok_s, ok_t = r["success"] >= success, r["seconds"] <= factor * pk["seconds"]
    detail = (
        f"{r['success']:.1%} in {r['seconds']:.2f} s vs `{ref}` {pk['success']:.1%} in {pk['seconds']:.2f} s "
        f"(success {'met' if ok_s else 'missed'}, time {'met' if ok_t else 'missed'}: "
        f"{r['seconds'] / max(pk['seconds'], 1e-12):.2f}× its seconds)"
    )
    return _goal(goal, ok_s and ok_t, detail, solver=name)


def goals(results: dict[str, Any]) -> list[dict[str, Any]]:
    """goals, every one met or missed with its numbers, all from this run."""
    ik = results.get("ik", [])
    panda = {r["solver"]: r for r in ik if r["arm"] == "franka_panda"}
    chain = {r["solver"]: r for r in ik if r["arm"] == "chain40"}
    pk = "pytorch_kinematics"
    out = [
        _solve_goal(panda, "dcmik-lm", 0.99, pk, 1.0, "Panda:"),
        _solve_goal(panda, "dcmik-gradient", 0.97, pk, 2.0, "Panda:"),
    ]
    for name in ("dcmik-lm", "dcmik-gradient"):
        g = _solve_goal(chain, name, 0.99, pk, 1.0, "chain40:", f" within {CHAIN_ITERATIONS} iterations")
        r = chain.get(name)
        if r is not None and int(r["settings"].get("iterations", 0)) > CHAIN_ITERATIONS:
            g["met"], g["detail"] = False, g["detail"] + f"; ran {r['settings']['iterations']} iterations"
        out.append(g)
    # throughput rows (bench_train.py) carry no `processes`; the torchrun rows do
    tr = {r["cell"]: r["samples_per_s"] for r in results.get("training", []) if "processes" not in r}
    goal = "DCM training >= 1.0x torch.nn.LSTM samples/s (20-joint chain)"
    if "dcm" in tr and "torch-lstm" in tr:
        ratio = tr["dcm"] / tr["torch-lstm"]
        out.append(_goal(goal, ratio >= 1.0, f"{tr['dcm']:,.0f} vs {tr['torch-lstm']:,.0f} samples/s = {ratio:.2f}x"))
    else:
        out.append(_goal(goal, False, "not run"))
    sc = {r["joints"]: r for r in results.get("scaling", [])}
    for what, cost in (
        ("exact solve", lambda r: r.get("exact_s_per_iter")),
        ("DCM training", lambda r: 1.0 / r["train_dcm_samples_per_s"] if r.get("train_dcm_samples_per_s") else None),
    ):
        goal = f"{what} cost from 40 to 80 joints <= 2.2x (scaling table)"
        a, b = (cost(sc[j]) if j in sc else None for j in (40, 80))
        if a and b:
            unit = "ms per iteration (1,000 targets)" if what == "exact solve" else "ms per sample"
            detail = f"{a * 1e3:.3g} -> {b * 1e3:.3g} {unit} = {b / a:.2f}x"
            out.append(_goal(goal, b / a <= 2.2, detail))
        else:
            out.append(_goal(goal, False, "not run (the scaling table lacks 40 or 80 joints)"))
    rows = [r for r in results.get("training", []) if "processes" in r]
    ddp = {r["processes"]: r["samples_per_s"] for r in rows if r.get("batch_mode", "per process") == "per process"}
    same = {r["processes"]: r["samples_per_s"] for r in rows if r.get("batch_mode") == "global"}
    goal = "2-process training (torchrun) >= 1.6x one process (20-joint chain, batch 128 per process)"
    if 1 in ddp and 2 in ddp:
        ratio = ddp[2] / ddp[1]
        detail = f"{ddp[2]:,.0f} vs {ddp[1]:,.0f} samples/s = {ratio:.2f}x"
        two = next(r for r in rows if r["processes"] == 2 and r.get("batch_mode", "per process") == "per process")
        if two.get("busy_cores") is not None:
            detail += f"; the 2-process run got {two['busy_cores']:.2f} busy cores, {100 * two['steal']:.0f}% stolen"
        if 1 in same and 2 in same:
            detail += (
                f" (one global batch of 128 cut in two: {same[2]:,.0f} vs {same[1]:,.0f} = {same[2] / same[1]:.2f}x)"
            )
        out.append(_goal(goal, ratio >= 1.6, detail))
    else:
        out.append(_goal(goal, False, "not run"))
    return out + compiled_goals(results) + latency_goals(results)


LM_NEAR_MS = 0.1  # dcmik-lm's one call near a seed, CPU ms


def latency_goals(results: dict[str, Any]) -> list[dict[str, Any]]:
    """goals of the single-call latency against roboticstoolbox's in the same table: near a seed
    ``dcmik-exact`` at most its CPU time per call (both arms) and ``dcmik-lm`` at most 0.1 ms; from a
    random start both at most its, and lm begun at exact's answer (``--exact-start``) too."""
    rtb, out = "roboticstoolbox", []
    rows = {(r["arm"], r["solver"], r["start"]): r for r in results.get("latency", [])}
    cases = [
        ("franka_panda", "Panda:", "dcmik-exact", "near"),
        ("ur5", "UR5:", "dcmik-exact", "near"),
        ("franka_panda", "Panda:", "dcmik-lm", "near"),
        ("franka_panda", "Panda:", "dcmik-exact", "random"),
        ("ur5", "UR5:", "dcmik-exact", "random"),
        ("franka_panda", "Panda:", "dcmik-lm", "random"),
        ("franka_panda", "Panda:", "dcmik-lm-exact-start", "random"),
    ]
    for arm, where, solver, start in cases:
        r, ref = rows.get((arm, solver, start)), rows.get((arm, rtb, start))
        at = "near a seed" if start == "near" else "from a random start"
        if solver == "dcmik-lm" and start == "near":
            goal = f"{where} `{solver}` one call {at} <= {LM_NEAR_MS:g} ms of CPU"
            ok = r is not None and r["cpu_ms_per_call"] <= LM_NEAR_MS
            out.append(_goal(goal, ok, f"{r['cpu_ms_per_call']:.3f} ms" if r else "not run"))
            continue
        goal = f"{where} `{solver}` one call {at} <= `{rtb}`'s CPU time"
        if r is None or ref is None:
            out.append(_goal(goal, False, "not run"))
            continue
        ms, theirs = r["cpu_ms_per_call"], ref["cpu_ms_per_call"]
        detail = f"{ms:.3f} ms vs {theirs:.3f} ms = {ms / max(theirs, 1e-12):.2f}×"
        out.append(_goal(goal, ms <= theirs, detail))
    return out


def compiled_goals(results: dict[str, Any]) -> list[dict[str, Any]]:
    """goals: dcmik against roboticstoolbox's compiled ``ik_LM`` on the same targets, the
    single-call latency, the default solve (``dcmik solve`` without ``--restarts``) and the start-up."""
    rtb, out = "roboticstoolbox", []
    for arm, where in (("franka_panda", "Panda:"), ("ur5", "UR5:")):
        rows = {r["solver"]: r for r in results.get("ik", []) if r["arm"] == arm}
        out.append(_solve_goal(rows, "dcmik-exact", 0.999, rtb, 1.0, where))
        out.append(_solve_goal(rows, tight_label("dcmik-exact"), 0.999, tight_label(rtb), 1.0, where))
        if arm == "franka_panda":
            out.append(_solve_goal(rows, "dcmik-lm", 0.99, rtb, 1.0, where))
        r = rows.get(DEFAULT_LABEL)
        goal = f"{where} `{DEFAULT_LABEL}` (`dcmik solve`'s and `IK.solve`'s defaults: no `--restarts`) >= 99%"
        out.append(_goal(goal, bool(r) and r["success"] >= 0.99, f"{r['success']:.1%}" if r else "not run"))
    near = {(r["arm"], r["solver"]): r for r in results.get("latency", []) if r["start"] == "near"}
    for arm, where in (("franka_panda", "Panda:"), ("ur5", "UR5:")):
        r, ref = near.get((arm, "dcmik-exact")), near.get((arm, rtb))
        goal = f"{where} `dcmik-exact` one call near a solution <= 0.2 ms of CPU and <= 5× `{rtb}`'s"
        if r is None or ref is None:
            out.append(_goal(goal, False, "not run"))
        else:
            ms, ratio = r["cpu_ms_per_call"], r["cpu_ms_per_call"] / max(ref["cpu_ms_per_call"], 1e-12)
            detail = f"{ms:.3f} ms vs `{rtb}` {ref['cpu_ms_per_call']:.3f} ms = {ratio:.2f}×"
            out.append(_goal(goal, ms <= 0.2 and ratio <= 5.0, detail))
    r = near.get(("franka_panda", "dcmik-lm"))
    goal = "Panda: `dcmik-lm` one call near a solution <= 2 ms of CPU"
    out.append(
        _goal(goal, bool(r) and r["cpu_ms_per_call"] <= 2.0, f"{r['cpu_ms_per_call']:.3f} ms" if r else "not run")
    )
    out.append(_startup_goal(results.get("startup") or []))
    return out


def _startup_goal(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """start-up <= 1 s wall: ``dcmik --version``, the one-target exact solve and, where the bench had its Panda
    model, the one-target lm solve of its export (pipelines/bench_startup.py); the ``.pt``'s row is not judged."""
    goal = f"start-up <= {STARTUP_GOAL_S:g} s wall: `dcmik --version` and a one-target exact solve (fresh processes)"
    judged = [r for r in rows if r.get("judged", True)]
    if any("--model" in r["command"] for r in judged):
        goal = goal.replace(" and a one-target exact solve", ", a one-target exact solve and an exported model's lm")
    if len(judged) < 2:
        return _goal(goal, False, "not run")

    def name(command: str) -> str:
        if "--model" in command:
            return "the exported model's one-target lm solve"
        return "the one-target exact solve" if command.startswith("dcmik solve") else f"`{command}`"

    detail = "; ".join(f"{name(r['command'])} {r['wall_s']:.2f} s wall, {r['cpu_s']:.2f} s CPU" for r in judged)
    reference = [r for r in rows if not r.get("judged", True)]
    detail += "".join(f"; the .pt's (torch, not judged) {r['wall_s']:.2f} s wall" for r in reference)
    return _goal(goal, all(r["wall_s"] <= STARTUP_GOAL_S for r in judged), detail + f" (median of {rows[0]['runs']})")


def analysis(results: dict[str, Any]) -> list[str]:
    """Plain-language reading of the profiles and of the goals, from this run's numbers only."""
    lines: list[str] = []
    prof = results.get("profiles", {})
    for p in prof.get("solvers", []):
        st = p.get("stages", {})
        parts = [
            f"{v['share']:.0%} in {PROFILED_STAGES[k]}" for k, v in sorted(st.items(), key=lambda kv: -kv[1]["cum_s"])
        ]
        lines.append(f"- `{p['solver']}` ({p['what']}): " + ", ".join(parts[:3]) + ".")
    lm_prof = next((p for p in prof.get("solvers", []) if p["solver"] == "dcmik-lm"), None)
    if lm_prof is not None:
        jac = lm_prof.get("stages", {}).get("ops.py:jacobian")
        share = f"{jac['share']:.0%} of its time" if jac else "a share too small to list"
        lines.append(
            "- `dcmik-lm` takes the learned model's Jacobian in one pass (`PoseModel.jacobian`: all nine "
            "output rows through one batched reverse sweep, or forward-mode tangents for short arms: "
            f"`PoseModel.jacobian_mode`), only for accepted steps, and a solved target stops all its rows; the "
            f"Jacobian now costs {share} in the profile above."
        )
    je = results.get("jacobian_every")
    if je:
        text = ", ".join(f"K={r['jacobian_every']}: {r['success']:.1%} in {r['seconds']:.2f} s" for r in je)
        lines.append(
            f"- `lm` with a fresh Jacobian every K accepted steps (Broyden updates between), "
            f"{je[0]['targets']} Panda targets: {text}; the Panda rows run K={LM_JACOBIAN_EVERY} "
            "(chosen before this run by success first, then seconds)."
        )
    panda = {r["solver"]: r for r in results.get("ik", []) if r["arm"] == "franka_panda"}
    model = (results.get("models") or {}).get("franka_panda")
    for name, want in (("dcmik-lm", 0.99), ("dcmik-gradient", 0.97)):
        r = panda.get(name)
        if r and r["success"] < want and model:
            lines.append(
                f"- `{name}` reaches {r['success']:.1%} (goal {want:.0%}): its steps follow the learned model, "
                f"trained within the bench's budget ({model['epochs']} epochs, validation pose MSE "
                f"{model['val_mse']:.2g}); with feedback the error is the true one, so a row converges where "
                "the model points roughly the right way, but not from every start."
            )
    tight = {k: v for k, v in panda.items() if k.endswith("-tight")}
    if tight:
        text = ", ".join(f"`{k}` {v['success']:.1%} in {v['seconds']:.2f} s" for k, v in tight.items())
        lines.append(f"- At 1e-5 m and 1e-4 rad (solved and judged at that tolerance): {text}.")
    if "training" in prof:
        t = prof["training"]
        d, ref = t["dcm"], t["torch-lstm"]
        lines.append(
            f"- Training (20 joints, batch {t['batch']}): a forward + backward step of the fused DCM model "
            f"(step kernels: {results['machine'].get('fastcell', 'unknown')}) is "
            f"{d['ops_per_step']} operator calls and {d['cpu_ms_per_step']} ms of CPU under the profiler, "
            f"torch.nn.LSTM's {ref['ops_per_step']} calls and {ref['cpu_ms_per_step']} ms (the profiler's own "
            "cost per call inflates the side with more calls; the throughput table is measured without it)."
        )
    return lines
