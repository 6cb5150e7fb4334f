"""Tests that need a compiled kernel: they skip where it did not build (a machine without a C++
compiler runs the pure-torch twins), except where the build is part of what is tested — in CI
(``CI=true``) or with ``DCMIK_REQUIRE_KERNELS=1`` — where a kernel that did not build fails them.

``pytest.mark.kernels(available, why)`` on a test or module, or :func:`need` inside a test."""

from __future__ import annotations

import os

import pytest

REQUIRED = os.environ.get("CI", "").lower() in ("1", "true") or os.environ.get("DCMIK_REQUIRE_KERNELS") == "1"


def need(available: bool, why: str) -> None:
    """Skip the running test where ``available`` is false, or fail it where kernels are required."""
    if not available:
        if REQUIRED:
            pytest.fail(f"{why} (kernels are required here: CI or DCMIK_REQUIRE_KERNELS=1)")
        pytest.skip(why)
