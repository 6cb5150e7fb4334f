"""dcmik-lm measurements on the Panda (make bench's 100-epoch model, `dcmik train --epochs 100
--seed 0` on `dcmik gen-data --samples 20000 --seed 0`), beside roboticstoolbox, taken in turns; then
the single-call latency of dcmik-lm with its loop in one compiled call (``fastkin.cpp``'s ``lm_solve``,
the default for up to ``fast_exact.LM_MAX_TARGETS`` targets) and, as before it, through the Python
loop, each beside dcmik-exact, roboticstoolbox and pinocchio. Run from the repository root after
training out/bench/panda-model.pt:

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python reports/bench/studies/focused_lm.py
"""

import json
import os
import sys
from pathlib import Path

import torch

from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.solving.solvers import fast_exact
from pipelines.bench import load_model
from pipelines.bench_anchors import rtb_solver
from pipelines.bench_ik import bench_solvers, dcmik_solver, make_targets
from pipelines.bench_latency import latency_rows
from pipelines.bench_settings import PANDA_SETTINGS, TARGET_SEED

torch.set_num_threads(1)
arm = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
model, info = load_model(Path("out/bench/panda-model.pt"), arm)
load = os.getloadavg()
out = {"note": f"CPU shared with other engineers' work (load average {load[0]:.1f} at the start)", "model": info}
out["ik"], out["latency"] = [], {}
_, targets = make_targets(arm, 1000, TARGET_SEED)
solvers = [(dcmik_solver("dcmik-lm", arm, PANDA_SETTINGS["dcmik-lm"], model), 2), (rtb_solver(arm), 2)]
for row, _ in bench_solvers(solvers, arm, targets, log=lambda m: print(m, file=sys.stderr, flush=True)):
    out["ik"].append({"arm": "franka_panda", **row})
    print(f"{row['solver']}: success {row['success']:.4f} in {row['seconds']:.3f} s", flush=True)
dcmik = {"dcmik-lm": (PANDA_SETTINGS["dcmik-lm"], model), "dcmik-exact": (PANDA_SETTINGS["dcmik-exact"], None)}
limit = fast_exact.LM_MAX_TARGETS
for variant, most in (("lm_solve kernel", limit), ("Python loop (before)", 0)):
    fast_exact.LM_MAX_TARGETS = most
    print(f"latency, dcmik-lm through the {variant}:", flush=True)
    out["latency"][variant] = latency_rows("franka_panda", arm, dcmik, True, calls=100, log=print)
fast_exact.LM_MAX_TARGETS = limit
out["load_average_end"] = round(os.getloadavg()[0], 1)
Path(__file__).with_name("focused_lm.json").write_text(json.dumps(out, indent=2, default=str) + "\n")
