"""The route of a solve's arguments from ``cli/solve.py:solve`` to the loop, measured (docs/design.md §9.2).

One ``dcmik solve`` runs in this process under :func:`sys.setprofile`; every call from one dcmik module
into another, from the moment ``solve`` is entered until the solve's engine starts (the loop's ``solve``,
the compiled kernel's call or the plain library's), is an edge ``caller -> callee``. Reported per route:

- ``modules``: the dcmik modules the route enters (import-time code excluded);
- ``climbs``: edges into a higher layer than the caller's (a lower layer calling back up);
- ``returns``: edges into a module the route had already entered and left.

Routes: ``plant`` (``--urdf`` with ``--method exact --plant`` the same URDF: the arm and its plant) and
``model`` (``--model M.pt --method lm``). The layers are the package's folders; a checkout from before the
folders is read through :data:`OLD` (each old top-level module's layer), so one script measures both:

    PYTHONPATH=CHECKOUT python pipelines/route.py --out route.json
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ORDER = ("core", "kernels", "geometry", "data", "calibration", "learning", "solving", "application", "cli")
OLD = {  # a module at the package's top before the layers -> its layer now
    **dict.fromkeys(["fastcell", "fastkin", "kernelcache"], "kernels"),
    **dict.fromkeys(
        ["arms", "kinematics", "units", "urdf_checks", "joint_terms", "cosserat", "pcc", "soft_spec"], "geometry"
    ),
    **dict.fromkeys(["datasets", "measurements", "generate", "targets"], "data"),
    **dict.fromkeys(["calibration", "calibration_fit"], "calibration"),
    **dict.fromkeys(
        ["model", "recurrent", "residual", "checkpoint", "schedules", "training", "distributed", "soft_prior"],
        "learning",
    ),
    **dict.fromkeys(["solvers", "plants", "starts", "solutions", "tool"], "solving"),
    **dict.fromkeys(["application", "api", "evaluation", "figures", "report", "allocator"], "application"),
    "cli": "cli",
}
ENGINES = {("loop", "solve"), ("fast_exact", "exact_solve"), ("fast_exact", "plain_kernel")}


def layer(module: str) -> int:
    parts = module.split(".")[1:]
    head = parts[0] if parts else ""
    name = head if head in ORDER else OLD.get(head, "core")
    return ORDER.index(name)


def trace(argv: list[str]) -> list[tuple[str, str]]:
    """The edges ``(caller, callee)`` of ``dcmik argv`` between solve's entry and its engine's."""
    from dcmik_cli.cli.app import main

    edges: list[tuple[str, str]] = []
    state = {"on": False, "done": False}

    def profile(frame, event, arg):
        if event != "call" or state["done"]:
            return
        module = frame.f_globals.get("__name__", "")
        code = frame.f_code
        if not state["on"]:
            state["on"] = module.endswith("cli.solve") and code.co_name == "solve"
            return
        if not module.startswith("dcmik_cli") or code.co_name == "<module>":
            return
        caller = frame.f_back
        while caller is not None and not caller.f_globals.get("__name__", "").startswith("dcmik_cli"):
            caller = caller.f_back  # through a decorator's or the standard library's frames
        source = caller.f_globals["__name__"] if caller is not None else ""
        if source != module:
            edges.append((source, module))
        if (module.rsplit(".", 1)[-1], code.co_name) in ENGINES:
            state["done"] = True

    sys.setprofile(profile)
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # the solve's table is not the report
            main(argv)
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise
    finally:
        sys.setprofile(None)
    return edges


def measure(edges: list[tuple[str, str]]) -> dict:
    entered: list[str] = []
    climbs = returns = 0
    for caller, callee in edges:
        if layer(callee) > layer(caller):
            climbs += 1
        if callee in entered:
            returns += 1
        else:
            entered.append(callee)
    return {"modules": len(entered), "climbs": climbs, "returns": returns, "edges": len(edges), "path": entered}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    urdf = "franka_panda/panda.urdf"
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        run = [sys.executable, "-m", "dcmik_cli"]
        env = dict(os.environ)
        subprocess.run(
            [*run, "gen-data", "--chain", "3", "--samples", "300", "--out", str(t / "d.parquet")],
            check=True,
            env=env,
            capture_output=True,
        )
        train = ["train", "--data", str(t / "d.parquet"), "--epochs", "1", "--blocks", "2", "--cells", "2"]
        subprocess.run([*run, *train, "--out", str(t / "m.pt")], check=True, env=env, capture_output=True)
        routes = {
            "plant": ["solve", "--urdf", urdf, "--ee-link", "panda_hand", "--method", "exact", "--plant", urdf,
                      "--plant-ee-link", "panda_hand", "--random", "4", "--iterations", "20",
                      "--out", str(t / "p.csv")],
            "model": ["solve", "--model", str(t / "m.pt"), "--method", "lm", "--random", "4", "--iterations", "20",
                      "--out", str(t / "m.csv")],
        }  # fmt: skip
        result = {name: measure(trace(argv)) for name, argv in routes.items()}
    import dcmik_cli

    result["package"] = str(Path(dcmik_cli.__file__).parent)
    Path(args.out).write_text(json.dumps(result, indent=1))
    for name in routes:
        r = result[name]
        print(f"{name}: {r['modules']} modules, {r['climbs']} climbs, {r['returns']} returns ({r['edges']} edges)")


if __name__ == "__main__":
    main()
