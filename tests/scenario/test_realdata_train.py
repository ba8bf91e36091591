"""Real recorded scenes end to end through the CLI: import (ScenarioNet windows + Argoverse 2), merge,
split by scene, train the tiny planner one epoch, score the training windows with TracIn.

Uses /work/shared/realdata (two nuScenes-mini scenes in ScenarioNet format, one AV2 scenario);
skipped with a message when it is absent (users outside the project do not have it).
"""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.scenario.store import ScenarioStore
from gradcurriculum.valuation.scores import load_scores
from scenes import REALDATA

SN_DIR = REALDATA / "nuscenes_mini_scenarionet"  # as tests/sources/sourcedata.py
AV2_DIR = REALDATA / "argoverse2_motion_forecasting"
runner = CliRunner()


def cli(*args):
    r = runner.invoke(app, list(map(str, args)))
    assert r.exit_code == 0, r.output + (repr(r.exception) if r.exception else "")
    return r


@pytest.fixture(scope="module")
def real_split_store(tmp_path_factory):
    if not (SN_DIR.is_dir() and AV2_DIR.is_dir()):
        pytest.skip(f"real data not available: {SN_DIR} or {AV2_DIR} is absent")
    d = tmp_path_factory.mktemp("real")
    # 2 s stride: overlapping 10 s windows of one ~20 s scene, which a per-window split would leak
    cli("data", "import-scenarionet", SN_DIR, "--out", d / "sn", "--stride", 2.0, "--workers", 1, "--no-progress")
    cli("data", "import-av2", AV2_DIR, "--out", d / "av2", "--workers", 1, "--no-progress")
    cli("data", "merge", d / "sn", d / "av2", "--out", d / "merged")
    cli("data", "split", d / "merged", "--out", d / "store", "--val-fraction", 0.3, "--by", "scene", "--seed", 0)
    return d / "store"


def test_split_by_scene_keeps_each_scene_on_one_side(real_split_store):
    m = ScenarioStore(real_split_store).manifest
    assert m["group"].nunique() == 3  # two nuScenes scenes and one AV2 scenario
    assert m.groupby("group")["split"].nunique().max() == 1
    assert set(m["split"]) == {"train", "val"} and (m["split"] == "val").sum() >= 0.3 * len(m)
    assert set(m["merged_from"].str.rsplit("/", n=1).str[-1]) == {"sn", "av2"}


def test_train_one_epoch_and_score_tracin(real_split_store, tmp_path):
    store = ScenarioStore(real_split_store)
    run = tmp_path / "run"
    r = cli("train", "--data", real_split_store, "--preset", "tiny", "--seed", 3, "--out", run, "--epochs", 1,
            "batch_size=4", "accumulate=1", "progress_bar=false", "accelerator=cpu")
    assert (run / "DONE").is_file(), r.output
    (ckpt,) = sorted((run / "checkpoints").glob("epoch=*.ckpt"))
    out = tmp_path / "tracin.parquet"
    cli("score", "tracin", "--data", real_split_store, "--ckpt", ckpt, "--out", out, "--no-progress")
    scores = load_scores(out, store)  # refuses a score file of another store (content hash)
    train_ids = set(store.scenario_ids[store.rows("train")])
    assert set(scores.frame["scenario_id"]) == train_ids
    assert scores.frame["score"].notna().all() and scores.frame["score"].nunique() > 1


def test_import_with_val_fraction_by_scene(real_split_store, tmp_path):
    cli("data", "import-scenarionet", SN_DIR, "--out", tmp_path / "sn", "--stride", 2.0, "--val-fraction", 0.4,
        "--by", "scene", "--split-seed", 1, "--workers", 1, "--no-progress")
    m = ScenarioStore(tmp_path / "sn").manifest
    assert m.groupby("group")["split"].nunique().max() == 1 and set(m["split"]) == {"train", "val"}
