"""lm's start pool (``SolveConfig.start_pool``, docs/design.md §6.1): starts ranked by the learned model."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from kernels import need

from dcmik_cli.geometry.arms import Arm, chain_arm
from dcmik_cli.kernels import fastcell
from dcmik_cli.solving.solvers import SolveConfig, fast_exact, pose_weights, solve
from dcmik_cli.solving.solvers.config import POOL_STREAM
from dcmik_cli.solving.solvers.loop import POOL_DRAWS, counter_uniform
from dcmik_cli.solving.starts import pool_starts


@pytest.fixture(scope="module")
def chain3() -> Arm:
    return chain_arm(3)


def fk(arm: Arm):  # the true kinematics as the "model": the pool's ranking is what is tested
    return lambda q: arm.forward_kinematics(q)


def targets(arm: Arm, n: int, seed: int) -> torch.Tensor:
    q = arm.sample_joints(n, np.random.default_rng(seed))
    with torch.no_grad():
        return arm.forward_kinematics(torch.from_numpy(q))


def pool_of(arm: Arm, size: int, seed: int) -> torch.Tensor:
    """The loop's pool: ``size`` uniform joint vectors of the seed's pool stream."""
    lo, hi = arm.limits()
    m = np.arange(size)
    u = counter_uniform([np.full(size, seed), np.full(size, POOL_STREAM), m], arm.dof)
    return torch.as_tensor(lo + u * (hi - lo))


@pytest.mark.parametrize("compiled", [False, True], ids=["topk", "compiled"])
def test_pool_starts_are_the_nearest_by_the_models_weighted_pose(chain3: Arm, compiled: bool) -> None:
    ops = fastcell.ops() if compiled else None
    rank = None if ops is None else ops.pool_rank
    need(not (compiled and rank is None), "no compiled kernels")
    z = targets(chain3, 5, seed=1)
    pool = pool_of(chain3, 300, seed=2)
    w = pose_weights(0.5)
    got = pool_starts(pool, fk(chain3), z, w, 4, rank)
    with torch.no_grad():
        y = chain3.forward_kinematics(pool)
    d = (w * (z[:, None] - y[None]) ** 2).sum(-1)  # (5, 300), brute force
    want = pool[torch.argsort(d, dim=1)[:, :4]]
    torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_the_compiled_ranking_is_a_stable_sort_of_the_weighted_distance() -> None:
    # fastcell's pool_rank against a brute-force stable sort: pool sizes that are not a multiple of its
    # 4-member vectors, keep 1, keep past the pool, and exact ties (repeated poses: the earlier member first)
    need(fastcell.ops() is not None, "no compiled kernels")
    rank = fastcell.ops().pool_rank
    g = torch.Generator().manual_seed(3)
    w = pose_weights(0.3)
    for M, keep in ((1, 1), (7, 3), (13, 13), (301, 1), (301, 10), (4096, 10)):
        y = torch.randn(M, 9, generator=g, dtype=torch.float64)
        y[M // 2 :: 3] = y[0].clone()  # ties
        z = torch.randn(40, 9, generator=g, dtype=torch.float64)
        z[0] = y[0]
        d = (w * (z[:, None] - y[None]) ** 2).sum(-1)
        want = torch.argsort(d, dim=1, stable=True)[:, : min(keep, M)]
        got = rank(y, z, w, min(keep, M))
        assert got.dtype == torch.int64 and got.shape == want.shape, (M, keep)
        # the distance matrix's rounding (yy − 2 z·y against Σ w (z − y)²) can order near-equal members
        # either way: what must agree is the distances of the members chosen
        dg = d.gather(1, got)
        torch.testing.assert_close(dg, d.gather(1, want), rtol=0, atol=1e-12)
        tie = dg[:, 1:] == dg[:, :-1]
        assert (got[:, 1:] > got[:, :-1])[tie].all(), (M, keep)
        if M > 3 and keep > 1:
            assert tie[0].any()  # the test has ties to order


def test_the_compiled_ranking_puts_a_nan_distance_last() -> None:
    # a finite target so far out that a member's products overflow to inf − inf: that member's distance
    # is NaN, and it must rank last (as in topk), neither first nor closing the list to the nearer members
    need(fastcell.ops() is not None, "no compiled kernels")
    rank = fastcell.ops().pool_rank
    w = torch.ones(9, dtype=torch.float64)
    z = torch.zeros(1, 9, dtype=torch.float64)
    z[0, :2] = 1e308
    for nan_member in (0, 3, 11):
        y = torch.zeros(12, 9, dtype=torch.float64)
        y[:, 0] = torch.linspace(1e-3, 1e-2, 12)  # member 11 the nearest, then 10, 9, ...
        y[nan_member, :2] = torch.tensor([2.0, -2.0])
        d = torch.addmm((w * y * y).sum(-1), z * w, y.T, alpha=-2.0)
        assert d[0, nan_member].isnan()
        want = [m for m in range(11, -1, -1) if m != nan_member]
        assert rank(y, z, w, 4)[0].tolist() == want[:4], nan_member
        assert rank(y, z, w, 12)[0].tolist() == [*want, nan_member], nan_member


def test_the_first_measured_rows_are_the_pools_ranked_members(chain3: Arm) -> None:
    # eager restarts: every row is measured at the start, start 0 at the nearest member, restart k at the
    # k-th next; with a given start, start 0 stays there and the restarts take the members from the first
    z = targets(chain3, 3, seed=4)
    config = SolveConfig(method="lm", iterations=3, restarts=2, start_pool=200, seed=5)
    ranked = pool_starts(pool_of(chain3, 200, seed=5), fk(chain3), z, pose_weights(0.5), 1 + POOL_DRAWS * 2)
    for start in (None, chain3.middle()):
        seen: list[torch.Tensor] = []

        def source(q: torch.Tensor, seen: list[torch.Tensor] = seen) -> torch.Tensor:
            seen.append(q.clone())
            return chain3.forward_kinematics(q)

        solve(chain3, z, config, model=fk(chain3), start=start, pose_source=source)
        first = seen[0].view(3, 3, chain3.dof)  # (starts, targets, dof)
        offset = 0 if start is None else -1
        for k in range(3):
            if start is not None and k == 0:
                np.testing.assert_allclose(first[0].numpy(), np.tile(chain3.middle(), (3, 1)))
                continue
            torch.testing.assert_close(first[k], ranked[:, k + offset], rtol=0, atol=0)


def test_a_pooled_solve_split_in_parts_is_the_whole(chain3: Arm) -> None:
    z = targets(chain3, 7, seed=6)
    config = SolveConfig(method="lm", iterations=30, restarts=2, lazy_restarts=True, patience=2, start_pool=128)
    whole = solve(chain3, z, config, model=fk(chain3))
    parts = [solve(chain3, z[a:b], config, model=fk(chain3), first_target=a) for a, b in ((0, 3), (3, 7))]
    np.testing.assert_allclose(np.concatenate([p.q for p in parts]), whole.q, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(np.concatenate([p.iterations for p in parts]), whole.iterations)


def test_the_pool_starts_nearer_and_leaves_other_methods_alone(chain3: Arm) -> None:
    z = targets(chain3, 40, seed=8)
    plain = SolveConfig(method="lm", iterations=60, restarts=1, seed=1)
    pooled = replace(plain, start_pool=512)
    a, b = solve(chain3, z, plain, model=fk(chain3)), solve(chain3, z, pooled, model=fk(chain3))
    assert b.converged.mean() >= a.converged.mean()
    assert b.plant_queries.sum() < a.plant_queries.sum()  # nearer starts: fewer measured rows
    # exact reads no model: the field changes nothing there
    e0 = solve(chain3, z, replace(plain, method="exact"))
    e1 = solve(chain3, z, replace(pooled, method="exact"), model=fk(chain3))
    np.testing.assert_array_equal(e0.q, e1.q)


def test_the_apis_per_call_kernel_declines_a_start_pool_and_takes_broyden_updates(chain3: Arm) -> None:
    # the compiled loop (fast_exact.exact_solve) takes both; the API's one call per solve no pool (the loop
    # ranks it), Broyden updates yes (tests/test_api_fast.py holds its answers to the application layer's)
    from dcmik_cli.learning.model import ModelConfig, PoseModel

    model = PoseModel(ModelConfig(cell="dcm", blocks=2, cells=2, step_width=1))
    checks = (1.0, 1e3, 1.0, 0.0, 1e-6)
    for change, taken in (({"start_pool": 64}, False), ({"jacobian_every": 3}, True)):
        config = SolveConfig(method="lm", **change)
        assert fast_exact.model_tensors(model, chain3.dof, config) is not None
        made = fast_exact.MetresSolve.make(chain3, config, chain3.middle(), checks, model)
        assert (made is not None) == taken, change
