"""Sharded scoring (``valuation.sharded``): equal to the unsharded run, Ray == local, g_val once per
checkpoint, resume, retries, and ``score loss --shards``.

The store (``vstore``) has 8 training rows; at batch size 2 they make 4 batches, which 3 shards cut
into runs of 2, 1 and 1 batches (4, 2, 2 rows). Ray tests come last in the file: the module's Ray
instance starts on first use, and the local pools of the earlier tests fork before it exists.
"""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

import gradcurriculum.valuation.sharded as sharded
import gradcurriculum.valuation.tracin as tracin
from gradcurriculum.cli import app
from gradcurriculum.valuation.loss import score_loss
from gradcurriculum.valuation.scores import ScoreError, read_scores
from gradcurriculum.valuation.sharded import ShardFailed, score_loss_sharded, score_tracin_sharded
from gradcurriculum.valuation.tracin import score_tracin

BATCH = 2
SHARD_ROWS = (4, 2, 2)  # by hand: 4 batches of 2 into 3 near-equal runs of batches: 2, 1, 1
TIMING = ("wall_time_s",)


def no_timing(meta: dict) -> dict:
    return {k: v for k, v in meta.items() if k not in TIMING}


def score_columns(table) -> list[str]:
    return [c for c in table.frame.columns if c != "scenario_id"]


def assert_same_scores(a, b, columns=None) -> None:
    """Same ids in the same order and bit-identical score columns."""
    assert list(a.ids) == list(b.ids)
    for c in columns or ["score"]:
        np.testing.assert_array_equal(a.frame[c].to_numpy(), b.frame[c].to_numpy(), err_msg=c)


@pytest.fixture(scope="module")
def unsharded(vstore, ckpts):
    return score_tracin(vstore, ckpts, batch_size=BATCH, progress=False)


def test_sharded_local_equals_unsharded(tmp_path, vstore, ckpts, unsharded):
    out = tmp_path / "tracin.parquet"
    run = score_tracin_sharded(vstore, ckpts, out, 3, workers=2, batch_size=BATCH, progress=False)
    assert run.computed == [0, 1, 2] and run.reused == []
    assert_same_scores(run.table, unsharded, ["score", "score_norm", "tracin_ckpt0", "tracin_ckpt1"])
    assert_same_scores(read_scores(out), unsharded)
    sizes = [len(read_scores(sharded.shard_path(run.shard_dir, i, 3))) for i in range(3)]
    assert tuple(sizes) == SHARD_ROWS
    assert run.table.meta["merged_shards"] == 3 and run.table.meta["device"] == "cpu"


def test_hand_shards_cut_at_batches_merge_bit_identical(vstore, ckpts):
    """``shard_align``: blocks of whole batches, so each batch is the unsharded run's."""
    aligned = [score_tracin(vstore, ckpts, batch_size=4, shard=(i, 2), shard_align=4, progress=False)
               for i in range(2)]
    full = score_tracin(vstore, ckpts, batch_size=4, progress=False)
    merged = tracin.merge_shards(aligned)
    assert_same_scores(merged, full)
    rows = vstore.rows("train")
    assert len(tracin.shard_rows(rows, (0, 3), align=4)) == 4 and len(tracin.shard_rows(rows, (2, 3), align=4)) == 0


def test_g_val_computed_once_per_checkpoint(tmp_path, vstore, ckpts, unsharded, monkeypatch):
    """The driver computes g_val (one ``mean_gradient`` per checkpoint) and the 3 shards reuse it."""
    calls = []
    real = tracin.mean_gradient

    def spy(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(tracin, "mean_gradient", spy)
    run = score_tracin_sharded(vstore, ckpts, tmp_path / "t.parquet", 3, batch_size=BATCH, progress=False)
    assert len(calls) == len(ckpts)  # once per checkpoint, not once per shard and checkpoint
    assert_same_scores(run.table, unsharded)
    calls.clear()
    for i in range(3):  # the spy can count more: hand-run shards each recompute g_val
        score_tracin(vstore, ckpts, batch_size=BATCH, shard=(i, 3), shard_align=BATCH, progress=False)
    assert len(calls) == 3 * len(ckpts)


def test_resume_computes_only_the_missing_shard(tmp_path, vstore, ckpts, monkeypatch):
    out = tmp_path / "t.parquet"
    first = score_tracin_sharded(vstore, ckpts, out, 3, batch_size=BATCH, progress=False)
    sharded.shard_path(first.shard_dir, 1, 3).unlink()
    ran, grads = [], []
    real_run, real_grad = sharded._run_shard, tracin.mean_gradient
    monkeypatch.setattr(sharded, "_run_shard", lambda job, shared: ran.append(job.index) or real_run(job, shared))
    monkeypatch.setattr(tracin, "mean_gradient", lambda *a, **k: grads.append(1) or real_grad(*a, **k))
    again = score_tracin_sharded(vstore, ckpts, out, 3, batch_size=BATCH, progress=False)
    assert ran == [1] and again.computed == [1] and again.reused == [0, 2]
    assert_same_scores(again.table, first.table, score_columns(first.table))
    assert no_timing(again.table.meta) == no_timing(first.table.meta)
    ran.clear(), grads.clear()
    done = score_tracin_sharded(vstore, ckpts, out, 3, batch_size=BATCH, progress=False)
    assert ran == [] and grads == [] and done.computed == []  # nothing missing: no task, no g_val


def test_shard_of_another_job_is_refused_naming_the_file(tmp_path, vstore, ckpts):
    out = tmp_path / "t.parquet"
    score_tracin_sharded(vstore, ckpts, out, 3, batch_size=BATCH, progress=False)
    with pytest.raises(ScoreError, match=r"shard-0-of-3\.parquet: shard of another scoring job.*weighting"):
        score_tracin_sharded(vstore, ckpts, out, 3, batch_size=BATCH, weighting="uniform", progress=False)
    with pytest.raises(ScoreError, match=r"checkpoints_sha256"):
        score_tracin_sharded(vstore, ckpts[:1], out, 3, batch_size=BATCH, progress=False)


def test_failing_shard_is_retried_then_reported(tmp_path, vstore, ckpts, unsharded, monkeypatch):
    attempts = []
    real = sharded._run_shard

    def flaky(job, shared):
        attempts.append(job.index)
        if job.index == 1 and attempts.count(1) == 1:
            raise RuntimeError("transient failure")
        return real(job, shared)

    monkeypatch.setattr(sharded, "_run_shard", flaky)
    run = score_tracin_sharded(vstore, ckpts, tmp_path / "a.parquet", 3, batch_size=BATCH, retries=1, progress=False)
    assert attempts == [0, 1, 1, 2]
    assert_same_scores(run.table, unsharded)

    def broken(job, shared):
        if job.index == 1:
            raise RuntimeError("disk on fire")
        return real(job, shared)

    monkeypatch.setattr(sharded, "_run_shard", broken)
    rows = vstore.rows("train")[4:6]  # shard 1 by hand (SHARD_ROWS): rows 4 and 5
    with pytest.raises(ShardFailed) as e:
        score_tracin_sharded(vstore, ckpts, tmp_path / "b.parquet", 3, batch_size=BATCH, retries=2, progress=False)
    msg = str(e.value)
    assert e.value.shard == 1 and "shard 1 of 3" in msg and f"store rows {rows[0]}..{rows[-1]}" in msg
    assert str([str(x) for x in vstore.scenario_ids[rows]]) in msg and "3 attempt(s)" in msg and "disk on fire" in msg


def test_loss_shards_cli_equals_unsharded(tmp_path, vstore, ckpts):
    runner = CliRunner()
    base = ["score", "loss", "--data", str(vstore.root), "--ckpt", str(ckpts[0]), "--batch-size", str(BATCH),
            "--no-progress"]
    res = runner.invoke(app, [*base, "--out", str(tmp_path / "full.parquet")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, [*base, "--out", str(tmp_path / "sh.parquet"), "--shards", "3", "--workers", "2"])
    assert res.exit_code == 0, res.output
    assert "computed 3 of 3 shard(s)" in res.output
    full, sh = read_scores(tmp_path / "full.parquet"), read_scores(tmp_path / "sh.parquet")
    assert_same_scores(sh, full, score_columns(full))
    assert (tmp_path / "sh.parquet.shards" / "shard-2-of-3.parquet").is_file()
    direct = score_loss(vstore, ckpts[0], batch_size=BATCH, progress=False)  # and the API agrees with the CLI
    assert_same_scores(direct, full, score_columns(full))


def test_cli_failing_shard_exits_1_naming_it(tmp_path, vstore, ckpts, monkeypatch):
    monkeypatch.setattr(sharded, "_run_shard", lambda job, shared: 1 / 0 if job.index == 2 else 0)
    res = CliRunner().invoke(app, ["score", "tracin", "--data", str(vstore.root), "--ckpt", str(ckpts[0]),
                                   "--out", str(tmp_path / "t.parquet"), "--shards", "3", "--batch-size", str(BATCH),
                                   "--retries", "0", "--no-progress"])
    assert res.exit_code == 1 and "error: shard 2 of 3" in res.output and "ZeroDivisionError" in res.output


def test_too_many_shards_is_a_clear_error(tmp_path, vstore, ckpts):
    with pytest.raises(ScoreError, match="only 1 batch"):
        score_loss_sharded(vstore, ckpts[0], tmp_path / "l.parquet", 2, batch_size=32, progress=False)


# --- Ray (last: the module's Ray instance starts here) -----------------------------------------


def test_ray_equals_local(tmp_path, vstore, ckpts, local_ray):
    local = score_tracin_sharded(vstore, ckpts, tmp_path / "local.parquet", 3, batch_size=BATCH, progress=False)
    ray = score_tracin_sharded(vstore, ckpts, tmp_path / "ray.parquet", 3, backend="ray", workers=2,
                               batch_size=BATCH, progress=False)
    assert ray.computed == [0, 1, 2]
    assert_same_scores(ray.table, local.table, score_columns(local.table))
    assert no_timing(ray.table.meta) == no_timing(local.table.meta)
    for i in range(3):  # every shard file too
        a, b = (read_scores(sharded.shard_path(r.shard_dir, i, 3)) for r in (local, ray))
        assert_same_scores(a, b, score_columns(a))
        assert no_timing(a.meta) == no_timing(b.meta)

    # The CLI's --backend ray for both sharded verbs (N = --workers = 2) against local in-process
    # shards (no fork now that this process runs Ray).
    runner = CliRunner()
    for verb, extra in (("tracin", ["--ckpt", str(ckpts[1])]), ("loss", [])):
        args = ["score", verb, "--data", str(vstore.root), "--ckpt", str(ckpts[0]), *extra, "--batch-size",
                str(BATCH), "--no-progress"]
        for backend, how in (("local", ["--shards", "2"]), ("ray", ["--backend", "ray", "--workers", "2"])):
            res = runner.invoke(app, [*args, "--out", str(tmp_path / f"{verb}-{backend}.parquet"), *how])
            assert res.exit_code == 0, res.output
        a, b = (read_scores(tmp_path / f"{verb}-{backend}.parquet") for backend in ("local", "ray"))
        assert a.meta["merged_shards"] == 2
        assert_same_scores(a, b, score_columns(a))
        assert no_timing(a.meta) == no_timing(b.meta)


@pytest.mark.filterwarnings("ignore:LiSSA repetitions disagree")
def test_influence_on_ray_equals_one_process(vstore, ckpts, local_ray):
    """score influence --backend ray: LiSSA's repetitions and the dot pass's blocks as Ray tasks give
    the one-process scores and diagnostic exactly (1 torch thread everywhere)."""
    from gradcurriculum.valuation.influence import LissaConfig, score_influence

    cfg = LissaConfig(depth=3, damping=0.1, scale=1e9, repetitions=2, batch_size=2)
    one = score_influence(vstore, ckpts[0], cfg, progress=False, device="cpu", batch_size=2)
    ray = score_influence(vstore, ckpts[0], cfg, progress=False, device="cpu", batch_size=2, backend="ray",
                          workers=2, threads=1)
    np.testing.assert_array_equal(one.frame["score"].to_numpy(), ray.frame["score"].to_numpy())
    assert one.meta["lissa_diagnostic"] == ray.meta["lissa_diagnostic"]
    assert no_timing(one.meta) == no_timing(ray.meta)
