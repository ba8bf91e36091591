"""Score files (coverage, NaN, constant, CSV), hybrid ranks and correlations."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from gradcurriculum.scenario.store import ScenarioStore
from gradcurriculum.valuation.analysis import correlate, spearman
from gradcurriculum.valuation.hybrid import hybrid
from gradcurriculum.valuation.scores import (
    ScoreError,
    export_csv,
    load_scores,
    make_table,
    min_max,
    write_scores,
)


@pytest.fixture
def store(small_store):
    return ScenarioStore(small_store[0])


def table_for(ids, scores, method="x", **meta):
    return make_table(ids, scores, {"method": method, "direction": "higher = more", **meta})


def test_roundtrip_metadata_and_store_order(tmp_path, store):
    ids = store.scenario_ids[store.rows("train")]
    t = table_for(ids[::-1], np.arange(12.0), dataset_hash=store.content_hash, engine="jvp")
    path = write_scores(t, tmp_path / "s.parquet")
    raw = pq.read_schema(path).metadata[b"gradcurriculum"]
    assert b'"engine": "jvp"' in raw
    back = load_scores(path, store)
    assert list(back.ids) == list(ids)  # reordered to store order
    np.testing.assert_allclose(back.frame["score"], np.arange(12.0)[::-1])
    np.testing.assert_allclose(back.frame["score_norm"], np.linspace(1, 0, 12))
    csv = export_csv(back, tmp_path / "s.csv").read_text()
    assert csv.startswith("# format_version: 1") and "scenario_id,score,score_norm" in csv


def test_coverage_errors_name_missing_and_extra(tmp_path, store):
    ids = list(store.scenario_ids[store.rows("train")])
    t = table_for(ids[2:] + ["ghost-1", "ghost-2", "ghost-3"], np.arange(13.0))
    path = write_scores(t, tmp_path / "bad.parquet")
    with pytest.raises(ScoreError) as e:
        load_scores(path, store)
    msg = str(e.value)
    assert "2 missing" in msg and ids[0] in msg and ids[1] in msg
    assert "3 extra" in msg and "ghost-1" in msg


def test_nan_and_constant_scores(tmp_path, store):
    ids = store.scenario_ids[:3]
    with pytest.raises(ScoreError, match="NaN"):
        table_for(ids, [1.0, np.nan, 2.0])
    with pytest.raises(ScoreError, match="all 3 scores are equal"):
        table_for(ids, [1.0, 1.0, 1.0])
    uniform = make_table(ids, [1.0, 1.0, 1.0], {"method": "x"}, constant="uniform")
    assert uniform.frame["score_norm"].tolist() == [0.5] * 3 and "uniform" in uniform.meta["normalisation"]
    # a NaN written by someone else is caught on read: tests/valuation/test_bad_scores.py
    with pytest.raises(ScoreError, match="duplicate"):
        table_for(["a", "a", "b"], [1.0, 2.0, 3.0])
    assert min_max(np.array([2.0, 4.0])).tolist() == [0.0, 1.0]


def test_hybrid_is_mean_percentile_rank():
    ids = ["a", "b", "c", "d"]
    x = table_for(ids, [10.0, 20.0, 30.0, 40.0], "tracin")
    y = table_for(ids[::-1], [4.0, 3.0, 2.0, 1.0], "metadata")  # per id: d=4, c=3, b=2, a=1: same order
    z = table_for(ids, [1.0, 1.0, 5.0, 0.0], "loss")
    h = hybrid([x, y])
    np.testing.assert_allclose(h.series().loc[ids], [0.25, 0.5, 0.75, 1.0])
    h3 = hybrid([x, z], invert=[False, True])  # z reversed: ranks of -z = [2.5, 2.5, 1, 4] / 4
    np.testing.assert_allclose(h3.series().loc[ids], (np.array([1, 2, 3, 4]) + np.array([2.5, 2.5, 1, 4])) / 8)
    assert h.meta["method"] == "hybrid" and [i["method"] for i in h.meta["inputs"]] == ["tracin", "metadata"]
    with pytest.raises(ScoreError, match="missing"):
        hybrid([x, table_for(["a", "b", "c", "e"], [1.0, 2.0, 3.0, 4.0])])


def test_spearman_p_methods():
    rng = np.random.default_rng(0)
    x = np.arange(6.0)
    rho, p, how = spearman(x, x)
    assert rho == pytest.approx(1.0) and how == "exact permutation"
    assert p == pytest.approx(2 / 720)  # of 720 pairings only the identity and the reversal reach |rho| = 1
    rho, p, how = spearman(rng.normal(size=30), rng.normal(size=30))
    assert how.startswith("permutation (") and 0 < p <= 1
    x = rng.normal(size=200)
    rho, p, how = spearman(x, x + rng.normal(size=200))
    assert how == "t-approximation" and p < 1e-6 and rho > 0.5


def test_correlate_writes_table_and_figures(tmp_path, store):
    from gradcurriculum.valuation.metadata import score_metadata

    meta = score_metadata(store, progress=False)
    rng = np.random.default_rng(1)
    tr = make_table(meta.ids, rng.normal(size=len(meta)), {"method": "tracin"})
    res = correlate({"tracin": tr, "metadata": meta, "neg": make_table(meta.ids, -meta.frame["score"],
                                                                        {"method": "x"})}, tmp_path)
    pairs = res["pairs"]
    assert pairs.set_index(["a", "b"]).loc[("metadata", "neg"), "rho"] == pytest.approx(-1.0)
    for name in ("correlations.csv", "correlations.md", "heatmap.png", "heatmap.pdf",
                 "scatter_tracin_metadata.png", "scatter_tracin_metadata.pdf"):
        assert (tmp_path / name).stat().st_size > 0, name
