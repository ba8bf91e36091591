"""A malformed score-file corpus (generated here) through ``read_scores`` and the verbs that read score files.

Each case must end in one ``ScoreFileError`` / one ``error: ...`` line naming the file and the key or
column, exit code 2, no traceback and no output left behind. Also: atomic writes of score files and
figures, ``hybrid --invert`` bounds, the option ranges the CLI itself refuses, ``--threads``, and the
progress switch of every long verb.
"""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.valuation.scores import (
    META_KEY,
    SCORE_FORMAT_VERSION,
    ScoreError,
    ScoreFileError,
    make_table,
    read_scores,
    write_scores,
)

IDS = ["s0", "s1", "s2", "s3", "s4"]
runner = CliRunner()


def good_table(scores=(0.5, 2.0, 1.0, 4.0, 3.0)):
    return make_table(IDS, np.asarray(scores), {"method": "x", "direction": "higher = more"})


def _write(path, frame: pd.DataFrame, meta: bytes | None) -> None:
    arrow = pa.Table.from_pandas(frame, preserve_index=False)
    arrow = arrow.replace_schema_metadata(None if meta is None else {META_KEY: meta})
    pq.write_table(arrow, path)


def _meta(**changes) -> bytes:
    meta = {**good_table().meta, **changes}
    return json.dumps({k: v for k, v in meta.items() if v is not None}).encode()


def _frame(**columns) -> pd.DataFrame:
    frame = good_table().frame.copy()
    for name, values in columns.items():
        if values is None:
            frame = frame.drop(columns=name)
        else:
            frame[name] = values
    return frame


# case -> (writer of the bad file, the key or column the message must name)
CASES = {
    "missing_file": (lambda p: None, "no such score file"),
    "not_parquet": (lambda p: p.write_bytes(b"scenario_id,score\ns0,1\n"), "not a parquet score file"),
    "truncated_parquet": (lambda p: p.write_bytes(write_scores(good_table(), p).read_bytes()[:200]),
                          "not a parquet score file"),
    "no_metadata": (lambda p: _write(p, _frame(), None), "'gradcurriculum'"),
    "metadata_not_json": (lambda p: _write(p, _frame(), b"{method: x"), "'gradcurriculum'"),
    "metadata_not_object": (lambda p: _write(p, _frame(), b"[1, 2]"), "'gradcurriculum'"),
    "no_format_version": (lambda p: _write(p, _frame(), _meta(format_version=None)), "'format_version'"),
    "other_format_version": (lambda p: _write(p, _frame(), _meta(format_version=SCORE_FORMAT_VERSION + 1)),
                             "'format_version'"),
    "no_scenario_id": (lambda p: _write(p, _frame(scenario_id=None), _meta()), "'scenario_id'"),
    "null_scenario_id": (lambda p: _write(p, _frame(scenario_id=pd.array(["s0", None, "s2", "s3", "s4"],
                                                                       dtype="string")), _meta()), "'scenario_id'"),
    "duplicate_scenario_id": (lambda p: _write(p, _frame(scenario_id=["s0", "s1", "s1", "s3", "s4"]), _meta()),
                              "'scenario_id'"),
    "no_score": (lambda p: _write(p, _frame(score=None), _meta()), "'score'"),
    "text_score": (lambda p: _write(p, _frame(score=["1", "2", "x", "4", "5"]), _meta()), "'score'"),
    "nan_score": (lambda p: _write(p, _frame(score=[1.0, np.nan, 3.0, 4.0, 5.0]), _meta()), "'score'"),
    "inf_score": (lambda p: _write(p, _frame(score=[1.0, np.inf, 3.0, 4.0, 5.0]), _meta()), "'score'"),
    "no_score_norm": (lambda p: _write(p, _frame(score_norm=None), _meta()), "'score_norm'"),
    "score_norm_above_1": (lambda p: _write(p, _frame(score_norm=[0.0, 0.5, 1.5, 0.2, 1.0]), _meta()),
                           "'score_norm'"),
    "score_norm_below_0": (lambda p: _write(p, _frame(score_norm=[0.0, -0.1, 0.5, 0.2, 1.0]), _meta()),
                           "'score_norm'"),
    "nan_score_norm": (lambda p: _write(p, _frame(score_norm=[0.0, np.nan, 0.5, 0.2, 1.0]), _meta()),
                       "'score_norm'"),
    "bool_score_norm": (lambda p: _write(p, _frame(score_norm=[True, False, True, False, True]), _meta()),
                        "'score_norm'"),
}


def bad_file(tmp_path, case: str):
    path = tmp_path / f"bad_{case}.parquet"
    CASES[case][0](path)
    return path, CASES[case][1]


@pytest.mark.parametrize("case", sorted(CASES))
def test_read_scores_names_file_and_column(tmp_path, case):
    path, token = bad_file(tmp_path, case)
    with pytest.raises(ScoreFileError) as e:
        read_scores(path)
    msg = str(e.value)
    assert str(path) in msg and token in msg and "\n" not in msg


def test_good_file_passes_and_error_class_is_exported(tmp_path):
    from gradcurriculum import valuation

    back = read_scores(write_scores(good_table(), tmp_path / "good.parquet"))
    assert list(back.ids) == IDS and back.frame["score_norm"].between(0, 1).all()
    assert valuation.ScoreFileError is ScoreFileError and issubclass(ScoreFileError, ScoreError)
    assert issubclass(ScoreFileError, ValueError)


def _cli(args):
    return runner.invoke(app, ["score", *map(str, args)])


def _assert_one_error_line(res, path, token):
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert str(path) in lines[0] and token in lines[0]
    assert "Traceback" not in res.output


@pytest.mark.parametrize("verb", ["hybrid", "correlate"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_cli_reader_verbs_reject_bad_files(tmp_path, verb, case):
    inputs = tmp_path / "in"
    inputs.mkdir()
    good = write_scores(good_table(), inputs / "good.parquet")
    path, token = bad_file(inputs, case)
    before = sorted(p.name for p in inputs.iterdir())
    out = tmp_path / ("hybrid.parquet" if verb == "hybrid" else "corr")
    res = _cli([verb, good, path, "--out", out])
    _assert_one_error_line(res, path, token)
    assert not out.exists()
    assert sorted(p.name for p in inputs.iterdir()) == before and list(tmp_path.iterdir()) == [inputs]


def test_merge_rejects_bad_shard(tmp_path):
    path, token = bad_file(tmp_path, "nan_score")
    res = _cli(["merge", path, "--out", tmp_path / "m.parquet"])
    _assert_one_error_line(res, path, token)
    assert not (tmp_path / "m.parquet").exists()


# --- hybrid --invert ---------------------------------------------------------------------


@pytest.mark.parametrize("position", [2, 5, -1])
def test_hybrid_invert_out_of_range_is_refused(tmp_path, position):
    a = write_scores(good_table(), tmp_path / "a.parquet")
    b = write_scores(good_table((5, 4, 3, 2, 1)), tmp_path / "b.parquet")
    res = _cli(["hybrid", a, b, "--invert", position, "--out", tmp_path / "h.parquet"])
    assert res.exit_code == 2, res.output
    assert res.stderr.strip() == (f"error: --invert {position}: no input at that position; positions are 0 to 1 "
                                  "for the 2 score files given")
    assert not (tmp_path / "h.parquet").exists()


def test_hybrid_invert_in_range_flips_that_input(tmp_path):
    a = write_scores(good_table(), tmp_path / "a.parquet")
    b = write_scores(good_table((-0.5, -2.0, -1.0, -4.0, -3.0)), tmp_path / "b.parquet")  # a, negated
    res = _cli(["hybrid", a, b, "--invert", 1, "--out", tmp_path / "h.parquet"])
    assert res.exit_code == 0, res.output
    h = read_scores(tmp_path / "h.parquet")
    assert [i["inverted"] for i in h.meta["inputs"]] == [False, True]
    # b reversed ranks like a, so the hybrid is a's percentile ranks
    np.testing.assert_allclose(h.series().loc[IDS], pd.Series([0.5, 2.0, 1.0, 4.0, 3.0]).rank(pct=True))


# --- atomic writes -----------------------------------------------------------------------


def test_failed_score_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = write_scores(good_table(), tmp_path / "s.parquet")
    old = path.read_bytes()

    def broken(table, where, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("gradcurriculum.valuation.scores.pq.write_table", broken)
    with pytest.raises(OSError, match="disk full"):
        write_scores(good_table((9, 8, 7, 6, 5)), path)
    assert path.read_bytes() == old and [p.name for p in tmp_path.iterdir()] == ["s.parquet"]


def test_failed_figure_render_keeps_the_old_figure(tmp_path, monkeypatch):
    """A savefig that dies half-way (writes some bytes, then raises) must not touch the existing figure."""
    from matplotlib.figure import Figure

    from gradcurriculum.valuation.analysis import correlate

    tables = {"a": good_table(), "b": good_table((5, 4, 3, 2, 1)), "c": good_table((1, 3, 2, 5, 4))}
    correlate(tables, tmp_path)
    old = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert {"heatmap.png", "heatmap.pdf"} <= set(old)

    def half_written(self, fname, *args, **kwargs):
        with open(fname, "wb") as fh:
            fh.write(b"partial")
        raise OSError("renderer died")

    monkeypatch.setattr(Figure, "savefig", half_written)
    with pytest.raises(OSError, match="renderer died"):
        correlate(tables, tmp_path)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == old  # same files, same bytes, no temp left


# --- option ranges, --threads, --progress --------------------------------------------------


def _refuse_library(monkeypatch):
    def called(*args, **kwargs):
        raise AssertionError("the library was called although the CLI should have refused the options")

    for mod, fn in (("tracin", "score_tracin"), ("metadata", "score_metadata"), ("loss", "score_loss"),
                    ("influence", "score_influence")):
        monkeypatch.setattr(f"gradcurriculum.valuation.{mod}.{fn}", called)


BASE = {
    "tracin": ["tracin", "--data", "d", "--ckpt", "c", "--out", "o.parquet"],
    "meta": ["meta", "--data", "d", "--out", "o.parquet"],
    "loss": ["loss", "--data", "d", "--ckpt", "c", "--out", "o.parquet"],
    "influence": ["influence", "--data", "d", "--ckpt", "c", "--out", "o.parquet"],
}
OUT_OF_RANGE = [
    ("tracin", "--batch-size", "0"), ("tracin", "--limit", "0"), ("tracin", "--limit", "-3"),
    ("meta", "--threads", "0"), ("meta", "--split", "training"),
    ("loss", "--batch-size", "0"),
    ("influence", "--batch-size", "0"), ("influence", "--limit", "0"), ("influence", "--depth", "0"),
    ("influence", "--repetitions", "0"), ("influence", "--lissa-batch", "0"), ("influence", "--damping", "-0.1"),
    ("influence", "--scale", "0"),
]


@pytest.mark.parametrize(("verb", "option", "value"), OUT_OF_RANGE)
def test_out_of_range_options_are_refused_by_the_cli(tmp_path, monkeypatch, verb, option, value):
    _refuse_library(monkeypatch)
    monkeypatch.chdir(tmp_path)
    res = _cli([*BASE[verb], option, value])
    assert res.exit_code == 2, res.output
    assert "Invalid value" in res.output and option in res.output
    assert not (tmp_path / "o.parquet").exists()


def test_meta_takes_threads_not_workers(tmp_path, vstore):
    res = _cli(["meta", "--data", vstore.root, "--out", tmp_path / "m.parquet", "--threads", 2, "--no-progress"])
    assert res.exit_code == 0, res.output
    single = _cli(["meta", "--data", vstore.root, "--out", tmp_path / "s.parquet", "--no-progress"])
    assert single.exit_code == 0, single.output
    pd.testing.assert_frame_equal(read_scores(tmp_path / "m.parquet").frame, read_scores(tmp_path / "s.parquet").frame)
    res = _cli(["meta", "--data", vstore.root, "--out", tmp_path / "w.parquet", "--workers", 2])
    assert res.exit_code == 2 and "--workers" in res.output and not (tmp_path / "w.parquet").exists()


@pytest.mark.parametrize("verb", sorted(BASE))
@pytest.mark.parametrize("progress", [True, False])
def test_every_long_verb_passes_the_progress_switch(tmp_path, monkeypatch, verb, progress):
    seen = {}

    def fake(*args, progress=None, **kwargs):
        seen["progress"] = progress
        t = good_table()
        t.meta["lissa_diagnostic"] = {"pairwise_cosine": {}, "energy_share": 1.0, "agree": True}
        return t

    for mod, fn in (("tracin", "score_tracin"), ("metadata", "score_metadata"), ("loss", "score_loss"),
                    ("influence", "score_influence")):
        monkeypatch.setattr(f"gradcurriculum.valuation.{mod}.{fn}", fake)
    monkeypatch.chdir(tmp_path)
    res = _cli([*BASE[verb], "--progress" if progress else "--no-progress"])
    assert res.exit_code == 0, res.output
    assert seen == {"progress": progress}


def test_dead_registries_are_gone():
    from gradcurriculum.valuation import engines

    assert importlib.util.find_spec("gradcurriculum.valuation.scorer") is None
    assert not hasattr(engines, "register_engine")
