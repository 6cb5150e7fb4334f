"""The compiled step kernels (dcmik_cli/kernels/fastcell.py) against the pure-torch steps they replace.

The rest of the suite (hand-written equations, gradcheck, Jacobians against autograd and central
differences) runs through the kernels wherever they build; here each result is also compared with
the pure-torch path on the same weights, and the switch between them is checked."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from dcmik_cli.kernels import fastcell
from dcmik_cli.learning.model import ModelConfig, PoseModel
from dcmik_cli.learning.recurrent.fused import fast_ops


@pytest.fixture
def pure(monkeypatch: pytest.MonkeyPatch):
    """Runs a callable with the compiled kernels switched off (``DCMIK_FASTCELL=0``)."""

    def run(fn, *args):
        with monkeypatch.context() as m:
            m.setenv("DCMIK_FASTCELL", "0")
            assert fast_ops(torch.zeros(1)) is None
            return fn(*args)

    return run


def model(cell: str, dtype: torch.dtype, step_width: int = 3, blocks: int = 5, cells: int = 2) -> PoseModel:
    torch.manual_seed(3)
    m = PoseModel(ModelConfig(cell=cell, blocks=blocks, cells=cells, step_width=step_width)).to(dtype)
    with torch.no_grad():  # links and peepholes far from their small initial values
        for p in m.parameters():
            p.add_(0.4 * torch.randn_like(p))
    return m


def train_grads(m: PoseModel, u: torch.Tensor, target: torch.Tensor) -> list[torch.Tensor]:
    m.zero_grad(set_to_none=True)
    x = u.clone().requires_grad_(True)
    y = m.core(x)
    ((y - target) ** 2).sum().backward()
    return [y.detach(), x.grad, *(p.grad for p in m.parameters())]


@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None, reason="no C++ compiler")
def test_kernels_build_where_a_compiler_is() -> None:
    # with a compiler the kernels must build: otherwise every speed claim in reports/bench is void
    assert fastcell.ops() is not None, fastcell.build_error()
    assert fast_ops(torch.zeros(1)) is not None
    assert fast_ops(torch.zeros(1, dtype=torch.float16)) is None  # other dtypes: the pure-torch steps


needs_kernels = pytest.mark.kernels(fastcell.ops() is not None, "the compiled cell kernels did not build")


@needs_kernels
@pytest.mark.parametrize("cell", ["dcm", "lstm"])
@pytest.mark.parametrize("steps", [1, 2, 6])
def test_training_gradients_equal_the_pure_torch_steps(cell: str, steps: int, pure) -> None:
    m = model(cell, torch.float64)
    u = torch.randn(7, steps, 3, dtype=torch.float64)
    target = torch.randn(7, 9, dtype=torch.float64)
    fast, slow = train_grads(m, u, target), pure(train_grads, m, u, target)
    for a, b in zip(fast, slow, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)


@needs_kernels
@pytest.mark.parametrize("cell", ["dcm", "lstm"])
@pytest.mark.parametrize("mode", ["reverse", "forward"])
@pytest.mark.parametrize("step_width", [1, 3])
def test_jacobians_equal_the_pure_torch_steps(cell: str, mode: str, step_width: int, pure) -> None:
    m = model(cell, torch.float64, step_width=step_width)
    q = torch.randn(5, 4 * step_width, dtype=torch.float64)
    (y, J), (y0, J0) = m.jacobian(q, mode), pure(m.jacobian, q, mode)
    torch.testing.assert_close(y, y0, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(J, J0, rtol=1e-12, atol=1e-13)


@needs_kernels
def test_paper_width_float32_batch_of_odd_size(pure) -> None:
    # the paper's 24x3 blocks, float32 as trained, a batch whose size is no multiple of a vector width
    m = model("dcm", torch.float32, blocks=24, cells=3)
    u = torch.randn(37, 8, 3)
    target = torch.randn(37, 9)

    def close(a: torch.Tensor, b: torch.Tensor) -> None:  # float32 sums of 37 rows: rounding, to scale
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5 * float(b.abs().max()))

    for a, b in zip(train_grads(m, u, target), pure(train_grads, m, u, target), strict=True):
        close(a, b)
    q = torch.randn(37, 24)
    for mode in ("reverse", "forward"):
        close(m.jacobian(q, mode)[1], pure(m.jacobian, q, mode)[1])


@needs_kernels
def test_a_jacobian_in_row_blocks_is_one_call(monkeypatch: pytest.MonkeyPatch) -> None:
    # the compiled forward-mode Jacobian runs JACOBIAN_BLOCK rows at a time (their tangents stay in the
    # cache); a row's result does not depend on the other rows': the blocks give one call's results
    from dcmik_cli.learning.recurrent import gated

    m = model("dcm", torch.float32, step_width=1, blocks=24, cells=3)
    q = torch.randn(3 * gated.JACOBIAN_BLOCK + 5, 7)
    edges = [b.shape[0] for b in gated._row_blocks(q[:, :, None])]
    assert sum(edges) == q.shape[0] and edges == [*[gated.JACOBIAN_BLOCK] * 2, gated.JACOBIAN_BLOCK + 5]
    y, J = m.jacobian(q, "forward")
    monkeypatch.setattr(gated, "JACOBIAN_BLOCK", 10**9)
    y1, J1 = m.jacobian(q, "forward")
    torch.testing.assert_close(y, y1, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(J, J1, rtol=1e-6, atol=1e-6 * float(J1.abs().max()))


@needs_kernels
def test_the_switch_reaches_a_running_process(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DCMIK_FASTCELL", "0")
    assert not fastcell.enabled() and fastcell.ops() is None
    monkeypatch.setenv("DCMIK_FASTCELL", "1")
    assert fastcell.enabled() and fastcell.ops() is not None


def test_a_build_killed_midway_does_not_block_the_next(tmp_path: Path) -> None:
    # torch's own lock file, left by a build that died: the next build removes it under dcmik's lock
    (tmp_path / "lock").write_text("")
    with fastcell.build_lock(tmp_path):
        assert not (tmp_path / "lock").exists()
