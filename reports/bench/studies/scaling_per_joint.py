"""The exact solve's cost per iteration per joint on universal-joint chains of 20 to 100 joints (make bench's
scaling measure, ``pipelines.bench.seconds_per_iteration``, 1,000 targets), two passes in one process: whether
the bench's 40 -> 80 joints ratio (goal <= 2.2x) has anything superlinear in it. Run from the repository root:

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python reports/bench/studies/scaling_per_joint.py
"""

import torch

from dcmik_cli.geometry.arms import chain_arm
from pipelines.bench import TARGET_SEED, seconds_per_iteration
from pipelines.bench_ik import make_targets

torch.set_num_threads(1)
arms = {}
for joints in (20, 40, 60, 80, 100):
    arm = chain_arm(joints)
    arms[joints] = (arm, make_targets(arm, 1000, TARGET_SEED)[1])
for _ in range(2):
    cost = {j: seconds_per_iteration(a, t, "exact", None, 10) * 1e3 / j for j, (a, t) in arms.items()}
    print("ms per iteration per joint: " + ", ".join(f"{j} joints {c:.3f}" for j, c in cost.items()), flush=True)
