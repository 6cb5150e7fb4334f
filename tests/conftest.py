"""Shared test setup: one torch thread, and one tiny trained model for the end-to-end tests
(gen-data → train → solve → eval), built once per session."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from kernels import need

# The networks' and solvers' ops are small: one thread is fastest, and far faster on shared cores.
torch.set_num_threads(1)


def pytest_runtest_setup(item: pytest.Item) -> None:
    for mark in item.iter_markers("kernels"):  # pytest.mark.kernels(available, why): see tests/kernels.py
        need(*mark.args)


@pytest.fixture(scope="session")
def tiny_chain_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small DCM trained for a few epochs on a 2-joint chain: enough to be better than chance."""
    from dcmik_cli.data.generate import GenDataConfig, generate_dataset
    from dcmik_cli.geometry.arms import chain_arm
    from dcmik_cli.learning.training import TrainConfig, train_model

    folder = tmp_path_factory.mktemp("tiny-chain")
    data = folder / "data.parquet"
    generate_dataset(chain_arm(2), GenDataConfig(samples=3000, seed=0), data)
    model = folder / "model.pt"
    train_model(data, model, TrainConfig(blocks=8, cells=3, epochs=8, batch_size=64, seed=0))
    return model
