"""Two builds of ``fastkin.cpp`` in one process, taken in turns: lm's row Jacobian (``net_jacobian``,
200 rows a call) and the bench's 1,000 Panda lm targets (bench settings), on make bench's Panda model.

Each folder holds a ``fastkin.cpp`` and the ``fastcell.cpp`` it includes; the script builds each under
its own library name (``dcmik_fastkin_A`` / ``_B``) and points ``dcmik_cli.kernels.fastkin`` at one or the other
between calls, so both meet the same spells of a shared host (separate processes disagreed by 50 %).
The rest of dcmik (the pool's fastcell kernels included) is the checkout's. Run from the repository root:

    mkdir -p /tmp/srcA && git show c1571e8:dcmik_cli/kernels/fastkin.cpp > /tmp/srcA/fastkin.cpp \\
      && git show c1571e8:dcmik_cli/kernels/fastcell.cpp > /tmp/srcA/fastcell.cpp
    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python reports/bench/studies/ab_jacobian.py /tmp/srcA dcmik_cli
"""

import shutil
import sys
import time
from pathlib import Path

import torch

from dcmik_cli.geometry.arms import urdf_arm
from dcmik_cli.kernels import fastcell, fastkin
from dcmik_cli.solving.solvers import SolveConfig, fast_exact, solve
from pipelines.bench import load_model
from pipelines.bench_ik import evaluate, make_targets
from pipelines.bench_settings import PANDA_EE, PANDA_SETTINGS, PANDA_URDF, TARGET_SEED

torch.set_num_threads(1)
builds = {}
for label, folder in (("A", sys.argv[1]), ("B", sys.argv[2])):
    out = Path(f"/tmp/dcmik_ab_{label}")
    out.mkdir(exist_ok=True)
    src = (Path(folder) / "fastkin.cpp").read_text()
    for macro in ("TORCH_LIBRARY", "TORCH_LIBRARY_IMPL"):
        src = src.replace(f"{macro}(dcmik_fastkin,", f"{macro}(dcmik_fastkin_{label},")
    (out / "fastkin.cpp").write_text(src)
    shutil.copy(Path(folder) / "fastcell.cpp", out / "fastcell.cpp")
    flags = ["-O3", *fastcell.cpu_flags()]
    library = fastcell.load_extension(f"dcmik_ab_{label}", out / "fastkin.cpp", flags, (out / "fastcell.cpp",))
    builds[label] = (getattr(torch.ops, f"dcmik_fastkin_{label}"), library)


def use(label: str) -> None:
    ops, library = builds[label]
    fastkin._state.update(ops=ops, library=library)
    fastkin._state.pop("cdll", None)


arm = urdf_arm(PANDA_URDF, PANDA_EE)
model, _ = load_model(Path("out/bench/panda-model.pt"), arm)
net = fast_exact.model_tensors(model, arm.dof, SolveConfig(method="lm"))
q = torch.rand(200, arm.dof, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 4 - 2
targets = make_targets(arm, 1000, TARGET_SEED)[1]
config = PANDA_SETTINGS["dcmik-lm"]
J = {label: builds[label][0].net_jacobian(q, net) for label in "AB"}
print(f"max |J_A - J_B| {(J['A'] - J['B']).abs().max().item():.2e} (largest entry {J['A'].abs().max().item():.2f})")
for label in "AB":
    use(label)
    r = solve(arm, targets, config, model=model)
    success = evaluate(arm, r.q, targets).success_rate
    print(f"{label}: lm success {success:.4f}, mean iterations {r.iterations.mean():.2f}")
jac: dict[str, list[float]] = {"A": [], "B": []}
for turn in range(150):
    for label in "AB" if turn % 2 else "BA":
        t0 = time.perf_counter()
        builds[label][0].net_jacobian(q, net)
        jac[label].append((time.perf_counter() - t0) / len(q) * 1e6)
lm: dict[str, list[float]] = {"A": [], "B": []}
for turn in range(8):
    for label in "AB" if turn % 2 else "BA":
        use(label)
        t0 = time.process_time()
        solve(arm, targets, config, model=model)
        lm[label].append(time.process_time() - t0)


def quartiles(xs: list[float]) -> str:
    s = sorted(xs)
    return f"p25 {s[len(s) // 4]:.3g} median {s[len(s) // 2]:.3g} p75 {s[3 * len(s) // 4]:.3g}"


for label in "AB":
    print(f"{label}: row Jacobian us {quartiles(jac[label])} | 1,000-target lm solve CPU s {quartiles(lm[label])}")
print(f"B/A per pair: row Jacobian {quartiles([b / a for a, b in zip(jac['A'], jac['B'], strict=True)])}")
print(f"B/A per pair: lm solve {quartiles([b / a for a, b in zip(lm['A'], lm['B'], strict=True)])}")
