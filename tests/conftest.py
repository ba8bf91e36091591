"""Shared fixtures. Helpers that tests import directly live in ``scenes.py`` (tests/ is on sys.path)."""

import pytest

from scenes import make_items


@pytest.fixture
def small_store(tmp_path):
    from gradcurriculum.scenario.store import write_store

    items = make_items(12, seed=1) + make_items(4, seed=2, split="val")
    return write_store(tmp_path / "store", items), items
