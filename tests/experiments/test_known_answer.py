"""Known-answer grids (issue 16): the oracle control, the known-answer preset, both TracIn sign readings
(hybrid_opponents, tracin_bottom20) and which checkpoint TracIn reads (tracin_checkpoints)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import rankdata

from gradcurriculum.config import ConfigError
from gradcurriculum.experiments.grid import (
    GRID_PRESETS,
    GridError,
    compute_scores,
    load_grid_config,
    run_dir_of,
    run_grid,
    tracin_checkpoint_files,
)
from gradcurriculum.experiments.methods import DEFAULT_METHODS, SCORES, get_method
from gradcurriculum.scenario.store import ScenarioStore, write_store
from gradcurriculum.valuation.scores import file_sha256, read_scores
from scenes import make_items, record_trained_rows

CORRUPTED = {2, 5, 11, 17}  # positions of the corrupted training scenarios (of 20)


def _with_corrupted(items, corrupted: set[int]):
    return [(sample, {**meta, "corrupted": i in corrupted}) for i, (sample, meta) in enumerate(items)]


@pytest.fixture(scope="module")
def plain_store(tmp_path_factory):
    items = make_items(20, seed=1) + make_items(6, seed=2, split="val")
    return write_store(tmp_path_factory.mktemp("ka") / "plain", items)


@pytest.fixture(scope="module")
def corrupted_store(tmp_path_factory):
    items = _with_corrupted(make_items(20, seed=1), CORRUPTED)
    items += _with_corrupted(make_items(6, seed=2, split="val"), set())
    return write_store(tmp_path_factory.mktemp("ka") / "corrupted", items)


def grid_cfg(store, out, *extra, preset="tiny"):
    return load_grid_config(preset, [f"data={store}", f"out={out}", "seeds=[1]", "max_parallel=1", "progress=false",
                                     "train.epochs=2", *extra])




# ---------------------------------------------------------------- keys and presets


def test_tracin_checkpoints_key():
    assert load_grid_config("tiny", ["data=d", "out=o"]).tracin_checkpoints == "final", "the paper's is the default"
    for ok in ("final", "best", "all"):
        assert load_grid_config("tiny", ["data=d", "out=o", f"tracin_checkpoints={ok}"]).tracin_checkpoints == ok
    with pytest.raises(ConfigError,
                       match=r"key 'tracin_checkpoints': 'last' is not one of \('final', 'best', 'all', 'first'\)"):
        load_grid_config("tiny", ["data=d", "out=o", "tracin_checkpoints=last"])


def test_paper_and_known_answer_presets_run_both_readings():
    paper = load_grid_config("paper", ["data=d", "out=o"])
    assert paper.tracin_checkpoints == "final"
    assert set(paper.methods) == {*DEFAULT_METHODS, "tracin_bottom20", "hybrid_opponents"}
    ka = load_grid_config("known-answer", ["data=d", "out=o"])
    assert set(ka.methods) == {"uniform", "tracin_proponents", "tracin_opponents", "loss_spl", "metadata",
                               "tracin_top20", "tracin_bottom20", "hybrid_opponents", "oracle"}
    assert len(ka.seeds) == 6 and 2 / 2 ** len(ka.seeds) < 0.05, "the exact sign-flip test can reach p < 0.05"
    assert ka.train == GRID_PRESETS["demo"]["train"] and (ka.e_warm, ka.e_ramp) == (1, 4), "the demo's recipe"
    assert load_grid_config("known-answer", ["data=d", "out=o", "seeds=[1,2]"]).seeds == [1, 2]


def test_new_methods_are_registered_with_their_direction():
    assert "hybrid_opp" in SCORES
    opp, hyb = get_method("hybrid_opponents"), get_method("hybrid")
    assert (opp.kind, opp.score, opp.upweight) == ("schedule", "hybrid_opp", "high")
    assert (hyb.kind, hyb.score, hyb.upweight) == ("schedule", "hybrid", "high")
    bottom = get_method("tracin_bottom20")
    assert (bottom.kind, bottom.score, bottom.which, bottom.fraction) == ("selection", "tracin", "bottom", 0.2)
    assert get_method("oracle").kind == "oracle" and get_method("oracle").score is None
    for name in ("tracin_proponents", "hybrid", "tracin_top20"):
        assert "Proposition 1" in get_method(name).doc
    for name in ("tracin_opponents", "hybrid_opponents", "tracin_bottom20"):
        assert "Eq. 1 + Algorithm 1 read literally" in get_method(name).doc


# ---------------------------------------------------------------- the oracle


@pytest.mark.parametrize("extra, preset, who", [
    (["methods=[uniform,oracle]"], "tiny", "method 'oracle'"),
    (["methods=[uniform]"], "known-answer", "preset 'known-answer'"),
])
def test_a_store_without_the_corrupted_column_is_refused(plain_store, tmp_path, extra, preset, who):
    out = tmp_path / "g"
    with pytest.raises(GridError, match=f"manifest has no 'corrupted' column.*\\({who}\\)"):
        run_grid(grid_cfg(plain_store, out, *extra, preset=preset))
    assert not out.exists(), "refused before anything is trained or written"


def test_a_corrupted_column_that_is_not_bool_is_refused(tmp_path):
    items = [(s, {**m, "corrupted": "yes" if i == 0 else "no"}) for i, (s, m) in
             enumerate(make_items(8, seed=1) + make_items(3, seed=2, split="val"))]
    store = write_store(tmp_path / "s", items)
    with pytest.raises(GridError, match="column 'corrupted' must be bool"):
        run_grid(grid_cfg(store, tmp_path / "g", "methods=[oracle]"))


@pytest.mark.parametrize("mechanism", ["loss", "sampling"])
def test_oracle_trains_only_on_the_clean_rows(corrupted_store, tmp_path, monkeypatch, mechanism):
    store = ScenarioStore(corrupted_store)
    train_rows = store.rows("train")
    clean = {int(r) for i, r in enumerate(train_rows) if i not in CORRUPTED}
    seen = record_trained_rows(monkeypatch)
    result = run_grid(grid_cfg(corrupted_store, tmp_path / "g", "methods=[oracle]", f"mechanism={mechanism}"))
    assert not result.failed, [o.error for o in result.failed]
    assert len(seen) == 2 * len(clean), "the clean scenarios' count per epoch"
    assert set(seen) <= clean
    if mechanism == "loss":
        assert set(seen) == clean
    line = json.loads((run_dir_of(result.out, "oracle", 1) / "metrics.jsonl").read_text().splitlines()[0])
    assert line["n_eff"] == pytest.approx(len(clean)) and line["mechanism"] == mechanism


def test_selection_runs_under_the_sampling_mechanism(corrupted_store, tmp_path):
    """Item 9 through the grid: a selection method with mechanism=sampling trains (it failed before)."""
    result = run_grid(grid_cfg(corrupted_store, tmp_path / "g", "methods=[random20]", "mechanism=sampling"))
    assert not result.failed, [o.error for o in result.failed]
    line = json.loads((run_dir_of(result.out, "random20", 1) / "metrics.jsonl").read_text().splitlines()[0])
    assert line["mechanism"] == "sampling" and line["n_eff"] == pytest.approx(4.0)  # 20% of 20


# ---------------------------------------------------------------- hybrids and the TracIn checkpoint


@pytest.fixture(scope="module")
def hybrid_grid(corrupted_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("ka") / "g"
    cfg = grid_cfg(corrupted_store, out, "methods=[uniform,hybrid,hybrid_opponents]")
    return cfg, run_grid(cfg)


def test_hybrid_opponents_ranks_tracin_inverted(hybrid_grid):
    _, result = hybrid_grid
    assert not result.failed, [o.error for o in result.failed]
    scores = result.out / "scores"
    tracin, meta = read_scores(scores / "tracin.parquet"), read_scores(scores / "metadata.parquet")
    hyb, opp = read_scores(scores / "hybrid.parquet"), read_scores(scores / "hybrid_opp.parquet")
    ids = tracin.ids
    t = tracin.series().reindex(ids).to_numpy()
    m = meta.series().reindex(ids).to_numpy()
    n = len(ids)
    assert len(np.unique(t)) == n, "distinct TracIn scores, so the inverse ranking is exact"
    # Hand: the percentile rank of -t is (n + 1)/n minus that of t; metadata is ranked as it is.
    opp_t = opp.series("rank_pct/tracin").reindex(ids).to_numpy()
    hyb_t = hyb.series("rank_pct/tracin").reindex(ids).to_numpy()
    np.testing.assert_allclose(opp_t + hyb_t, (n + 1) / n)
    np.testing.assert_allclose(opp_t, rankdata(-t) / n)
    np.testing.assert_allclose(opp.series("rank_pct/metadata").reindex(ids).to_numpy(), rankdata(m) / n)
    np.testing.assert_allclose(opp.series().reindex(ids).to_numpy(), (rankdata(-t) + rankdata(m)) / (2 * n))
    assert [i["inverted"] for i in opp.meta["inputs"]] == [True, False]
    assert [i["inverted"] for i in hyb.meta["inputs"]] == [False, False]
    # The run reads hybrid_opp: its final weights are Eq. 3 of that file's score_norm (w_max 3).
    last = json.loads((run_dir_of(result.out, "hybrid_opponents", 1) / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["w_mean"] == pytest.approx(1 + 2 * opp.series("score_norm").mean())


def test_final_scores_the_last_epoch_checkpoint_and_records_it(hybrid_grid):
    cfg, result = hybrid_grid
    ref = run_dir_of(result.out, "uniform", 1)
    last = ref / "checkpoints" / "epoch=02.ckpt"  # train.epochs=2
    for name in ("tracin", "loss", "hybrid", "hybrid_opp"):
        assert read_scores(result.out / "scores" / f"{name}.parquet").meta["tracin_checkpoints"] == "final", name
    meta = read_scores(result.out / "scores" / "tracin.parquet").meta
    [ck] = meta["checkpoints"]
    assert ck["path"] == str(last) and ck["epoch"] == 2 and ck["weight"] == 1.0, "eta = 1"
    assert ck["sha256"] == file_sha256(last)
    assert read_scores(result.out / "scores" / "loss.parquet").meta["checkpoints"][0]["path"] == str(last)


def test_tracin_checkpoint_choices(hybrid_grid, tmp_path):
    cfg, result = hybrid_grid
    ref = run_dir_of(result.out, "uniform", 1)
    epochs = [ref / "checkpoints" / f"epoch={e:02d}.ckpt" for e in (1, 2)]
    pick = {k: tracin_checkpoint_files(load_grid_config("tiny", [f"data={cfg.data}", f"out={cfg.out}",
                                                                  f"tracin_checkpoints={k}"]), ref / "best.ckpt")
            for k in ("final", "best", "all")}
    assert pick == {"final": epochs[-1:], "best": [ref / "best.ckpt"], "all": epochs}
    lone = tmp_path / "given.ckpt"  # a reference_ckpt with no epoch checkpoints beside it
    lone.write_bytes((ref / "best.ckpt").read_bytes())
    with pytest.raises(GridError, match="'final' needs the reference run's epoch checkpoints"):
        tracin_checkpoint_files(cfg, lone)
    assert tracin_checkpoint_files(load_grid_config("tiny", ["data=d", "out=o", "tracin_checkpoints=best"]),
                                   lone) == [lone]



def test_tracin_variant_and_loss_keys_are_validated():
    base = ["data=d", "out=o"]
    cfg = load_grid_config("tiny", base)
    assert (cfg.tracin_variant, cfg.tracin_loss) == ("dot", "total"), "the paper's score is the default"
    with pytest.raises(ConfigError, match="key 'tracin_variant': 'dots' is not one of"):
        load_grid_config("tiny", [*base, "tracin_variant=dots"])
    with pytest.raises(ConfigError, match="key 'tracin_loss': 'plan' is not one of"):
        load_grid_config("tiny", [*base, "tracin_loss=plan"])
    with pytest.raises(ConfigError, match="the jvp engine cannot give; add tracin_engine=vmap"):
        load_grid_config("tiny", [*base, "tracin_variant=cosine"])
    assert load_grid_config("tiny", [*base, "tracin_variant=cosine", "tracin_engine=vmap"]).tracin_variant == "cosine"


def test_grid_scores_the_chosen_variant_at_the_first_checkpoint(hybrid_grid, tmp_path):
    cfg, result = hybrid_grid
    ref = run_dir_of(result.out, "uniform", 1)
    first = ref / "checkpoints" / "epoch=01.ckpt"
    other = load_grid_config("tiny", [f"data={cfg.data}", f"out={tmp_path / 'g'}", "tracin_checkpoints=first",
                                      "tracin_variant=cosine", "tracin_loss=prediction", "tracin_engine=vmap"])
    assert tracin_checkpoint_files(other, ref / "best.ckpt") == [first]
    files = compute_scores(other, {"tracin"}, ref / "best.ckpt")
    table = read_scores(files["tracin"])
    assert (table.meta["variant"], table.meta["loss"], table.meta["tracin_checkpoints"]) == \
        ("cosine", "prediction", "first")
    assert [c["path"] for c in table.meta["checkpoints"]] == [str(first)]
    cos = table.frame["score"].to_numpy()
    assert np.all(np.abs(cos) <= 1 + 1e-6), "a cosine"
    paper = read_scores(result.out / "scores" / "tracin.parquet")
    assert paper.meta["variant"] == "dot" and not np.allclose(paper.frame["score"].to_numpy(), cos)
