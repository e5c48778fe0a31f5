"""Fixtures shared by the test files."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def compiled_kernels() -> None:
    """numba's kernels compiled (or loaded from its cache) before a test starts a clock.

    On a fresh checkout numba compiles them on first use, ~20 s here; a test that runs the live
    service for a few seconds then spends them compiling and sees no frame.  In the whole suite
    an earlier test has compiled them; run alone, such a test failed without this."""
    from onboard.core.settings import EngineConfig
    from onboard.core.types import CameraModel
    from onboard.service import warm_up_compute

    warm_up_compute(CameraModel(64, 48, 60.0, 60.0, 31.5, 23.5), EngineConfig())
