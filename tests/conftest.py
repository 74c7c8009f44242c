"""Shared fixtures for the planner core tests."""

from __future__ import annotations

import numpy as np
import pytest

from planner.robot import load_arm_model


@pytest.fixture(scope="session")
def arm():
    """The UR5e model from the committed configs (loaded once)."""
    return load_arm_model()


@pytest.fixture
def rng():
    """A fixed-seed generator, fresh for every test (tests do not depend on their order)."""
    return np.random.default_rng(20240611)
