"""One Panda target per call near a solution (a 0.05 rad offset), 100 calls: CPU ms per call of
``dcmik_cli.solving.solvers.solve`` (the core) and of ``IK.solve`` (min of 3 rounds), then, with an argument
(a pstats sort key), IK.solve's cProfile. Run from the repository root:

    OMP_NUM_THREADS=1 .venv/bin/python reports/bench/studies/profile_call.py tottime
"""

import cProfile
import pstats
import sys
import time

import numpy as np
import torch

from dcmik_cli.application.api import IK
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.solving.solvers import SolveConfig, solve

torch.set_num_threads(1)
arm = urdf_arm("franka_panda/panda.urdf", ee_link="panda_hand")
ik = IK(arm)
q, p9 = arm.random_targets(300, np.random.default_rng(5))
xyz, quat = ik.fk(q)
poses = np.concatenate([xyz, quat], 1)
near = np.clip(q + np.random.default_rng(1).normal(0, 0.05, q.shape), *arm.limits())
config = SolveConfig(
    method="exact", restarts=7, lazy_restarts=True, patience=5, iterations=200, seed=1, rot_tol=0.01, pos_tol=1e-3
)
t9 = [torch.from_numpy(p9[i : i + 1]) for i in range(300)]
st = [torch.from_numpy(near[i]) for i in range(300)]
kw = {"method": "exact", "restarts": 7, "patience": 5, "iterations": 200, "seed": 1, "rot_tol": 0.01}


def api(i: int):
    return ik.solve(poses[i], start=near[i], pos_tol_m=1e-3 * arm.scale, **kw)


def per_call(label: str, f, n: int = 100) -> None:
    for i in range(20):
        f(200 + i)
    rounds = []
    for _ in range(3):
        t0 = time.process_time()
        for i in range(n):
            f(i)
        rounds.append((time.process_time() - t0) / n * 1e3)
    print(f"{label}: {min(rounds):.3f} ms/call (min of 3 x {n}; all {[round(r, 3) for r in rounds]})")


per_call("solvers.solve (core)", lambda i: solve(arm, t9[i], config, start=st[i]))
per_call("IK.solve (API)", api)
print("converged", np.mean([api(i).converged[0] for i in range(100)]))
if len(sys.argv) > 1:
    profile = cProfile.Profile()
    profile.enable()
    for i in range(100):
        api(i)
    profile.disable()
    pstats.Stats(profile).sort_stats(sys.argv[1]).print_stats(20)
