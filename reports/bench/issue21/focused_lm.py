"""Issue 21's dcmik-lm measurements on the Panda (a 30-epoch model, `dcmik train --epochs 30 --seed 0`
on `dcmik gen-data --samples 20000 --seed 0`: shorter-trained than make bench's 100 epochs), beside
roboticstoolbox, taken in turns, then the single-call latency of dcmik-lm and dcmik-exact. Run from
the repository root after training out/bench/panda-model.pt:

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python reports/bench/issue21/focused_lm.py
"""

import json
import sys
from pathlib import Path

import torch

from dcmik_cli.arms import urdf_arm
from pipelines.bench import load_model
from pipelines.bench_anchors import rtb_solver
from pipelines.bench_ik import bench_solvers, dcmik_solver, make_targets
from pipelines.bench_latency import latency_rows
from pipelines.bench_settings import PANDA_SETTINGS, TARGET_SEED

torch.set_num_threads(1)
arm = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
model, info = load_model(Path("out/bench/panda-model.pt"), arm)
out = {"note": "CPU shared with five other engineers", "model": info, "ik": [], "latency": []}
_, targets = make_targets(arm, 1000, TARGET_SEED)
solvers = [(dcmik_solver("dcmik-lm", arm, PANDA_SETTINGS["dcmik-lm"], model), 1), (rtb_solver(arm), 1)]
for row, _ in bench_solvers(solvers, arm, targets, log=lambda m: print(m, file=sys.stderr, flush=True)):
    out["ik"].append({"arm": "franka_panda", **row})
    print(f"{row['solver']}: success {row['success']:.4f} in {row['seconds']:.3f} s", flush=True)
dcmik = {"dcmik-lm": (PANDA_SETTINGS["dcmik-lm"], model), "dcmik-exact": (PANDA_SETTINGS["dcmik-exact"], None)}
out["latency"] = latency_rows("franka_panda", arm, dcmik, True, calls=100, log=print)
Path(__file__).with_name("focused_lm.json").write_text(json.dumps(out, indent=2, default=str) + "\n")
