"""Shared fixtures. Helpers that tests import directly live in ``scenes.py`` (tests/ is on sys.path)."""

import pytest

from scenes import make_items


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """One intra-op thread for every test module: the tiny models run fastest that way, and on a
    shared 2-core machine oversubscribed OpenMP threads make small ops tens of times slower."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def small_store(tmp_path):
    from gradcurriculum.scenario.store import write_store

    items = make_items(12, seed=1) + make_items(4, seed=2, split="val")
    return write_store(tmp_path / "store", items), items
