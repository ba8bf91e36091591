"""The report of a grid: tables, figures, configuration, environment and run inventory.

    report/report.md      Markdown with every table and links to the figures
    report/report.html    one self-contained page (figures embedded as data URIs)
    report/tables/        <name>.md and <name>.tex (booktabs) per table
    report/figures/       <name>.png and <name>.pdf per figure

Everything is a function of the grid directory's files (results.parquet, curves.parquet,
scores/, grid.yaml, and baselines.parquet + baselines/metrics.json where the grid has them),
so a report regenerates in seconds without retraining. Baselines (reference planners) appear
as labelled reference rows and dashed lines, never as methods; older grids without them
report as before.

The report directory is a derived output: it is built whole in a temporary directory beside
the target and published in one rename (``io.temp_dir_beside`` + ``io.publish_dir``), so a
rerun replaces the previous report whole and an interrupted one leaves the old report intact.
An existing directory that is not a report (no report.md or report.html) is never replaced.
"""

from __future__ import annotations

import base64
import html
import importlib.metadata
import json
import os
import platform
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import OmegaConf

from gradcurriculum.experiments import figures
from gradcurriculum.experiments.grid import GridError, grid_status
from gradcurriculum.experiments.tables import (
    REFERENCE_SEPARATOR,
    Table,
    comparisons_table,
    correlation_table,
    metrics_table,
    per_seed_table,
)
from gradcurriculum.io import publish_dir, temp_dir_beside, write_text_atomic


@dataclass
class Report:
    out: Path
    tables: list[Table] = field(default_factory=list)
    figures: list[tuple[str, str, Path]] = field(default_factory=list)  # (name, caption, png path)
    warnings: list[str] = field(default_factory=list)


def environment() -> dict[str, str]:
    def version(pkg):
        try:
            return importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            return "-"

    import torch

    device = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "CPU only"
    return {
        "gradcurriculum": version("gradcurriculum"), "python": platform.python_version(),
        "torch": torch.__version__, "lightning": version("lightning"), "numpy": np.__version__,
        "pandas": pd.__version__, "scipy": version("scipy"), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "os": platform.platform(), "device": device,
    }


def _score_tables(grid_dir: Path):
    from gradcurriculum.valuation.scores import read_scores

    return {p.stem: read_scores(p) for p in sorted((grid_dir / "scores").glob("*.parquet"))}


def _baselines(grid_dir: Path) -> tuple[pd.DataFrame | None, dict]:
    """The grid's baselines table and their info (docs, skipped); (None, {}) for a grid without them."""
    path = grid_dir / "baselines.parquet"
    if not path.exists():
        return None, {}
    record = grid_dir / "baselines" / "metrics.json"
    info = json.loads(record.read_text()).get("info", {}) if record.exists() else {}
    return pd.read_parquet(path), info


def _missing_baselines(info: dict) -> str:
    return "".join(f" The {name} baseline is missing: {why}." for name, why in info.get("skipped", {}).items())


REPORT_FILES = ("report.md", "report.html")


def _check_report_target(out: Path, grid_dir: Path) -> None:
    """``out`` is replaced whole: refuse anything but an absent, empty or earlier report directory."""
    if out.exists() and not out.is_dir():
        raise GridError(f"report directory {out}: exists and is not a directory")
    if out.resolve() in (grid_dir.resolve(), *grid_dir.resolve().parents):
        raise GridError(f"report directory {out}: would replace the grid {grid_dir}; choose another --out")
    if out.is_dir() and any(out.iterdir()) and not any((out / f).is_file() for f in REPORT_FILES):
        raise GridError(f"report directory {out}: not empty and not a report (no report.md or report.html); "
                        "choose another --out")


def build_report(grid_dir: str | Path, out: str | Path) -> Report:
    """Write tables, figures, report.md and report.html for the grid at ``grid_dir`` into ``out``, whole."""
    grid_dir, out = Path(grid_dir), Path(out)
    results_path = grid_dir / "results.parquet"
    if not results_path.exists():
        raise GridError(f"{grid_dir}: no results.parquet (run `gradcurriculum experiment run` first)")
    _check_report_target(out, grid_dir)
    tmp = temp_dir_beside(out, overwrite=True)
    try:
        report = _write_report(grid_dir, tmp)
        publish_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    report.out = out
    report.figures = [(name, caption, out / path.relative_to(tmp)) for name, caption, path in report.figures]
    return report


def _write_report(grid_dir: Path, out: Path) -> Report:
    """The report's files under ``out`` (a fresh directory); figure paths point into it."""
    results_path = grid_dir / "results.parquet"
    results = pd.read_parquet(results_path)
    if results.empty:
        raise GridError(f"{results_path}: no finished runs to report")
    curves = pd.read_parquet(grid_dir / "curves.parquet")
    cfg = OmegaConf.load(grid_dir / "grid.yaml")
    report = Report(out)
    fig_dir, table_dir = out / "figures", out / "tables"

    # Tables.
    metrics = ["plan_ade", "plan_fde", "plan_ahe", "plan_fhe", "pred_ade", "pred_fde"]
    main = results[results["metric"].isin(metrics)]
    baselines, baseline_info = _baselines(grid_dir)
    docs = baseline_info.get("doc")
    table = metrics_table(main, baselines=baselines, baseline_docs=docs)
    table.caption += _missing_baselines(baseline_info) if table.reference_rows else ""
    report.tables += [table, per_seed_table(main, "plan_ade")]
    closed = [m for m in ("cls_nr", "cls_r", "collision_rate_nr", "collision_rate_r", "progress_nr", "progress_r")
              if m in set(results["metric"])]
    if closed:
        t = metrics_table(results[results["metric"].isin(closed)], closed, name="closed_loop", baselines=baselines,
                          baseline_docs=docs)
        t.caption = (f"Closed loop in the embedded simulator (NR: non-reactive agents, R: reactive; "
                     f"{cfg.get('closed_loop_limit', 0) or 'all'} validation scenarios, "
                     f"{cfg.get('closed_loop_horizon_s', 0)} s, nuPlan-style score 0-100 with a red-light "
                     f"multiplier). " + t.caption)
        report.tables.append(t)
    if main["method"].nunique() > 1 and main.groupby("method")["seed"].nunique().min() >= 2:
        vs = "uniform" if "uniform" in set(main["method"]) else None
        report.tables.append(comparisons_table(main, "plan_ade", vs=vs))
    scores = _score_tables(grid_dir)
    if len(scores) >= 2:
        from gradcurriculum.valuation.analysis import correlate
        from gradcurriculum.valuation.analysis import correlation_table as pairs_of

        report.tables.append(correlation_table(pairs_of(scores)))
        files = correlate(scores, fig_dir)["files"]
        for stem, caption in (("heatmap", "Spearman correlation between scores over all training scenarios."),
                              ("scatter_tracin_metadata", "TracIn vs metadata difficulty, coloured by difficulty tier "
                               "(20/50/80th percentiles).")):
            png = fig_dir / f"{stem}.png"
            if str(png) in files:
                report.figures.append((stem, caption, png))
    for t in report.tables:
        t.write(table_dir)

    # Figures.
    def add(name, caption, fig):
        png, _ = figures.save(fig, fig_dir / name)
        report.figures.append((name, caption, png))

    has_baselines = baselines is not None and not baselines.empty
    lines = " Dashed grey lines: the reference planners (baselines, not methods)." if has_baselines else ""
    add("plan_ade_bar", "Planning ADE per method: mean bar, ±1 sd (ddof = 0) whiskers, one dot per seed." + lines,
        figures.bar_with_seeds(main, baselines=baselines))
    add("metrics_dots", "All metrics, methods sorted by mean planning ADE; dots = means, ticks = seeds." + lines,
        figures.dot_whisker(main, baselines=baselines))
    if not curves.empty:
        add("val_curves", "Validation planning ADE per epoch, best seed of each method." + lines,
            figures.validation_curves(curves, main, baselines=baselines))
    if "tracin" in scores:
        from gradcurriculum.curriculum.schedule import Schedule

        add("schedule", f"Curriculum weights (e_warm = {cfg.e_warm}, e_ramp = {cfg.e_ramp}, w_max = {cfg.w_max}) "
            "for TracIn score percentiles, and the final weight histogram.",
            figures.schedule_figure(scores["tracin"].series("score_norm").to_numpy(),
                                    Schedule(cfg.e_warm, cfg.e_ramp, cfg.w_max), epochs=int(curves["epoch"].max())))
    if "tracin" in scores and "metadata" in scores:
        from gradcurriculum.scenario.store import ScenarioStore

        store = ScenarioStore(cfg.data)
        picks = figures.pick_quadrant_examples(scores["tracin"].series(), scores["metadata"].series())
        rows = store.row_of(list(picks.values()))
        types = store.manifest["scenario_type"].to_numpy()[rows]
        add("quadrant_examples", "Example scenarios from the four quadrants of the TracIn x metadata plane "
            "(ego past orange, future vermillion; agents past grey, future blue, dashed).",
            figures.quadrant_examples([store.sample(r) for r in rows],
                                      [f"{q}: {sid} ({t})" for (q, sid), t in zip(picks.items(), types, strict=True)]))

    if "cls_nr" in set(results["metric"]):
        report.figures += closed_loop_animations(results, cfg, grid_dir, fig_dir)

    status = grid_status(grid_dir)
    env = environment()
    config_yaml = (grid_dir / "grid.yaml").read_text()
    write_text_atomic(out / "report.md", _markdown(report, status, env, config_yaml, grid_dir))
    write_text_atomic(out / "report.html", _html(report, status, env, config_yaml, grid_dir))
    return report


def closed_loop_animations(results: pd.DataFrame, cfg, grid_dir: Path, fig_dir: Path) -> list[tuple[str, str, Path]]:
    """GIFs of the best and worst closed-loop scenario of the best and worst method (by mean CLS-NR).

    Each method's best seed is re-driven on the grid's closed-loop scenarios (non-reactive agents);
    the rollouts are deterministic, so these are the scenarios behind the table's numbers.
    """
    from gradcurriculum.closedloop import animate_rollout
    from gradcurriculum.closedloop.metrics import scenario_metrics
    from gradcurriculum.closedloop.planners import resolve_planner
    from gradcurriculum.closedloop.scenarios import scenarios_from_store
    from gradcurriculum.closedloop.simulation import run_closed_loop
    from gradcurriculum.experiments.grid import run_dir_of

    cls = results[results["metric"] == "cls_nr"]
    means = cls.groupby("method")["value"].mean().sort_values()
    scenarios = scenarios_from_store(cfg.data, "val", int(cfg.closed_loop_limit) or None)
    out = []
    picks = [(means.index[-1], "best method")] + ([(means.index[0], "worst method")] if len(means) > 1 else [])
    for method, label in picks:
        rows = cls[cls["method"] == method]
        seed = int(rows.loc[rows["value"].idxmax(), "seed"])
        planner = resolve_planner(run_dir_of(grid_dir, method, seed) / "best.ckpt")
        rollouts = run_closed_loop(scenarios, planner, "nonreactive", float(cfg.closed_loop_horizon_s),
                                   int(cfg.closed_loop_replan_every))
        scores = [scenario_metrics(r)["score"] for r in rollouts]
        for pick, which in ((int(np.argmax(scores)), "best"), (int(np.argmin(scores)), "worst")):
            name = f"closed_loop_{method}_{which}"
            gif = animate_rollout(rollouts[pick], fig_dir / f"{name}.gif")
            out.append((name, f"Closed loop, {label} {method} (seed {seed}): its {which} scenario "
                        f"{scenarios[pick].scenario_id} ({scenarios[pick].family}), score {100 * scores[pick]:.0f}. "
                        "Executed path orange, current plan red, expert log dashed; collisions in red.", gif))
    return out


def _inventory_lines(status: pd.DataFrame) -> str:
    counts = status["state"].value_counts().to_dict()
    return ", ".join(f"{n} {s}" for s, n in counts.items())


def _markdown(report: Report, status, env, config_yaml, grid_dir) -> str:
    parts = [f"# gradcurriculum report: {grid_dir}", "", f"Runs: {_inventory_lines(status)}.", ""]
    parts += ["## Results", ""]
    for t in report.tables:
        parts += [t.to_markdown(), ""]
    parts += ["## Figures", ""]
    for _name, caption, png in report.figures:
        parts += [f"![{caption}](figures/{png.name})", "", f"*{caption}*", ""]
    parts += ["## Run inventory", "", status.to_markdown(index=False), "", "## Configuration", "", "```yaml",
              config_yaml.rstrip(), "```", "", "## Environment", ""]
    parts += [f"- {k}: {v}" for k, v in env.items()]
    return "\n".join(parts) + "\n"


def _table_html(t: Table) -> str:
    cells = t.frame.copy()
    if t.bold is not None:
        for col in cells.columns:
            mark = t.bold[col].fillna(False).astype(bool)
            cells.loc[mark, col] = cells.loc[mark, col].map(lambda s: f"<b>{html.escape(s)}</b>")
            cells.loc[~mark, col] = cells.loc[~mark, col].map(html.escape)
    else:
        cells = cells.map(html.escape)
    cells.index = [html.escape(str(i)) for i in cells.index]
    body = cells.to_html(escape=False, border=0)
    if t.reference_rows:  # a labelled separator row above the reference planners
        first = html.escape(t.first_reference)
        gap = (f'<tr class="reference"><th colspan="{cells.shape[1] + 1}">{html.escape(REFERENCE_SEPARATOR)}'
               "</th></tr>\n    ")
        body = re.sub(rf"<tr>(\s*<th>{re.escape(first)}</th>)", lambda m: gap + m.group(0), body, count=1)
    return (f'<figure class="table" id="table-{t.name}"><figcaption>{html.escape(t.caption)}</figcaption>'
            + body + "</figure>")


_STYLE = """body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em}th,td{padding:.25em .6em;border-bottom:1px solid #ddd;
text-align:right}th{background:#f4f4f4}figure{margin:1.5em 0}figcaption{font-size:.9em;color:#444;margin:.3em 0}
img{max-width:100%}pre{background:#f6f6f6;padding:1em;overflow-x:auto}
tr.reference th{text-align:left;font-style:italic;font-weight:normal;background:#fff;border-top:2px solid #999}"""

# Marks the page with how many figures decoded, so a headless browser (and a reader's
# devtools) can tell a broken image from a slow one.
_SCRIPT = """window.addEventListener('load',()=>{const imgs=[...document.querySelectorAll('img.figure')];
document.body.dataset.figuresTotal=imgs.length;
document.body.dataset.figuresLoaded=imgs.filter(i=>i.complete&&i.naturalWidth>0).length;});"""


def _html(report: Report, status, env, config_yaml, grid_dir) -> str:
    body = [f"<h1>gradcurriculum report</h1><p>Grid <code>{html.escape(str(grid_dir))}</code>: "
            f"{html.escape(_inventory_lines(status))}.</p>", "<h2>Results</h2>"]
    body += [_table_html(t) for t in report.tables]
    body.append("<h2>Figures</h2>")
    for name, caption, png in report.figures:
        data = base64.b64encode(png.read_bytes()).decode()
        mime = "image/gif" if png.suffix == ".gif" else "image/png"
        body.append(f'<figure id="figure-{name}"><img class="figure" alt="{html.escape(caption)}" '
                    f'src="data:{mime};base64,{data}"><figcaption>{html.escape(caption)}</figcaption></figure>')
    body += ["<h2>Run inventory</h2>", status.to_html(index=False, border=0),
             "<h2>Configuration</h2>", f"<pre>{html.escape(config_yaml)}</pre>", "<h2>Environment</h2><ul>"]
    body += [f"<li>{html.escape(k)}: {html.escape(str(v))}</li>" for k, v in env.items()]
    body.append("</ul>")
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>gradcurriculum report</title>"
            f"<style>{_STYLE}</style><script>{_SCRIPT}</script></head><body>" + "\n".join(body) + "</body></html>\n")
