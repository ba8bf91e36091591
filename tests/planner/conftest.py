"""Fixtures of the planner tests: random valid batches and small models."""

from __future__ import annotations

import pytest
import torch

from gradcurriculum.planner import build_model
from gradcurriculum.planner.testing import random_batch
from gradcurriculum.scenario.batch import ScenarioBatch


@pytest.fixture
def batch() -> ScenarioBatch:
    return random_batch(4, seed=1)


@pytest.fixture
def tiny():
    torch.manual_seed(0)
    return build_model("tiny").eval()
