"""The exact kernel alone in a tight loop, as pipelines/bench_latency.py's call_profile sets it up (the
ctypes call on a filled argument struct, the latency rows' targets, starts and settings): CPU us per call.

    PYTHONPATH=. .venv/bin/python reports/bench/studies/kernel_loop.py ARM KIND LOOPS

ARM ``franka_panda`` or ``ur5``, KIND ``near`` or ``random``, LOOPS rounds of the 100 targets; under
``perf record -e cpu-clock`` it shows where the kernel's time goes (latency_profile.txt).
"""

import ctypes
import sys
import time

import numpy as np

from dcmik_cli.application.api import IK
from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.geometry.units import pose9_to_metres
from dcmik_cli.kernels import fastkin
from pipelines.bench_anchors import ur5_arm
from pipelines.bench_ik import make_targets
from pipelines.bench_latency import LATENCY_SEED, _starts, config_for, dcmik_settings, latency_solvers
from pipelines.bench_settings import PANDA_EE, PANDA_SETTINGS, PANDA_URDF, UR5_SETTINGS

arm_name, kind, loops = sys.argv[1], sys.argv[2], int(sys.argv[3])
arm = ur5_arm() if arm_name == "ur5" else urdf_arm(PANDA_URDF, PANDA_EE)
config = config_for(
    latency_solvers(UR5_SETTINGS if arm_name == "ur5" else PANDA_SETTINGS, None)["dcmik-exact"][0], kind
)
calls = 100
q_true, targets = make_targets(arm, calls, LATENCY_SEED)
starts = np.ascontiguousarray(_starts(arm, q_true, kind, np.random.default_rng(LATENCY_SEED + 1)))
xyz, quat = pose9_to_metres(arm, targets.numpy())
poses = np.ascontiguousarray(np.concatenate([xyz, quat], axis=1))
ik, kw = IK(arm), dcmik_settings(arm, config)
ik.solve(poses[0], start=starts[0], **kw)
plan = next(p for p in ik._plans.values() if p is not None)
d = arm.dof
f, n, t = np.empty(d + 27), np.empty(5, dtype=np.int64), np.empty(2 * (config.iterations + 1))
args = fastkin.SolveArgs.from_buffer_copy(plan._args)
args.N, args.W, args.R, args.tlen = 1, 7, 1, config.iterations + 1
args.fb, args.nb, args.tb = f.ctypes.data, n.ctypes.data, t.ctypes.data
at_p, at_b, ref = poses.ctypes.data, starts.ctypes.data, ctypes.byref(args)
k = plan._kernel
t0 = time.process_time()
for _ in range(loops):
    for i in range(calls):
        args.targets, args.b = at_p + 56 * i, at_b + 8 * d * i
        k(ref)
print(f"{1e6 * (time.process_time() - t0) / (loops * calls):.2f} us per kernel call")
