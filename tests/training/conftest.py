"""Fixtures for the training tests: small stores and a factory of tiny, fast configs."""

from __future__ import annotations

import pytest

from scenes import make_items, tiny_overrides


def _store(path, n_train=12, n_val=4):
    from gradcurriculum.scenario.store import write_store

    return write_store(path, make_items(n_train, seed=1) + make_items(n_val, seed=2, split="val"))


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory):
    """12 train + 4 val scenarios, shared by the tests of one module (read-only)."""
    return _store(tmp_path_factory.mktemp("store") / "store")


@pytest.fixture
def make_cfg(store_dir, tmp_path):
    from gradcurriculum.config import load_config

    def make(*extra: str, out=None, store=None):
        return load_config("paper", tiny_overrides(store or store_dir, out or tmp_path / "run", *extra))

    return make
