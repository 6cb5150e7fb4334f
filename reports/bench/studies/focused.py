"""focused measurements (a full `make bench` could not finish on the shared host in time):
dcmik-exact against roboticstoolbox's ik_LM on 1,000 targets of the Panda and the UR5 at both
standards, taken in turns (pipelines.bench_ik.bench_solvers), then the single-call latency table
(pipelines.bench_latency) with pinocchio. Run from the repository root:

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python reports/bench/studies/focused.py
"""

import json
import os
import sys
import time
from pathlib import Path

import torch

from dcmik_cli.geometry.arms import urdf_arm
from pipelines.bench_anchors import rtb_solver, ur5_arm
from pipelines.bench_ik import TIGHT_POS_M, TIGHT_ROT, bench_solvers, dcmik_solver, make_targets
from pipelines.bench_latency import latency_rows
from pipelines.bench_settings import PANDA_SETTINGS, TARGET_SEED, UR5_SETTINGS, tight_settings

torch.set_num_threads(1)
out = {"note": "CPU shared with five other engineers (load average 14-16 on 2 cores)", "ik": [], "latency": []}
t0 = time.time()
for label, arm, settings in (
    ("franka_panda", urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand"), PANDA_SETTINGS),
    ("ur5", ur5_arm(), UR5_SETTINGS),
):
    _, targets = make_targets(arm, int(os.environ.get("TARGETS", 1000)), TARGET_SEED)
    tight = tight_settings(arm, {"dcmik-exact": settings["dcmik-exact"]})
    solvers = [
        (dcmik_solver("dcmik-exact", arm, settings["dcmik-exact"]), 2),
        (dcmik_solver("dcmik-exact-tight", arm, tight["dcmik-exact-tight"]), 2),
        (rtb_solver(arm), 2),
        (rtb_solver(arm, "roboticstoolbox-tight", TIGHT_POS_M / arm.scale, TIGHT_ROT), 2),
    ]
    for row, _ in bench_solvers(solvers, arm, targets, log=lambda m: print(m, file=sys.stderr, flush=True)):
        out["ik"].append({"arm": label, **row})
        print(f"{label} {row['solver']}: success {row['success']:.4f} in {row['seconds']:.3f} s", flush=True)
    dcmik = {"dcmik-exact": (settings["dcmik-exact"], None)}
    out["latency"] += latency_rows(label, arm, dcmik, True, calls=100, log=print)
out["wall_seconds"] = round(time.time() - t0, 1)
Path(__file__).with_name("focused.json").write_text(json.dumps(out, indent=2, default=str) + "\n")
