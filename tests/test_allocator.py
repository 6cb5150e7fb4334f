"""dcmik_cli.allocator: a training step's freed buffers are reused, not faulted in afresh (the kernel's
count of minor page faults, in a fresh process each way)."""

from __future__ import annotations

import subprocess
import sys

import pytest

PROBE = """
import resource, sys
import torch
torch.set_num_threads(1)
if sys.argv[1] == "keep":
    from dcmik_cli.allocator import keep_freed_memory
    assert keep_freed_memory() and keep_freed_memory()  # idempotent
from dcmik_cli.model import ModelConfig, PoseModel
torch.manual_seed(0)
model = PoseModel(ModelConfig(step_width=3)).train()
u, y = torch.randn(256, 20, 3), torch.randn(256, 9)
def step():
    model.zero_grad(set_to_none=True)
    torch.nn.functional.mse_loss(model.core(u), y).backward()
for _ in range(3):
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    step()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_training_steps_reuse_their_buffers_without_page_faults() -> None:
    def faults_per_step(mode: str) -> float:
        out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
        return float(out.stdout.split()[-1])

    plain, kept = faults_per_step("plain"), faults_per_step("keep")
    # measured: 1,000-3,500 faults per step by default, 0-140 with the thresholds raised (the kernel's
    # own memory reclaim still takes back a few pages now and then)
    assert plain > 200, plain
    assert kept < plain / 3, (kept, plain)
