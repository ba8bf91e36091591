"""Fixtures of the planner tests: random valid batches and small models."""

from __future__ import annotations

import pytest
import torch

from gradcurriculum.planner import build_model
from gradcurriculum.planner.testing import random_batch
from gradcurriculum.scenario.batch import ScenarioBatch


@pytest.fixture(autouse=True)
def one_thread():
    """Run planner tests on one intra-op thread.

    The tiny models gain nothing from a second thread, and on a shared 2-core machine two
    OpenMP threads competing with other processes stall each other (a 40 ms step took
    seconds), so one thread is both as fast and far steadier.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture
def batch() -> ScenarioBatch:
    return random_batch(4, seed=1)


@pytest.fixture
def tiny():
    torch.manual_seed(0)
    return build_model("tiny").eval()
