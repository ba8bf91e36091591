"""``run_grid``, top to bottom: the reference run, the scores, the baselines, every other run through the
launcher, the tidy tables and the report's artifacts; plus the checks that refuse a grid directory made
with another configuration and a known-answer grid on a store without the ``corrupted`` column."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
from omegaconf import OmegaConf

from gradcurriculum.experiments.grid.baselines import baselines_or_failure
from gradcurriculum.experiments.grid.config import KNOWN_ANSWER, GridConfig, GridError, GridRunError
from gradcurriculum.experiments.grid.launch import launch, parallelism
from gradcurriculum.experiments.grid.results import collect, write_table
from gradcurriculum.experiments.grid.runs import RunOutcome, _spec
from gradcurriculum.experiments.grid.scoring import (
    compute_scores,
    needed_scores,
    needs_reference_run,
    reference_checkpoint,
    scores_to_compute,
)
from gradcurriculum.experiments.methods import get_method
from gradcurriculum.io import write_text_atomic
from gradcurriculum.parallel import task_map


@dataclass
class GridResult:
    out: Path
    outcomes: list[RunOutcome]
    results: pd.DataFrame
    curves: pd.DataFrame
    wall_s: float
    baselines: pd.DataFrame = field(default_factory=pd.DataFrame)  # baseline, metric, value (not methods)
    baselines_error: str | None = None  # why the baselines could not be computed (baselines/FAILED)

    @property
    def failed(self) -> list[RunOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]


def _grid_identity(cfg: GridConfig) -> dict:
    """The fields that decide what the grid's runs compute (methods and seeds may grow)."""
    d = dataclasses.asdict(cfg)
    for k in ("methods", "seeds", "backend", "address", "max_parallel", "threads_per_run", "progress", "out",
              "score_shards",
              "closed_loop", "closed_loop_limit", "closed_loop_horizon_s", "closed_loop_replan_every",
              "report_metrics"):
        d.pop(k)
    d["train"] = _effective_overrides(d["train"])
    return d


def _effective_overrides(overrides: list[str]) -> dict[str, str]:
    """key=value overrides as {key: value}, the last of repeated keys winning (as in load_config)."""
    return dict(o.split("=", 1) for o in overrides)


def check_known_answer_store(cfg: GridConfig) -> None:
    """The oracle method and the known-answer preset need the store's bool ``corrupted`` column
    (``data corrupt``): refuse a store without it before anything is trained or written."""
    from gradcurriculum.experiments.methods import ORACLE_COLUMN, clean_ids
    from gradcurriculum.scenario.store import ScenarioStore

    oracles = [m for m in cfg.methods if get_method(m).kind == "oracle"]
    if not oracles and cfg.preset != KNOWN_ANSWER:
        return
    why = f"method {oracles[0]!r}" if oracles else f"preset {KNOWN_ANSWER!r}"
    store = ScenarioStore(cfg.data)
    try:
        clean = clean_ids(store.manifest, f"store {store.root}")
    except ValueError as e:
        raise GridError(f"{e} ({why})") from None
    train_ids = store.scenario_ids[store.rows("train")]
    if oracles and not pd.Index(train_ids).isin(clean).any():
        raise GridError(f"store {store.root}: every training scenario is marked {ORACLE_COLUMN!r}; "
                        f"{why} has nothing to train on")


def check_grid_dir(cfg: GridConfig) -> None:
    """Refuse a grid directory made with another configuration; record this one otherwise."""
    out = Path(cfg.out)
    path = out / "grid.yaml"
    mine = _grid_identity(cfg)
    if path.exists():
        theirs = {k: v for k, v in OmegaConf.to_container(OmegaConf.load(path)).items() if k in mine}
        theirs["train"] = _effective_overrides(theirs.get("train", []))
        theirs = {**mine, **theirs}
        diff = sorted(k for k in mine if theirs.get(k) != mine[k])
        if diff:
            details = "; ".join(f"{k}: {theirs.get(k)!r} there, {mine[k]!r} asked" for k in diff)
            raise GridError(f"{out} holds a grid with another configuration ({details}); use a new --out")
    write_text_atomic(path, OmegaConf.to_yaml(OmegaConf.structured(cfg)))



def run_grid(cfg: GridConfig) -> GridResult:
    """Run (or resume, or skip) every method x seed of the grid and write the tidy tables."""
    t0 = time.time()
    check_known_answer_store(cfg)
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    check_grid_dir(cfg)
    need = scores_to_compute(cfg.methods)

    # 1. The reference model and the reference planners (once per store), side by side where two cores are
    # free (each on threads_per_run of them); 2. the scores every curriculum reads. (Training the runs that read
    # no scores alongside the scores was tried: the scores then shared both cores and took 200 s, not 23.)
    if cfg.backend == "local" and parallelism(cfg) >= 2 and needs_reference_run(cfg, need):
        with task_map("local", 2, start="spawn", in_flight=1) as imap:
            reference, (baselines, baselines_error) = imap(_first_stage, [("reference", cfg, need),
                                                                          ("baselines", cfg, need)])
        if isinstance(reference, GridRunError):
            raise reference
        ckpt, outcomes = reference
    else:
        ckpt, outcomes = reference_checkpoint(cfg, need)
        baselines, baselines_error = baselines_or_failure(cfg)
    score_files = compute_scores(cfg, need, ckpt)

    # 3. Every other run, through the launcher; DONE runs return at once, others resume.
    done_already = {(o.method, o.seed) for o in outcomes}
    specs = [_spec(cfg, m, s, {k: v for k, v in score_files.items() if k in needed_scores([m])})
             for s in cfg.seeds for m in cfg.methods if (m, s) not in done_already]
    outcomes += launch(specs, cfg)

    # 4. The tidy tables.
    results, curves = collect(cfg.out, cfg.methods, cfg.seeds)
    write_table(results, Path(cfg.out) / "results.parquet")
    write_table(curves, Path(cfg.out) / "curves.parquet")

    # 5. What the report shows that needs the store or the planner, so that the report only renders.
    report_artifacts(cfg, results)
    return GridResult(Path(cfg.out), outcomes, results, curves, time.time() - t0, baselines, baselines_error)


def _first_stage(item: tuple[str, GridConfig, set[str]]):
    """The reference run or the baselines (one core: the other one trains), as a task of ``run_grid``'s map."""
    stage, cfg, need = item
    if stage == "baselines":
        return baselines_or_failure(cfg, workers=1)
    try:
        return reference_checkpoint(cfg, need)
    except GridRunError as e:  # raised again by run_grid, as a serial grid raises it
        return e


def report_artifacts(cfg: GridConfig, results: pd.DataFrame) -> dict:
    """``<out>/artifacts/``: the quadrant samples, the closed-loop GIFs and the known-answer detection table
    (``experiments.artifacts``), so a report needs neither the store nor the checkpoints. An artifact
    that cannot be made is recorded in ``artifacts/index.json`` and does not stop the grid."""
    from gradcurriculum.experiments.artifacts import write_artifacts

    return write_artifacts(cfg, results)
