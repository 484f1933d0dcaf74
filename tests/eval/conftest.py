"""Fixtures of the eval tests (the cubes themselves are in eval_cubes.py)."""

from __future__ import annotations

import numpy as np
import pytest
from eval_cubes import corridor_observed, corridor_truth


@pytest.fixture
def corridor() -> tuple[np.ndarray, np.ndarray]:
    truth = corridor_truth()
    return truth, corridor_observed(truth)
