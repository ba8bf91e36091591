"""The report only renders: the grid writes every artifact that needs the store or the planner
(``experiments.artifacts``), and ``build_report`` reads the grid directory alone."""

from __future__ import annotations

import itertools
import json
import shutil

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf
from scipy import stats
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.experiments.grid import GridConfig, load_grid_config, report_artifacts, run_grid
from gradcurriculum.experiments.report import build_report


@pytest.fixture(scope="module")
def grid(tmp_path_factory, sumo_store):
    """The session's SUMO store and a one-seed grid with TracIn + metadata scores (hybrid) and the closed loop."""
    root = tmp_path_factory.mktemp("artifacts")
    data = shutil.copytree(sumo_store, root / "sumo")  # a copy: a test below moves the store away for a while
    cfg = load_grid_config("tiny", [f"data={data}", f"out={root / 'g'}", "methods=[uniform,hybrid]", "seeds=[1]",
                                    "max_parallel=1", "closed_loop=true", "closed_loop_limit=2",
                                    "closed_loop_horizon_s=2.0", "train.epochs=1", "progress=false"])
    result = run_grid(cfg)
    assert not result.failed, [o.error for o in result.failed]
    return cfg, result


def _index(out):
    return json.loads((out / "artifacts" / "index.json").read_text())


def test_the_grid_writes_the_quadrant_samples_and_the_gifs(grid):
    from gradcurriculum.experiments.figures import pick_quadrant_examples
    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.valuation.scores import read_scores

    cfg, result = grid
    index = _index(result.out)
    assert index["quadrant_examples"]["status"] == "written"
    picks = pick_quadrant_examples(read_scores(result.out / "scores" / "tracin.parquet").series(),
                                   read_scores(result.out / "scores" / "metadata.parquet").series())
    store = ScenarioStore(cfg.data)
    with np.load(result.out / "artifacts" / "quadrant_examples.npz", allow_pickle=False) as z:
        assert list(z["scenario_id"]) == list(picks.values()) and list(z["quadrant"]) == list(picks)
        for i, row in enumerate(store.row_of(picks.values())):
            for name, value in store.sample(row).items():
                np.testing.assert_array_equal(z[name][i], value, err_msg=name)
    gifs = index["closed_loop"]["gifs"]
    expected = {(m, w) for m in ("uniform", "hybrid") for w in ("best", "worst")}
    assert {(g["method"], g["which"]) for g in gifs} == expected
    for g in gifs:
        assert (result.out / "artifacts" / "closed_loop" / g["file"]).read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    assert index["known_answer"]["status"] == "skipped" and "'corrupted' column" in index["known_answer"]["why"]


def test_report_needs_neither_the_store_nor_the_checkpoints(grid, tmp_path, monkeypatch):
    """A copy of the grid without checkpoints, its store moved away, and every path to the store, a
    checkpoint or the simulator raising: the same tables and figures, the grid's GIFs byte for byte."""
    import torch

    import gradcurriculum.closedloop.planners as planners
    import gradcurriculum.closedloop.simulation as simulation
    from gradcurriculum.scenario import store as store_module

    cfg, result = grid
    before = build_report(result.out, tmp_path / "before")
    copy = tmp_path / "elsewhere"
    shutil.copytree(result.out, copy, ignore=shutil.ignore_patterns("*.ckpt"))
    assert not list(copy.rglob("*.ckpt"))

    def forbidden(*args, **kwargs):
        raise AssertionError("the report opened the store, a checkpoint or the simulator")

    monkeypatch.setattr(store_module.ScenarioStore, "__init__", forbidden)
    monkeypatch.setattr(torch, "load", forbidden)
    monkeypatch.setattr(planners, "resolve_planner", forbidden)
    monkeypatch.setattr(simulation, "run_closed_loop", forbidden)
    moved = tmp_path / "moved_store"
    shutil.move(cfg.data, moved)
    try:
        after = build_report(copy, tmp_path / "after")
    finally:
        shutil.move(moved, cfg.data)
    names = [name for name, _, _ in before.figures]
    assert [name for name, _, _ in after.figures] == names
    assert {"quadrant_examples", "closed_loop_uniform_best", "closed_loop_hybrid_worst"} <= set(names)
    assert [t.name for t in after.tables] == [t.name for t in before.tables] and after.warnings == before.warnings
    for name, _, path in after.figures:
        if path.suffix == ".gif":
            assert path.read_bytes() == (result.out / "artifacts" / "closed_loop" / path.name).read_bytes(), name


def test_an_old_grid_without_artifacts_says_what_is_missing(grid, tmp_path):
    _, result = grid
    old = tmp_path / "old"
    shutil.copytree(result.out, old, ignore=shutil.ignore_patterns("artifacts"))
    r = CliRunner().invoke(app, ["report", str(old), "--out", str(tmp_path / "report")])
    assert r.exit_code == 0, r.output
    md = (tmp_path / "report" / "report.md").read_text()
    section = md[md.index("## Missing figures and tables"):md.index("## Run inventory")]
    assert "figure quadrant_examples: this grid has no artifacts/" in section
    assert "closed-loop animations: this grid has no artifacts/" in section
    assert "rerun `gradcurriculum experiment run`" in section
    assert "warning: missing: figure quadrant_examples" in r.output
    assert not list((tmp_path / "report" / "figures").glob("*.gif"))
    assert (tmp_path / "report" / "figures" / "plan_ade_bar.png").exists(), "the rest of the report is there"


def test_a_failed_or_unreadable_artifact_is_reported_not_raised(grid, tmp_path):
    _, result = grid
    copy = tmp_path / "g"
    shutil.copytree(result.out, copy, ignore=shutil.ignore_patterns("*.ckpt"))
    index = _index(copy)
    index["closed_loop"] = {"status": "failed", "why": "RuntimeError: the simulator broke"}
    (copy / "artifacts" / "index.json").write_text(json.dumps(index))
    (copy / "artifacts" / "quadrant_examples.npz").write_bytes(b"not an npz")
    rep = build_report(copy, tmp_path / "report")
    assert "closed-loop animations: failed: RuntimeError: the simulator broke" in rep.warnings
    assert any(w.startswith("figure quadrant_examples: ") for w in rep.warnings)
    assert not {"quadrant_examples", "closed_loop_uniform_best"} & {name for name, _, _ in rep.figures}
    assert "the simulator broke" in (tmp_path / "report" / "report.html").read_text()


def test_a_rerun_reuses_the_gifs_unless_their_picks_change(grid, tmp_path, monkeypatch):
    import dataclasses

    import gradcurriculum.closedloop.simulation as simulation

    cfg, result = grid
    shutil.copytree(result.out, tmp_path / "g")  # the grid may move: picks name checkpoints relative to it
    cfg = dataclasses.replace(cfg, out=str(tmp_path / "g"))
    gifs = sorted((tmp_path / "g" / "artifacts" / "closed_loop").glob("*.gif"))
    stamps = [p.stat().st_mtime_ns for p in gifs]

    def forbidden(*args, **kwargs):
        raise AssertionError("re-driven")

    monkeypatch.setattr(simulation, "run_closed_loop", forbidden)
    index = report_artifacts(cfg, result.results)
    assert index["closed_loop"]["status"] == "written" and [p.stat().st_mtime_ns for p in gifs] == stamps
    worse = result.results.copy()
    worse.loc[(worse["method"] == "uniform") & (worse["metric"] == "cls_nr"), "value"] = -1.0  # now the worst
    index = report_artifacts(cfg, worse)
    assert index["closed_loop"]["status"] == "failed" and "re-driven" in index["closed_loop"]["why"]
    assert index["quadrant_examples"]["status"] == "written", "one failed artifact does not stop the others"


# --- known answer ------------------------------------------------------------------------------

SEEDS = [1, 2, 3, 4, 5, 6]
MEANS = {"uniform": 3.0, "oracle": 2.0, "tracin_opponents": 2.6, "metadata": 3.1}


def _hand_auc(scores, labels) -> float:
    """P(score of a corrupted > score of a clean), ties one half, by counting every pair."""
    pos, neg = scores[labels], scores[~labels]
    return float(np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg]))


def _sign_flip_p(diff) -> float:
    """Exact two-sided sign-flip p by enumerating all 2^n sign patterns."""
    observed = abs(np.mean(diff))
    flips = [abs(np.mean(np.array(signs) * diff)) for signs in itertools.product((1, -1), repeat=len(diff))]
    return float(np.mean([f >= observed - 1e-12 for f in flips]))


@pytest.fixture
def known_answer_grid(tmp_path):
    """A corrupted store, hand-made score files and results, and the grid's artifacts step."""
    from gradcurriculum.scenario.corrupt import corrupt_store
    from gradcurriculum.scenario.store import ScenarioStore, write_store
    from gradcurriculum.valuation.scores import make_table, write_scores
    from scenes import make_items

    src = write_store(tmp_path / "src", make_items(20, seed=1) + make_items(6, seed=2, split="val"))
    data, _ = corrupt_store(src, tmp_path / "corrupted", "noisy-future", 0.2, seed=0)
    store = ScenarioStore(data)
    rows = store.rows("train")
    ids, labels = store.scenario_ids[rows], store.manifest["corrupted"].to_numpy()[rows]
    rng = np.random.default_rng(0)
    grid = tmp_path / "g"
    raw = {"tracin": -labels.astype(float) + rng.normal(0, 0.6, len(ids)), "metadata": rng.random(len(ids))}
    for name, score in raw.items():
        write_scores(make_table(ids, score, {"method": name}), grid / "scores" / f"{name}.parquet")
    results = pd.DataFrame([{"method": m, "seed": s, "metric": "plan_ade", "value": v + rng.normal(0, 0.1),
                             "best_epoch": 1, "wall_time_s": 1.0} for m, v in MEANS.items() for s in SEEDS])
    results.to_parquet(grid / "results.parquet")
    results.assign(epoch=1)[["method", "seed", "epoch", "metric", "value"]].to_parquet(grid / "curves.parquet")
    cfg = GridConfig(data=str(data), out=str(grid), methods=list(MEANS), seeds=SEEDS)
    (grid / "grid.yaml").write_text(OmegaConf.to_yaml(OmegaConf.structured(cfg)))
    index = report_artifacts(cfg, results)
    return grid, index, raw, labels, results


def test_known_answer_artifact_and_report_section(known_answer_grid, tmp_path):
    grid, index, raw, labels, results = known_answer_grid
    entry = index["known_answer"]
    assert entry["status"] == "written" and entry["num_corrupted"] == int(labels.sum()) == 4
    assert entry["corruption"]["kind"] == "noisy-future" and entry["corruption"]["fraction"] == 0.2
    rep = build_report(grid, tmp_path / "report")
    tables = {t.name: t for t in rep.tables}
    detection = tables["known_answer_detection"].frame
    for name, score in raw.items():
        assert detection.loc[name, "AUC high"] == f"{_hand_auc(score, labels):.3f}"
        assert detection.loc[name, "AUC low"] == f"{_hand_auc(-score, labels):.3f}"
    assert detection.loc["tracin", "expected"] == "low" and "random" in detection.index
    assert "4 of 20 training scenarios corrupted" in tables["known_answer_detection"].caption
    assert "known_answer_roc" in {name for name, _, _ in rep.figures}
    md = (tmp_path / "report" / "report.md").read_text()
    assert md.index("## Known answer") < md.index("**Known answer: how well") < md.index("## Figures")

    by = {m: g.sort_values("seed")["value"].to_numpy() for m, g in results.groupby("method")}
    position = tables["known_answer_position_plan_ade"].frame
    assert set(position.index) == {"tracin_opponents", "metadata"}
    ref = stats.ttest_rel(by["tracin_opponents"], by["uniform"]).confidence_interval(0.95)
    diff = (by["tracin_opponents"] - by["uniform"]).mean()
    assert position.loc["tracin_opponents", "- uniform [95% CI]"] == f"{diff:+.3f} [{ref.low:+.3f}, {ref.high:+.3f}]"
    share = (by["uniform"].mean() - by["tracin_opponents"].mean()) / (by["uniform"].mean() - by["oracle"].mean())
    assert position.loc["tracin_opponents", "share of oracle gain"] == f"{share:+.2f}"
    oracle = tables["known_answer_oracle_plan_ade"].frame.loc["oracle - uniform"]
    assert oracle["p (exact perm.)"] == f"{_sign_flip_p(by['oracle'] - by['uniform']):.3g}"
    assert oracle["floor"] == f"{2 / 2 ** 6:.3g}" and "not corrected" in tables["known_answer_oracle_plan_ade"].caption


def test_known_answer_without_the_detect_module_says_so(known_answer_grid, tmp_path, monkeypatch):
    import sys

    grid, _, _, _, results = known_answer_grid
    monkeypatch.setitem(sys.modules, "gradcurriculum.valuation.detect", None)  # import raises ImportError
    cfg = GridConfig(**{k: v for k, v in OmegaConf.to_container(OmegaConf.load(grid / "grid.yaml")).items()})
    entry = report_artifacts(cfg, results)["known_answer"]
    assert entry["status"] == "written" and entry["detection"] is None and "not available" in entry["why"]
    rep = build_report(grid, tmp_path / "report")
    assert "known_answer_detection" not in {t.name for t in rep.tables}
    assert any("known_answer_detection: gradcurriculum.valuation.detect is not available" in w for w in rep.warnings)
    assert "known_answer_oracle_plan_ade" in {t.name for t in rep.tables}, "the results part needs no artifact"


# --- which comparisons ---------------------------------------------------------------------------


def test_one_all_pairs_table_per_selected_metric(tmp_path):
    from gradcurriculum.experiments.grid import GridError
    from gradcurriculum.experiments.report import comparison_metrics

    methods = ["metadata", "tracin_proponents", "uniform"]
    rng = np.random.default_rng(3)
    grid = tmp_path / "g"
    grid.mkdir()
    results = pd.DataFrame([{"method": m, "seed": s, "metric": k, "value": 1 + i + rng.normal(0, 0.1),
                             "best_epoch": 1, "wall_time_s": 1.0}
                            for i, m in enumerate(methods) for s in (1, 2, 3) for k in ("plan_ade", "pred_ade")])
    results.to_parquet(grid / "results.parquet")
    results.assign(epoch=1)[["method", "seed", "epoch", "metric", "value"]].to_parquet(grid / "curves.parquet")
    cfg = OmegaConf.structured(GridConfig(data="/not/here", out=str(grid), methods=methods, seeds=[1, 2, 3],
                                          report_metrics=["pred_ade"]))
    (grid / "grid.yaml").write_text(OmegaConf.to_yaml(cfg))
    assert comparison_metrics(cfg, results, None, grid) == ["pred_ade"], "the grid's key"
    older = OmegaConf.create({k: v for k, v in OmegaConf.to_container(cfg).items() if k != "report_metrics"})
    assert comparison_metrics(older, results, None, grid) == ["plan_ade"], "an older grid.yaml: the default"
    with pytest.raises(GridError, match=r"--metrics: \['plan_fde'\] are not metrics of"):
        comparison_metrics(cfg, results, ["plan_ade", "plan_fde"], grid)

    r = CliRunner().invoke(app, ["report", str(grid), "--out", str(tmp_path / "r"), "--metrics", "plan_ade,pred_ade"])
    assert r.exit_code == 0, r.output
    for metric in ("plan_ade", "pred_ade"):
        md = (tmp_path / "r" / "tables" / f"comparisons_{metric}.md").read_text()
        rows = [ln.split("|")[1].strip() for ln in md.splitlines() if ln.startswith("| ") and " - " in ln]
        assert rows == ["a - b", "metadata - tracin_proponents", "metadata - uniform", "tracin_proponents - uniform"]
    bad = CliRunner().invoke(app, ["report", str(grid), "--out", str(tmp_path / "r2"), "--metrics", "nope"])
    assert bad.exit_code == 2 and "--metrics: ['nope'] are not metrics" in bad.output
