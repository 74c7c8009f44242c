"""Shared fixtures for the planner core tests."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import numpy as np
import pytest

from planner.robot import load_arm_model

# Runs recorded by the commands under test (ilqarm plan / run / execute record a run folder by
# default) go to a temporary log directory, never the repository's logs/. Set at import, before
# the test modules copy os.environ for their subprocesses.
_LOG_DIR = tempfile.mkdtemp(prefix="ilqarm-test-logs-")
os.environ["ILQARM_LOG_DIR"] = _LOG_DIR
atexit.register(shutil.rmtree, _LOG_DIR, True)


@pytest.fixture(scope="session")
def arm():
    """The UR5e model from the committed configs (loaded once)."""
    return load_arm_model()


@pytest.fixture
def rng():
    """A fixed-seed generator, fresh for every test (tests do not depend on their order)."""
    return np.random.default_rng(20240611)
