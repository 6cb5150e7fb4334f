"""Shared test setup: small thread counts so the suite behaves the same on two cores."""

from __future__ import annotations

import torch

torch.set_num_threads(2)
