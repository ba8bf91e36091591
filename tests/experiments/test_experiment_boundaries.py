"""Boundaries of the experiment layer: honest exit codes, validated grid keys and score files,
outputs written whole or not at all (figures, report directory, tables), and one palette."""

from __future__ import annotations

import json
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
import pytest  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from gradcurriculum.cli import app  # noqa: E402
from gradcurriculum.config import ConfigError  # noqa: E402
from gradcurriculum.experiments.grid import (  # noqa: E402
    GridConfig,
    GridError,
    GridResult,
    RunOutcome,
    _spec,
    compute_scores,
    execute_run,
    load_grid_config,
    run_dir_of,
    run_grid,
)
from gradcurriculum.scenario.store import write_store  # noqa: E402
from scenes import make_items  # noqa: E402

runner = CliRunner()
SRC = Path(__file__).resolve().parents[2] / "src" / "gradcurriculum"


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_store(tmp_path_factory.mktemp("bnd") / "store",
                       make_items(20, seed=1) + make_items(6, seed=2, split="val"))


def grid_args(store, out, *extra):
    return [f"data={store}", f"out={out}", "seeds=[1,2]", "max_parallel=1", "progress=false", "train.epochs=1",
            *extra]


def _foreign_run_dir(out, method, seed):
    """A run directory the trainer refuses (another run's config): a deterministic failed run."""
    bad = run_dir_of(out, method, seed)
    bad.mkdir(parents=True)
    (bad / "config.yaml").write_text("someone: else\n")
    return bad


# ---------------------------------------------------------------- grid keys


@pytest.mark.parametrize("override, message", [
    ("tracin_checkpoints=last", "key 'tracin_checkpoints': 'last' is not one of ('final', 'best', 'all', 'first')"),
    ("mechanism=both", "key 'mechanism': 'both' is not one of ('loss', 'sampling')"),
    ("max_parallel=-1", "key 'max_parallel': must be >= 0, got -1"),
    ("closed_loop_replan_every=0", "key 'closed_loop_replan_every': must be >= 1, got 0"),
    ("closed_loop_horizon_s=0", "key 'closed_loop_horizon_s': must be > 0, got 0.0"),
    ("closed_loop_agents=[replay]", "key 'closed_loop_agents': need distinct modes out of ['nonreactive', 'reactive']"),
    ("closed_loop_agents=[]", "key 'closed_loop_agents': need distinct modes"),
    ("e_ramp=1", "key 'e_ramp': must be > e_warm (1), got 1"),
])
def test_grid_keys_are_validated(store, tmp_path, override, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_grid_config("tiny", grid_args(store, tmp_path / "g", override))
    for ok in ("final", "best", "all"):
        assert load_grid_config("tiny", grid_args(store, tmp_path / "g", f"tracin_checkpoints={ok}"))


def test_grid_key_error_reaches_the_cli_as_bad_input(store, tmp_path):
    r = runner.invoke(app, ["experiment", "run", "--preset", "tiny", "--data", str(store), "--out", str(tmp_path / "g"),
                            "tracin_checkpoints=newest"])
    assert r.exit_code == 2 and "tracin_checkpoints" in r.output and "'final', 'best', 'all'" in r.output


# ---------------------------------------------------------------- score files


def _rewrite_score_norm(path: Path, values) -> None:
    """Replace the score_norm column of a score file, keeping its provenance metadata."""
    table = pq.read_table(path)
    i = table.schema.get_field_index("score_norm")
    table = table.set_column(i, "score_norm", pa.array(values, pa.float64()))
    pq.write_table(table, path)


@pytest.fixture(scope="module")
def metadata_scores(store, tmp_path_factory):
    cfg = load_grid_config("tiny", grid_args(store, tmp_path_factory.mktemp("scores") / "g", "methods=[metadata]"))
    return Path(compute_scores(cfg, {"metadata"}, None)["metadata"])


@pytest.mark.parametrize("bad", [np.nan, 1.5, -0.1])
def test_a_run_refuses_a_score_file_with_bad_score_norm_naming_it(store, metadata_scores, tmp_path, bad):
    broken = tmp_path / "metadata.parquet"
    broken.write_bytes(metadata_scores.read_bytes())
    values = pq.read_table(broken)["score_norm"].to_numpy().copy()
    values[3] = bad
    _rewrite_score_norm(broken, values)
    cfg = load_grid_config("tiny", grid_args(store, tmp_path / "g", "methods=[metadata]"))
    outcome = execute_run(_spec(cfg, "metadata", 1, {"metadata": str(broken)}))
    assert outcome.status == "failed"
    assert str(broken) in outcome.error and "score_norm" in outcome.error
    assert not (run_dir_of(cfg.out, "metadata", 1) / "metrics.jsonl").exists(), "nothing was trained"


def test_the_grid_refuses_a_corrupted_score_file_it_would_reuse(store, metadata_scores, tmp_path):
    out = tmp_path / "g"
    (out / "scores").mkdir(parents=True)
    broken = out / "scores" / "metadata.parquet"
    broken.write_bytes(metadata_scores.read_bytes())
    values = pq.read_table(broken)["score_norm"].to_numpy().copy()
    values[0] = np.nan
    _rewrite_score_norm(broken, values)
    cfg = load_grid_config("tiny", grid_args(store, out, "methods=[metadata]"))
    with pytest.raises(GridError, match=re.escape(str(broken))):
        run_grid(cfg)
    r = runner.invoke(app, ["experiment", "run", "--preset", "tiny", "--data", str(store), "--out", str(out),
                            "--methods", "metadata", "--seeds", "1,2", "max_parallel=1", "progress=false",
                            "train.epochs=1"])
    assert r.exit_code == 2 and str(broken) in r.output and "Traceback" not in r.output
    assert not run_dir_of(out, "metadata", 1).exists(), "no run started on bad scores"


# ---------------------------------------------------------------- exit codes


def test_experiment_run_exits_1_and_names_the_failed_run(store, tmp_path):
    out = tmp_path / "g"
    bad = _foreign_run_dir(out, "uniform", 2)
    args = ["experiment", "run", "--preset", "tiny", "--data", str(store), "--out", str(out), "--methods", "uniform",
            "--seeds", "1,2", "max_parallel=1", "train.epochs=1", "--no-progress"]
    r = runner.invoke(app, args)
    assert r.exit_code == 1, r.output
    assert "failed: method=uniform seed=2: RunDirError" in r.output and str(bad / "FAILED") in r.output
    assert "1 of 2 runs failed" in r.output
    assert "method=uniform seed=1" not in r.output, "only the failed run is listed"
    assert (run_dir_of(out, "uniform", 1) / "DONE").exists()
    (bad / "config.yaml").unlink()
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "failed" not in r.output


def test_a_failed_reference_run_exits_1_not_2(store, tmp_path):
    """The reference run failing is a failed run (exit 1), not bad input (2); nothing else is trained."""
    out = tmp_path / "g"
    _foreign_run_dir(out, "uniform", 1)  # the reference run of a grid with uniform and a TracIn method
    r = runner.invoke(app, ["experiment", "run", "--preset", "tiny", "--data", str(store), "--out", str(out),
                            "--methods", "uniform,tracin_proponents", "--seeds", "1", "--no-progress"])
    assert r.exit_code == 1, r.output
    assert "the reference run" in r.output and "RunDirError" in r.output and "FAILED" in r.output
    assert not (out / "tracin_proponents").exists()


def _fake_result(out: Path, failed: bool) -> GridResult:
    outcomes = [RunOutcome("uniform", 1, "done", 1.0)]
    if failed:
        outcomes.append(RunOutcome("metadata", 1, "failed", 1.0, "ValueError: broken on purpose"))
    return GridResult(out, outcomes, pd.DataFrame(), pd.DataFrame(), 2.0)


@pytest.mark.parametrize("failed, code", [(True, 1), (False, 0)])
def test_demo_exit_code_follows_the_runs(monkeypatch, tmp_path, failed, code):
    import gradcurriculum.experiments.demo as demo

    seen = {}

    def fake_run_demo(out, workers, progress=True):  # run_demo's signature: the CLI passes nothing else
        seen["progress"] = progress
        return _fake_result(Path(out) / "runs", failed), Path(out) / "report" / "report.html"

    monkeypatch.setattr(demo, "run_demo", fake_run_demo)
    r = runner.invoke(app, ["demo", "--out", str(tmp_path), "--no-progress"])
    assert r.exit_code == code, r.output
    assert seen["progress"] is False
    assert ("failed: method=metadata seed=1: ValueError: broken on purpose" in r.output) == failed
    r = runner.invoke(app, ["demo", "--out", str(tmp_path), "--workers", "0"])
    assert r.exit_code == 2 and "--workers" in r.output


def test_experiment_run_progress_switch_reaches_the_grid(monkeypatch, store, tmp_path):
    import gradcurriculum.experiments.grid as grid

    seen = []

    def fake_run_grid(cfg):
        seen.append(cfg.progress)
        return _fake_result(Path(cfg.out), failed=False)

    monkeypatch.setattr(grid, "run_grid", fake_run_grid)
    base = ["experiment", "run", "--preset", "tiny", "--data", str(store), "--out", str(tmp_path / "g")]
    for extra in (["--no-progress"], ["progress=false", "--progress"], ["progress=false"], []):
        assert runner.invoke(app, [*base, *extra]).exit_code == 0
    assert seen == [False, True, False, True], "the flag wins over the progress= key"


def test_demo_whose_runs_all_failed_reports_them_instead_of_crashing(monkeypatch, store, tmp_path):
    import gradcurriculum.experiments.demo as demo

    monkeypatch.setattr(demo, "ensure_demo_data", lambda root, workers, progress=True: store)
    _foreign_run_dir(tmp_path / "runs", "uniform", 1)
    result, report = demo.run_demo(tmp_path, 1, ["methods=[uniform]", "seeds=[1]", "train.epochs=1",
                                                 "closed_loop=false"], progress=False)
    assert report is None and not (tmp_path / "report").exists()
    assert [(o.method, o.seed, o.status) for o in result.outcomes] == [("uniform", 1, "failed")]


# ---------------------------------------------------------------- whole or absent


def test_io_table_and_figure_helpers_write_whole_files(tmp_path, monkeypatch):
    from gradcurriculum.io import atomic_path, save_figure_atomic, write_table_atomic

    df = pd.DataFrame({"a": [1, 2], "b": ["x", "y"]})
    pd.testing.assert_frame_equal(pd.read_parquet(write_table_atomic(df, tmp_path / "t.parquet")), df)
    pd.testing.assert_frame_equal(pd.read_csv(write_table_atomic(df, tmp_path / "t.csv")), df)
    fig, _ = plt.subplots()
    assert save_figure_atomic(fig, tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"
    plt.close(fig)
    (tmp_path / "keep.csv").write_text("old\n")
    with pytest.raises(OSError, match="disk full"), atomic_path(tmp_path / "keep.csv") as tmp:
        tmp.write_text("half")
        raise OSError("disk full")
    assert (tmp_path / "keep.csv").read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.png", "keep.csv", "t.csv", "t.parquet"]


def test_figure_save_leaves_the_old_files_when_a_format_fails(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    from gradcurriculum.experiments import figures

    (tmp_path / "bar.png").write_text("old png")
    (tmp_path / "bar.pdf").write_text("old pdf")
    real = Figure.savefig

    def half_pdf(self, fname, *args, **kwargs):
        if str(fname).endswith(".pdf"):
            Path(fname).write_text("half a pdf")
            raise OSError("disk full")
        return real(self, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", half_pdf)
    fig, ax = plt.subplots()
    ax.plot([0, 1])
    with pytest.raises(OSError, match="disk full"):
        figures.save(fig, tmp_path / "bar")
    assert (tmp_path / "bar.pdf").read_text() == "old pdf"
    assert (tmp_path / "bar.png").read_bytes()[:4] == b"\x89PNG", "the png was complete, so it was replaced"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bar.pdf", "bar.png"], "no temporary file is left"


@pytest.fixture
def small_grid(tmp_path, store):
    """A grid directory with results, curves and grid.yaml written by hand (no training)."""
    grid = tmp_path / "grid"
    grid.mkdir()
    methods, seeds = ["uniform", "metadata"], [1, 2]
    rows, curves = [], []
    for i, m in enumerate(methods):
        for s in seeds:
            for metric in ("plan_ade", "plan_fde", "plan_ahe", "plan_fhe", "pred_ade", "pred_fde", "val_loss"):
                rows.append({"method": m, "seed": s, "metric": metric, "value": 1.0 + i + 0.1 * s, "best_epoch": 2,
                             "wall_time_s": 1.0})
                curves += [{"method": m, "seed": s, "epoch": e, "metric": metric, "value": 2.0 - 0.1 * e + i}
                           for e in (1, 2)]
    pd.DataFrame(rows).to_parquet(grid / "results.parquet")
    pd.DataFrame(curves).to_parquet(grid / "curves.parquet")
    cfg = OmegaConf.structured(GridConfig(data=str(store), out=str(grid), methods=methods, seeds=seeds))
    (grid / "grid.yaml").write_text(OmegaConf.to_yaml(cfg))
    return grid


def test_report_directory_is_replaced_whole(small_grid, tmp_path, monkeypatch):
    from gradcurriculum.experiments import figures
    from gradcurriculum.experiments.report import build_report

    out = tmp_path / "report"
    first = build_report(small_grid, out)
    assert first.out == out and all(png.exists() and png.parent == out / "figures" for _, _, png in first.figures)
    (out / "figures" / "stale.png").write_text("from an older report")
    build_report(small_grid, out)
    assert not (out / "figures" / "stale.png").exists(), "a rerun replaces the report whole"
    md = (out / "report.md").read_text()

    def broken(*args, **kwargs):
        raise RuntimeError("figure code broke")

    monkeypatch.setattr(figures, "dot_whisker", broken)
    with pytest.raises(RuntimeError, match="figure code broke"):
        build_report(small_grid, out)
    assert (out / "report.md").read_text() == md, "a failed rebuild leaves the previous report"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid", "report"], "no temporary directory is left"


def test_report_refuses_to_replace_a_directory_that_is_not_a_report(small_grid, tmp_path):
    from gradcurriculum.experiments.report import build_report

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    with pytest.raises(GridError, match=re.escape(f"report directory {mine}: not empty and not a report")):
        build_report(small_grid, mine)
    assert (mine / "thesis.tex").read_text() == "precious"
    with pytest.raises(GridError, match="would replace the grid"):
        build_report(small_grid, small_grid)
    r = runner.invoke(app, ["report", str(small_grid), "--out", str(mine)])
    assert r.exit_code == 2 and "not a report" in r.output


# ---------------------------------------------------------------- one palette


def test_colours_are_defined_in_the_palette_only():
    """No hex colour literal outside palette.py (report.py's page CSS is styling, not a data colour)."""
    hex_colour = re.compile(r"[\"']#[0-9A-Fa-f]{6}[\"']")
    offenders = [f"{p.relative_to(SRC)}:{n}" for p in SRC.rglob("*.py") if p.name != "palette.py"
                 and p.relative_to(SRC).as_posix() != "experiments/report.py"
                 for n, line in enumerate(p.read_text().splitlines(), 1) if hex_colour.search(line)]
    assert not offenders, offenders
    from gradcurriculum import palette
    from gradcurriculum.closedloop import animation
    from gradcurriculum.experiments import figures
    from gradcurriculum.scenario import plot

    assert figures.OKABE_ITO is palette.OKABE_ITO and plot.LIGHT_COLOURS is palette.LIGHTS
    assert list(animation.KIND_COLOURS.values()) == list(palette.AGENT_KINDS)


def test_stats_json_is_written_whole(tmp_path, monkeypatch):
    """``stats --json`` goes through write_json_atomic: a failing write leaves the previous file and is
    reported in one line."""
    import gradcurriculum.io as io

    df = pd.DataFrame([{"method": m, "seed": s, "metric": "plan_ade", "value": v + 0.01 * s}
                       for m, v in (("a", 1.0), ("b", 2.0)) for s in (1, 2, 3)])
    df.to_csv(tmp_path / "r.csv", index=False)
    out = tmp_path / "s.json"
    out.write_text('{"old": true}\n')
    real = io.write_bytes_atomic

    def full_disk(path, data):
        raise OSError("disk full")

    monkeypatch.setattr(io, "write_bytes_atomic", full_disk)
    r = runner.invoke(app, ["stats", str(tmp_path / "r.csv"), "--json", str(out)])
    assert r.exit_code == 2 and f"--json {out}: cannot write (disk full)" in r.output
    assert json.loads(out.read_text()) == {"old": True}
    monkeypatch.setattr(io, "write_bytes_atomic", real)
    r = runner.invoke(app, ["stats", str(tmp_path / "r.csv"), "--json", str(out)])
    assert r.exit_code == 0 and {s["method"] for s in json.loads(out.read_text())["summary"]} == {"a", "b"}
