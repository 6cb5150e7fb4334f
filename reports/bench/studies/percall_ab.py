"""A/B of the per-call exact solve (IK.solve, one Panda pose near its seed, 1,000 calls, CPU time per call):
two checkouts in turns, e.g. before and after the C entry points took one struct (49b2298):

    PYTHONPATH=CHECKOUT .venv/bin/python reports/bench/studies/percall_ab.py
"""

import sys, time, json
import numpy as np, torch
torch.set_num_threads(1)
from dcmik_cli.application.api import IK
from dcmik_cli.geometry.arms import urdf_arm
arm = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
ik = IK(arm)
rng = np.random.default_rng(0)
q = arm.sample_joints(200, rng)
from dcmik_cli.geometry.units import pose9_to_metres
with torch.no_grad():
    p9 = arm.forward_kinematics(torch.as_tensor(q)).numpy()
xyz, quat = pose9_to_metres(arm, p9)
poses = np.hstack([xyz, quat])
seeds = q + 0.05 * rng.standard_normal(q.shape)
seeds = np.clip(seeds, arm.lower, arm.upper)
for i in range(20):
    ik.solve(poses[i], start=seeds[i], method="exact")
ts = []
for rep in range(5):
    for i in range(200):
        t = time.process_time()
        ik.solve(poses[i], start=seeds[i], method="exact")
        ts.append(time.process_time() - t)
ts = np.array(ts) * 1e3
print(json.dumps({"median_ms": float(np.median(ts)), "p10_ms": float(np.percentile(ts, 10))}))
