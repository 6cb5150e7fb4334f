"""The latency rows and the profile of one call, before and after the per-call path was trimmed, in turns.

Run from the repository root; ``BEFORE`` is a tree of the commit before, with this repository's ``.venv`` linked in
and after's ``pipelines/bench_latency.py`` copied there for its profile (which reads only ``IK.solve`` and the
plan's ``_kernel`` and ``_args``), less its import of the new settings::

    mkdir /tmp/before && git archive f2db5c4 | tar -x -C /tmp/before && ln -s $PWD/.venv /tmp/before/.venv
    sed '/^from pipelines.bench_settings import LATENCY_EXACT/d' pipelines/bench_latency.py \
        > /tmp/before/pipelines/bench_latency_new.py
    PANDA_MODEL=/path/to/panda-model.pt .venv/bin/python reports/bench/studies/latency_ab.py /tmp/before 3 /tmp/ab

Each turn runs, in fresh processes, before's latency rows as before's bench ran them (its
``latency_rows``, its ``LATENCY_LM``), after's (``python -m pipelines.bench_latency``), then the profile of
one call (after's ``call_profile``): before's code and after's at before's latency settings (exact 7 lazy
restarts, lm a fresh Jacobian every step), and after's at its own; the JSON of each lands in the output
folder and the medians are printed.
"""

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

OLD_ROWS = """
import dataclasses, json, sys
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.learning.checkpoint import load_checkpoint
from pipelines.bench_anchors import ur5_arm
from pipelines.bench_latency import latency_rows
from pipelines.bench_settings import LATENCY_LM, PANDA_EE, PANDA_SETTINGS, PANDA_URDF, UR5_SETTINGS
lm = dataclasses.replace(PANDA_SETTINGS["dcmik-lm"], **LATENCY_LM)
model = load_checkpoint(sys.argv[1]).model
panda = {"dcmik-exact": (PANDA_SETTINGS["dcmik-exact"], None), "dcmik-lm": (lm, model)}
rows = latency_rows("franka_panda", urdf_arm(PANDA_URDF, PANDA_EE), panda, True)
rows += latency_rows("ur5", ur5_arm(), {"dcmik-exact": (UR5_SETTINGS["dcmik-exact"], None)}, True)
json.dump({"latency": rows}, open(sys.argv[2], "w"))
"""
PROFILE = """
import json, sys
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.learning.checkpoint import load_checkpoint
from pipelines.bench_anchors import ur5_arm
from pipelines.bench_settings import PANDA_EE, PANDA_SETTINGS, PANDA_URDF, UR5_SETTINGS
import dataclasses
from MODULE import latency_profiles
model = load_checkpoint(sys.argv[1]).model
if sys.argv[3] == "old":
    lm = dataclasses.replace(PANDA_SETTINGS["dcmik-lm"], start_pool=0, jacobian_every=1)
    panda = {"dcmik-exact": (PANDA_SETTINGS["dcmik-exact"], None), "dcmik-lm": (lm, model)}
    ur5 = {"dcmik-exact": (UR5_SETTINGS["dcmik-exact"], None)}
else:
    from MODULE import latency_solvers
    panda, ur5 = latency_solvers(PANDA_SETTINGS, model), latency_solvers(UR5_SETTINGS, None)
both = ("near", "random")
out = latency_profiles("franka_panda", urdf_arm(PANDA_URDF, PANDA_EE), panda, kinds=both)
out += latency_profiles("ur5", ur5_arm(), ur5, kinds=both)
json.dump({"latency_profile": out}, open(sys.argv[2], "w"))
"""


def run(tree: Path, code: list[str], out: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    subprocess.run([str(tree / ".venv/bin/python"), *code], cwd=tree, env=env, check=True, capture_output=True)
    assert out.exists(), out


def main() -> None:
    before, turns, folder = Path(sys.argv[1]).resolve(), int(sys.argv[2]), Path(sys.argv[3])
    after, model = Path.cwd(), str(Path(os.environ.get("PANDA_MODEL", "out/bench/panda-model.pt")).resolve())
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(turns):
        run(before, ["-c", OLD_ROWS, model, str(folder / f"rows_before_{k}.json")], folder / f"rows_before_{k}.json")
        args = ["-m", "pipelines.bench_latency", "--panda-model", model, "--repeats", "1"]
        run(after, [*args, "--json", str(folder / f"rows_after_{k}.json")], folder / f"rows_after_{k}.json")
        profiles = (
            ("before", before, "pipelines.bench_latency_new", "old"),
            ("after-old-settings", after, "pipelines.bench_latency", "old"),
            ("after", after, "pipelines.bench_latency", "new"),
        )
        for tag, tree, module, settings in profiles:
            out = folder / f"profile_{tag}_{k}.json"
            run(tree, ["-c", PROFILE.replace("MODULE", module), model, str(out), settings], out)
    rows: dict[tuple[str, ...], dict[str, list[float]]] = {}
    stages: dict[tuple[str, ...], dict[str, list[dict[str, float]]]] = {}
    for k in range(turns):
        for tag in ("before", "after"):
            for r in json.loads((folder / f"rows_{tag}_{k}.json").read_text())["latency"]:
                by = rows.setdefault((r["arm"], r["solver"], r["start"]), {})
                by.setdefault(tag, []).append(r["cpu_ms_per_call"])
        for tag, *_ in profiles:
            for p in json.loads((folder / f"profile_{tag}_{k}.json").read_text())["latency_profile"]:
                if "stages_us" in p:
                    stages.setdefault((p["arm"], p["solver"], p["kind"]), {}).setdefault(tag, []).append(p["stages_us"])
    for key, by in rows.items():
        print(" ".join(key), " ".join(f"{t} {statistics.median(v):.4f} {v}" for t, v in by.items()))
    for key, by in stages.items():
        medians = {t: {n: round(statistics.median(s[n] for s in v), 1) for n in v[0]} for t, v in by.items()}
        print(" ".join(key), json.dumps(medians))


if __name__ == "__main__":
    main()
