"""The report of a grid: tables, figures, configuration, environment and run inventory.

    report/report.md      Markdown with every table and links to the figures
    report/report.html    one self-contained page (figures embedded as data URIs)
    report/tables/        <name>.md and <name>.tex (booktabs) per table
    report/figures/       <name>.png and <name>.pdf per figure

The report only renders. Everything is a function of the grid directory's files
(results.parquet, curves.parquet, scores/, grid.yaml, baselines.parquet + baselines/metrics.json
and artifacts/ where the grid has them), so a report regenerates in seconds without retraining,
and a grid copied to another machine is reported without its store, its checkpoints or the
simulator: what needs them (the quadrant samples, the closed-loop GIFs, the known-answer detection
table) was written by the grid (``experiments.artifacts``). A figure or table whose artifact is
missing (an older grid, a failed step) is listed under "Missing figures and tables" with the
reason. Baselines (reference planners) appear as labelled reference rows and dashed lines, never
as methods; older grids without them report as before.

Comparisons: one table per selected metric (``--metrics``, else the grid's ``report_metrics``,
else planADE) of every pair of methods, uniform listed last so its rows read "method - uniform",
Holm-corrected across the table. Known-answer grids (a store with a ``corrupted`` column, an
``oracle`` method) add the detection table, where each curriculum falls between uniform and the
oracle, and the pre-stated oracle vs uniform test (exact permutation p, uncorrected).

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

from gradcurriculum.experiments import artifacts, figures
from gradcurriculum.experiments.grid import GridError, grid_status
from gradcurriculum.experiments.tables import (
    REFERENCE_SEPARATOR,
    Table,
    comparisons_table,
    correlation_table,
    detection_table,
    metrics_table,
    oracle_test_table,
    per_seed_table,
    position_table,
)
from gradcurriculum.io import publish_dir, temp_dir_beside, write_bytes_atomic, write_text_atomic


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


def build_report(grid_dir: str | Path, out: str | Path, metrics: list[str] | None = None) -> Report:
    """Write tables, figures, report.md and report.html for the grid at ``grid_dir`` into ``out``, whole.

    ``metrics``: one all-pairs comparison table per metric (default: the grid's ``report_metrics``
    key, else planADE).
    """
    grid_dir, out = Path(grid_dir), Path(out)
    results_path = grid_dir / "results.parquet"
    if not results_path.exists():
        raise GridError(f"{grid_dir}: no results.parquet (run `gradcurriculum experiment run` first)")
    _check_report_target(out, grid_dir)
    tmp = temp_dir_beside(out, overwrite=True)
    try:
        report = _write_report(grid_dir, tmp, metrics)
        publish_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    report.out = out
    report.figures = [(name, caption, out / path.relative_to(tmp)) for name, caption, path in report.figures]
    return report


def comparison_metrics(cfg, results: pd.DataFrame, metrics: list[str] | None, grid_dir: Path) -> list[str]:
    """The metrics with an all-pairs table: ``metrics`` (--metrics), else the grid's report_metrics, else planADE."""
    where = "--metrics" if metrics else f"{grid_dir / 'grid.yaml'}: key 'report_metrics'"
    chosen = list(metrics or cfg.get("report_metrics", None) or ["plan_ade"])
    present = set(results["metric"])
    unknown = [m for m in chosen if m not in present]
    if unknown:
        raise GridError(f"{where}: {unknown} are not metrics of {grid_dir / 'results.parquet'}; "
                        f"expected some of {sorted(present)}")
    return list(dict.fromkeys(chosen))


def _uniform_last(results: pd.DataFrame) -> pd.DataFrame:
    """The grid's order with uniform's rows last: the all-pairs rows against it then read 'method - uniform'."""
    last = results["method"] == "uniform"
    return pd.concat([results[~last], results[last]])


def _paired_enough(rows: pd.DataFrame) -> bool:
    return rows["method"].nunique() > 1 and rows.groupby("method")["seed"].nunique().min() >= 2


def _write_report(grid_dir: Path, out: Path, metrics: list[str] | None = None) -> Report:
    """The report's files under ``out`` (a fresh directory); figure paths point into it.

    Reads the grid directory only (tables, scores, grid.yaml, artifacts/): never the store, a
    checkpoint or the simulator. A figure whose artifact is missing is listed with the reason.
    """
    results_path = grid_dir / "results.parquet"
    results = pd.read_parquet(results_path)
    if results.empty:
        raise GridError(f"{results_path}: no finished runs to report")
    curves = pd.read_parquet(grid_dir / "curves.parquet")
    cfg = OmegaConf.load(grid_dir / "grid.yaml")
    chosen = comparison_metrics(cfg, results, metrics, grid_dir)
    report = Report(out)
    fig_dir, table_dir = out / "figures", out / "tables"
    try:
        index = artifacts.read_index(grid_dir)
    except ValueError as e:
        index = {}
        report.warnings.append(f"artifacts: {e}")

    # Tables.
    metric_names = ["plan_ade", "plan_fde", "plan_ahe", "plan_fhe", "pred_ade", "pred_fde"]
    main = results[results["metric"].isin(metric_names)]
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
        t.caption = (f"Closed loop in SUMO (NR: non-reactive agents, R: reactive; "
                     f"{cfg.get('closed_loop_limit', 0) or 'all'} validation scenarios, "
                     f"{cfg.get('closed_loop_horizon_s', 0)} s, nuPlan-style score 0-100 with a red-light "
                     f"multiplier). " + t.caption)
        report.tables.append(t)
    ordered = _uniform_last(results)
    for metric in chosen:  # all pairs, one table per metric (the paper's Table V among them)
        rows = ordered[ordered["metric"] == metric]
        if not _paired_enough(rows):
            report.warnings.append(f"table comparisons_{metric}: needs two methods with at least two seeds each")
            continue
        try:
            report.tables.append(comparisons_table(rows, metric))
        except ValueError as e:  # e.g. a pair of methods sharing fewer than two seeds
            report.warnings.append(f"table comparisons_{metric}: {e}")
    report.tables += _known_answer_tables(results, index, grid_dir, report.warnings)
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
        why = artifacts.missing_reason(index, "quadrant_examples", grid_dir)
        if why is None:
            try:
                samples, titles = artifacts.read_quadrant_examples(grid_dir)
            except (OSError, ValueError, KeyError) as e:  # an unreadable artifact: said, not a crash
                why = f"{type(e).__name__}: {e}"
        if why is None:
            add("quadrant_examples", "Example scenarios from the four quadrants of the TracIn x metadata plane "
                "(ego past orange, future vermillion; agents past grey, future blue, dashed).",
                figures.quadrant_examples(samples, titles))
        else:
            report.warnings.append(f"figure quadrant_examples: {why}")
    known = (index or {}).get("known_answer") or {}
    if known.get("status") == "written" and known.get("detection"):
        roc = artifacts.artifacts_dir(grid_dir) / (known.get("roc") or "detection/roc.png")
        if roc.is_file():
            report.figures.append(("known_answer_roc", "Known answer: ROC curve of each score file for finding the "
                                   "corrupted training scenarios, in its expected direction (else the better one); "
                                   "dashed diagonal: chance.", _copy_in(roc, fig_dir, "known_answer_roc")))
        else:
            report.warnings.append(f"figure known_answer_roc: {roc} is missing; rerun `gradcurriculum experiment run`")
    if "cls_nr" in set(results["metric"]):
        report.figures += closed_loop_figures(index, grid_dir, fig_dir, report.warnings)

    status = grid_status(grid_dir)
    env = environment()
    config_yaml = (grid_dir / "grid.yaml").read_text()
    write_text_atomic(out / "report.md", _markdown(report, status, env, config_yaml, grid_dir))
    write_text_atomic(out / "report.html", _html(report, status, env, config_yaml, grid_dir))
    return report


def _known_answer_tables(results: pd.DataFrame, index: dict | None, grid_dir: Path, warns: list[str]) -> list[Table]:
    """Known-answer grids: the detection table (from the grid's artifact) and where each curriculum falls
    between uniform and the oracle, with the pre-stated oracle vs uniform test."""
    tables = []
    entry = (index or {}).get("known_answer") or {}
    if entry.get("status") == "written":
        if entry.get("detection"):
            detection = pd.read_parquet(artifacts.artifacts_dir(grid_dir) / entry["detection"])
            tables.append(detection_table(detection, entry.get("corruption"), entry.get("num_corrupted"),
                                          entry.get("num_train")))
        else:
            warns.append(f"table known_answer_detection: {entry.get('why', 'not written')}")
    elif entry.get("status") == "failed":
        warns.append(f"table known_answer_detection: failed: {entry.get('why', '')}")
    rows = results[results["metric"] == "plan_ade"]
    if {"uniform", "oracle"} <= set(rows["method"]):
        if rows[rows["method"].isin(["uniform", "oracle"])].groupby("method")["seed"].nunique().min() < 2:
            warns.append("tables known_answer_*: uniform and oracle need at least two seeds each")
        else:
            try:
                if rows["method"].nunique() > 2:
                    tables.append(position_table(rows))
                tables.append(oracle_test_table(rows))
            except ValueError as e:
                warns.append(f"tables known_answer_*: {e}")
    return tables


def _copy_in(src: Path, fig_dir: Path, name: str) -> Path:
    """A figure the grid drew (artifacts/), copied into the report as ``<name><suffix>`` (atomically), with
    its PDF beside it where the grid wrote one."""
    pdf = src.with_suffix(".pdf")
    if src.suffix == ".png" and pdf.is_file():
        write_bytes_atomic(fig_dir / f"{name}.pdf", pdf.read_bytes())
    return write_bytes_atomic(fig_dir / f"{name}{src.suffix}", src.read_bytes())


def closed_loop_figures(index: dict | None, grid_dir: Path, fig_dir: Path,
                        warns: list[str]) -> list[tuple[str, str, Path]]:
    """The grid's closed-loop GIFs (``artifacts/closed_loop/``), copied into the report with their captions."""
    why = artifacts.missing_reason(index, "closed_loop", grid_dir)
    if why is not None:
        warns.append(f"closed-loop animations: {why}")
        return []
    out = []
    folder = artifacts.artifacts_dir(grid_dir) / artifacts.CLOSED_LOOP_DIR
    for g in index["closed_loop"]["gifs"]:
        src = folder / g["file"]
        if not src.is_file():
            warns.append(f"figure {g['name']}: {src} is missing; rerun `gradcurriculum experiment run`")
            continue
        gif = _copy_in(src, fig_dir, src.stem)
        out.append((g["name"], f"Closed loop, {g['label']} {g['method']} (seed {g['seed']}): its {g['which']} "
                    f"scenario {g['scenario_id']} ({g['family']}), score {100 * g['score']:.0f}. Executed path "
                    "orange, current plan red, expert log dashed; collisions in red.", gif))
    return out


def _inventory_lines(status: pd.DataFrame) -> str:
    counts = status["state"].value_counts().to_dict()
    return ", ".join(f"{n} {s}" for s, n in counts.items())


KNOWN_ANSWER_NOTE = ("The store has planted corruptions (a `corrupted` column, `gradcurriculum data corrupt`); the "
                     "oracle trains without them. Do the scores find them, and where do the curricula fall between "
                     "uniform and the oracle?")


def _sections(tables: list[Table]) -> tuple[list[Table], list[Table]]:
    """(the results tables, the known-answer tables), each in report order."""
    return ([t for t in tables if not t.name.startswith("known_answer")],
            [t for t in tables if t.name.startswith("known_answer")])


def _markdown(report: Report, status, env, config_yaml, grid_dir) -> str:
    parts = [f"# gradcurriculum report: {grid_dir}", "", f"Runs: {_inventory_lines(status)}.", ""]
    results, known = _sections(report.tables)
    parts += ["## Results", ""]
    for t in results:
        parts += [t.to_markdown(), ""]
    if known:
        parts += ["## Known answer", "", KNOWN_ANSWER_NOTE, ""]
        for t in known:
            parts += [t.to_markdown(), ""]
    parts += ["## Figures", ""]
    for _name, caption, png in report.figures:
        parts += [f"![{caption}](figures/{png.name})", "", f"*{caption}*", ""]
    if report.warnings:
        parts += ["## Missing figures and tables", ""] + [f"- {w}" for w in report.warnings] + [""]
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
    results, known = _sections(report.tables)
    body += [_table_html(t) for t in results]
    if known:
        body += ["<h2>Known answer</h2>", f"<p>{html.escape(KNOWN_ANSWER_NOTE)}</p>"]
        body += [_table_html(t) for t in known]
    body.append("<h2>Figures</h2>")
    for name, caption, png in report.figures:
        data = base64.b64encode(png.read_bytes()).decode()
        mime = "image/gif" if png.suffix == ".gif" else "image/png"
        body.append(f'<figure id="figure-{name}"><img class="figure" alt="{html.escape(caption)}" '
                    f'src="data:{mime};base64,{data}"><figcaption>{html.escape(caption)}</figcaption></figure>')
    if report.warnings:
        body += ["<h2>Missing figures and tables</h2><ul>"] + [f"<li>{html.escape(w)}</li>" for w in report.warnings]
        body.append("</ul>")
    body += ["<h2>Run inventory</h2>", status.to_html(index=False, border=0),
             "<h2>Configuration</h2>", f"<pre>{html.escape(config_yaml)}</pre>", "<h2>Environment</h2><ul>"]
    body += [f"<li>{html.escape(k)}: {html.escape(str(v))}</li>" for k, v in env.items()]
    body.append("</ul>")
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>gradcurriculum report</title>"
            f"<style>{_STYLE}</style><script>{_SCRIPT}</script></head><body>" + "\n".join(body) + "</body></html>\n")
