"""dcmik_cli.application.allocator: a training step's freed buffers are reused, not faulted in afresh (the kernel's
count of minor page faults, in a fresh process)."""

from __future__ import annotations

import subprocess
import sys

import pytest

PROBE = """
import resource, sys
import torch
torch.set_num_threads(1)
if sys.argv[1] == "keep":
    from dcmik_cli.application.allocator import keep_freed_memory
    assert keep_freed_memory() and keep_freed_memory()  # idempotent
from dcmik_cli.learning.model import ModelConfig, PoseModel
torch.manual_seed(0)
model = PoseModel(ModelConfig(step_width=3)).train()
u, y = torch.randn(256, 20, 3), torch.randn(256, 9)
def step():
    model.zero_grad(set_to_none=True)
    torch.nn.functional.mse_loss(model.core(u), y).backward()
for _ in range(3):
    step()
# the fewest faults of three blocks of steps: the kernel's own memory reclaim (DAMON on the 2-core
# machine) takes back idle pages now and then, in one block or another
blocks = []
for _ in range(3):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        step()
    blocks.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 5)
print(min(blocks))
"""


def faults(probe: str, mode: str) -> float:
    out = subprocess.run([sys.executable, "-c", probe, mode], capture_output=True, text=True, check=True)
    return float(out.stdout.split()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_training_steps_reuse_their_buffers_without_page_faults() -> None:
    # with the thresholds raised a training step faults next to nothing (measured 0-52 per step, the
    # fewest of three blocks). Since the compiled step kernels allocate fewer and smaller buffers,
    # glibc's default sometimes does as well and sometimes faults thousands of times per step
    # (measured 0-2,900), so it is no reference to compare with; what is held is the property itself.
    assert faults(PROBE, "keep") < 150
