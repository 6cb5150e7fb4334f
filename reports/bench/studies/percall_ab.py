"""A/B of the per-call exact solve (IK.solve, one Panda pose near its seed, 1,000 calls, CPU time per call):
two checkouts in turns, e.g. before and after the C entry points took one struct (49b2298):

    PYTHONPATH=CHECKOUT .venv/bin/python reports/bench/studies/percall_ab.py
"""

import json
import time

import numpy as np
import torch

from dcmik_cli.application.api import IK
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.geometry.units import pose9_to_metres

torch.set_num_threads(1)
arm = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
ik = IK(arm)
rng = np.random.default_rng(0)
q = arm.sample_joints(200, rng)
with torch.no_grad():
    xyz, quat = pose9_to_metres(arm, arm.forward_kinematics(torch.as_tensor(q)).numpy())
poses = np.hstack([xyz, quat])
seeds = np.clip(q + 0.05 * rng.standard_normal(q.shape), arm.lower, arm.upper)
for i in range(20):  # warm-up: the settings' fixed work, the library loaded
    ik.solve(poses[i], start=seeds[i], method="exact")
ts = []
for _ in range(5):
    for i in range(200):
        t = time.process_time()
        ik.solve(poses[i], start=seeds[i], method="exact")
        ts.append(time.process_time() - t)
ms = np.array(ts) * 1e3
print(json.dumps({"median_ms": float(np.median(ms)), "p10_ms": float(np.percentile(ms, 10))}))
