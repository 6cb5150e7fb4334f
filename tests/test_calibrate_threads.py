"""The calibration fit runs on one BLAS thread in a fresh process too: scipy's own OpenBLAS, loaded by the
fit's first ``least_squares``, must be under the thread limit (threadpoolctl limits only the libraries
loaded when the limit is entered; two threads on two busy cores made the trust region's SVD 50 times
slower, ``dcmik calibrate`` 17-38 s where 3 s do)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json, sys
import numpy as np, torch
assert "scipy.optimize" not in sys.modules and "scipy.linalg" not in sys.modules
from threadpoolctl import threadpool_info
import dcmik_cli.calibration.fit as fit_module
from dcmik_cli.calibration.calibrate import CalibrationConfig, MeasuredPoses, calibration_chain
from dcmik_cli.geometry.arms import resolve_urdf_path

chain = calibration_chain(resolve_urdf_path("franka_panda/panda.urdf").read_text(), "panda_hand", None, "t")
q = np.random.default_rng(0).uniform(-1.0, 1.0, size=(80, 7))
theta = np.random.default_rng(1).normal(size=chain.n_params) * 1e-3
with torch.no_grad():
    R, p = chain.end_effector(torch.from_numpy(theta), torch.from_numpy(q))
seen = []
inner = fit_module._fit
def spy(*args):
    out = inner(*args)
    seen.append({i["filepath"]: i["num_threads"] for i in threadpool_info() if i["internal_api"] == "openblas"})
    return out
fit_module._fit = spy
fit_module.fit(chain, MeasuredPoses(q, R.numpy(), p.numpy()), CalibrationConfig(terms="geometric", iterations=3))
print(json.dumps(seen[0]))
"""


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: every BLAS runs one thread anyway")
def test_the_fit_limits_scipys_blas_loaded_by_the_fit() -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("OPENBLAS_NUM_THREADS", None)
    env.pop("OMP_NUM_THREADS", None)
    run = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, cwd=REPO)
    assert run.returncode == 0, run.stderr
    threads = json.loads(run.stdout.strip().splitlines()[-1])
    assert any("scipy_openblas" in path and "64_" not in path for path in threads), threads  # scipy's own
    assert set(threads.values()) == {1}, threads
