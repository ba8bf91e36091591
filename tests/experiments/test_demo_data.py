"""The demo reuses its store only when it was made with the demo's own settings."""

from __future__ import annotations

import json

import pytest

from gradcurriculum.experiments.demo import DEMO_SUMO_WINDOWS_PER_SIM, DEMO_TRAIN, DEMO_VAL, ensure_demo_data


def _schema(root, **made):
    (root / "data").mkdir(parents=True)
    counts = {"split": {"train": DEMO_TRAIN, "val": DEMO_VAL}}
    (root / "data" / "schema.json").write_text(json.dumps({"counts": counts, **made}))


def test_a_sumo_demo_store_cut_from_other_simulations_is_refused_not_reused(tmp_path):
    _schema(tmp_path / "old", sumo={"windows_per_sim": 2000})
    with pytest.raises(FileExistsError, match="windows per simulation 2000"):
        ensure_demo_data(tmp_path / "old", workers=1)
    _schema(tmp_path / "new", sumo={"windows_per_sim": DEMO_SUMO_WINDOWS_PER_SIM})
    assert ensure_demo_data(tmp_path / "new", workers=1) == tmp_path / "new" / "data"


def test_a_store_of_the_demo_size_not_made_by_sumo_is_refused(tmp_path):
    """An imported store (no ``sumo`` schema section) with the demo's counts is not the demo's store."""
    _schema(tmp_path, source={"name": "scenarionet"})
    with pytest.raises(FileExistsError, match="not made by SUMO"):
        ensure_demo_data(tmp_path, workers=1)
    assert not (tmp_path / "data" / "manifest.parquet").exists(), "nothing was generated over it"
