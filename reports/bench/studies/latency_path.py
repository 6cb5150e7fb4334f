"""The API's per-call path: the bench's latency table (pipelines.bench_latency.latency_rows:
one target per call through each library's Python API, 100 calls, CPU time, solvers in turns call by call)
for the Panda and the UR5 with, in the same run, ``dcmik-exact (application path)``: the same calls through
``IK._reference_solve`` (application.run_solve), which is what ``IK.solve`` did before the per-call path.
Run from the repository root; writes latency_path.json beside this file:

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python reports/bench/studies/latency_path.py
"""

import json
import os
import time
from pathlib import Path

import torch

import pipelines.bench_latency as bench
from dcmik_cli.application.api import IK
from dcmik_cli.geometry.arms import urdf_arm
from pipelines.bench_anchors import ur5_arm
from pipelines.bench_settings import PANDA_SETTINGS, UR5_SETTINGS

torch.set_num_threads(1)
REFERENCE = "dcmik-exact (application path)"
per_call = bench.dcmik_calls


def through_the_application_layer(arm, config, model, targets, starts):
    call = per_call(arm, config, model, targets, starts)
    fast = IK.solve

    def one(i: int):
        IK.solve = IK._reference_solve  # this call only
        try:
            return call(i)
        finally:
            IK.solve = fast

    return one


out = {"load_before": os.popen("uptime").read().strip(), "latency": []}
t0 = time.time()
for label, arm, settings in (
    ("franka_panda", urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand"), PANDA_SETTINGS),
    ("ur5", ur5_arm(), UR5_SETTINGS),
):
    config = settings["dcmik-exact"]
    rows = {"dcmik-exact": (config, None), REFERENCE: (config, "reference")}
    bench.dcmik_calls = lambda a, c, m, t, s: (through_the_application_layer if m == "reference" else per_call)(
        a, c, None, t, s
    )
    out["latency"] += bench.latency_rows(label, arm, rows, True, calls=100, log=print)
bench.dcmik_calls = per_call
out["wall_seconds"] = round(time.time() - t0, 1)
out["load_after"] = os.popen("uptime").read().strip()
Path(__file__).with_name("latency_path.json").write_text(json.dumps(out, indent=2) + "\n")
