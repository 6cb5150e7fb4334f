"""The planning study's certified bound (``pipelines.plan_study.i_optimal_bound``) against brute force:
no design of a small pool, repeats included, has a predicted variance below it, and it is tight."""

from __future__ import annotations

import itertools

import numpy as np

from pipelines.plan_study import i_optimal_bound


def _variance(blocks: np.ndarray, target: np.ndarray, design: tuple[int, ...]) -> float:
    P = target.shape[0]
    M = np.eye(P) + sum((blocks[i].T @ blocks[i] for i in design), np.zeros((P, P)))
    return float(np.trace(target @ np.linalg.inv(M)))


def test_bound_below_every_design_of_a_small_pool() -> None:
    rng = np.random.default_rng(3)
    C, P, count = 9, 5, 4
    blocks = rng.normal(size=(C, 6, P)) * rng.uniform(0.2, 2.0, size=(C, 1, 1))  # candidates unequally informative
    T = rng.normal(size=(40, 3, P))
    target = np.einsum("nip,niq->pq", T, T) / len(T)
    best = min(_variance(blocks, target, d) for d in itertools.combinations_with_replacement(range(C), count))
    out = i_optimal_bound(blocks, target, count, iterations=2000)
    assert out["bound"] <= best + 1e-12
    assert out["bound"] <= out["relaxed"] + 1e-12
    assert out["relaxed"] - out["bound"] < 1e-3 * out["relaxed"]  # converged: the bound is the relaxation's minimum
    # the relaxation is what an exact design cannot beat, and not far below the best one here
    assert out["bound"] > 0.5 * best
    # from the uniform weights alone: their value is no bound (above the best design), the certificate is
    first = i_optimal_bound(blocks, target, count, iterations=1)
    assert first["relaxed"] > best
    assert first["bound"] <= best


def test_bound_of_equal_candidates_is_the_uniform_design() -> None:
    # every candidate the same: the relaxation's minimum is any design's value, so the bound must reach it
    rng = np.random.default_rng(4)
    one = rng.normal(size=(6, 4))
    blocks = np.repeat(one[None], 5, axis=0)
    target = np.eye(4)
    exact = _variance(blocks, target, (0, 0, 0))
    out = i_optimal_bound(blocks, target, 3, iterations=50)
    assert abs(out["bound"] - exact) < 1e-9 * exact
