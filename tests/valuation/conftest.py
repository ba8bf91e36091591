"""Fixtures for valuation tests: a small store with a validation split, tiny planners, checkpoints."""

from __future__ import annotations

import pytest
from valhelpers import duplicate_item, save_checkpoint, tiny_model  # noqa: F401

from scenes import make_items


@pytest.fixture(scope="module")
def vstore(tmp_path_factory):
    """8 train scenarios, 3 val scenarios of which ``dup`` is a copy of train row 3."""
    from gradcurriculum.scenario.store import ScenarioStore, write_store

    train = make_items(8, seed=1)
    val = [duplicate_item(train[3], "dup")] + make_items(2, seed=2, split="val")
    root = tmp_path_factory.mktemp("vstore") / "store"
    return ScenarioStore(write_store(root, train + val))


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory, vstore):
    """Two tiny-planner checkpoints with learning rates 0.5 and 0.25."""
    d = tmp_path_factory.mktemp("ckpt")
    return [save_checkpoint(d / "a.ckpt", tiny_model(0), lr=0.5, data_hash=vstore.content_hash),
            save_checkpoint(d / "b.ckpt", tiny_model(1), lr=0.25, data_hash=vstore.content_hash)]
