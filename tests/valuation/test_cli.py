"""``gradcurriculum score ...`` end to end through typer's CliRunner."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.valuation.scores import load_scores, read_scores

runner = CliRunner()


def run(*args, code=0):
    res = runner.invoke(app, ["score", *map(str, args)])
    assert res.exit_code == code, res.output + (str(res.exception) if res.exception else "")
    return res


def test_score_verbs(tmp_path, vstore, ckpts):
    d = vstore.root
    run("tracin", "--data", d, "--ckpt", ckpts[0], "--ckpt", ckpts[1], "--out", tmp_path / "tracin.parquet",
        "--no-progress", "--csv")
    tr = load_scores(tmp_path / "tracin.parquet", vstore)
    assert tr.meta["engine"] == "jvp" and len(tr.meta["checkpoints"]) == 2
    assert (tmp_path / "tracin.csv").is_file()
    for i in range(2):
        run("tracin", "--data", d, "--ckpt", ckpts[0], "--ckpt", ckpts[1], "--shard", f"{i}/2",
            "--out", tmp_path / f"shard{i}.parquet", "--no-progress")
    run("merge", tmp_path / "shard1.parquet", tmp_path / "shard0.parquet", "--out", tmp_path / "merged.parquet")
    np.testing.assert_allclose(load_scores(tmp_path / "merged.parquet", vstore).frame["score"], tr.frame["score"],
                               rtol=1e-6)
    run("meta", "--data", d, "--out", tmp_path / "meta.parquet", "--no-progress")
    run("loss", "--data", d, "--ckpt", ckpts[0], "--out", tmp_path / "loss.parquet", "--no-progress")
    assert read_scores(tmp_path / "loss.parquet").frame["score"].gt(0).all()
    run("hybrid", tmp_path / "tracin.parquet", tmp_path / "meta.parquet", "--out", tmp_path / "hybrid.parquet")
    res = run("correlate", tmp_path / "tracin.parquet", tmp_path / "meta.parquet", tmp_path / "loss.parquet",
              tmp_path / "hybrid.parquet", "--out", tmp_path / "corr")
    assert "rho" in res.output and (tmp_path / "corr" / "heatmap.pdf").is_file()
    assert (tmp_path / "corr" / "scatter_tracin_metadata.png").is_file()


@pytest.mark.filterwarnings("ignore:LiSSA repetitions disagree")
def test_influence_prints_diagnostic(tmp_path, vstore, ckpts):
    res = run("influence", "--data", vstore.root, "--ckpt", ckpts[0], "--out", tmp_path / "inf.parquet",
              "--depth", 2, "--scale", 1e9, "--repetitions", 2, "--params", "head", "--no-progress")
    assert "pairwise cosines" in res.output and "energy" in res.output
    assert read_scores(tmp_path / "inf.parquet").meta["lissa"]["depth"] == 2


def test_bad_input_is_a_clear_error(tmp_path, vstore, ckpts):
    res = run("tracin", "--data", vstore.root, "--ckpt", ckpts[0], "--out", tmp_path / "x.parquet",
              "--val-filter", "scenario_type == 'none'", code=2)
    assert "selects none" in res.output
    res = run("tracin", "--data", vstore.root, "--ckpt", tmp_path / "missing.ckpt", "--out", tmp_path / "x.parquet",
              code=2)
    assert "does not exist" in res.output
    res = run("tracin", "--data", vstore.root, "--ckpt", ckpts[0], "--out", tmp_path / "x.parquet",
              "--shard", "3/2", code=2)
    assert "0 <= i < n" in res.output
    res = run("tracin", "--data", vstore.root, "--ckpt", ckpts[0], "--out", tmp_path / "x.parquet",
              "--engine", "warp", code=2)
    assert "unknown engine" in res.output
