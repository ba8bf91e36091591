"""The grid's configuration: ``GridConfig``, its presets (``GRID_PRESETS``) and ``load_grid_config``.

A preset sets training overrides and curriculum/grid fields; ``key=value`` overrides go on top, type-checked
by OmegaConf, and every value is checked here, before anything is trained or written.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from gradcurriculum.config import MECHANISMS, ConfigError, parse_overrides
from gradcurriculum.experiments.methods import DEFAULT_METHODS, get_method

DEFAULT_SEEDS = (3407, 42, 2024)
# Results metric -> metrics.jsonl key. pred_ade / pred_fde are computed as the release reports them
# (oracle best mode, absent steps counted as zero error) so they compare with the paper; the
# top-scored mode with proper masking is kept beside them.
METRICS = {
    "plan_ade": "val_plan_ade", "plan_fde": "val_plan_fde", "plan_ahe": "val_plan_ahe", "plan_fhe": "val_plan_fhe",
    "pred_ade": "val_pred_ade_release", "pred_fde": "val_pred_fde_release",
    "pred_ade_top": "val_pred_ade_top", "pred_fde_top": "val_pred_fde_top", "val_loss": "val_loss",
}
BACKENDS = ("local", "ray")
TRACIN_CHECKPOINTS = ("final", "best", "all", "first")


@dataclass
class GridConfig:
    data: str = "???"  # scenario store (train + val)
    out: str = "???"  # grid directory
    preset: str = "tiny"  # grid preset (GRID_PRESETS): planner size, epochs, schedule, data size
    methods: list[str] = field(default_factory=lambda: list(DEFAULT_METHODS))
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    backend: str = "local"  # local | ray
    address: str | None = None  # Ray cluster address (None: start a local Ray instance)
    max_parallel: int = 0  # concurrent runs (0: cores // threads_per_run, at least 1)
    threads_per_run: int = 1  # torch threads of each run
    reference_ckpt: str | None = None  # score from this checkpoint instead of the uniform first-seed run
    # Curriculum (method.md section 3)
    e_warm: int = 3
    e_ramp: int = 8
    w_max: float = 3.0
    mechanism: str = "loss"  # loss | sampling
    spl_start_fraction: float = 0.5
    # Valuation
    tracin_engine: str = "jvp"
    tracin_params: str = "all"
    # Which checkpoints of the reference run TracIn reads (recorded as "tracin_checkpoints" in the score
    # files): final = its last epoch checkpoint with eta = 1 (the paper's setting, the default of every
    # preset) | best = its best-validation checkpoint (best.ckpt, or reference_ckpt as given) |
    # all = TracInCP over every epoch checkpoint, each weighted by its learning rate. The loss score
    # reads the same single checkpoint (best.ckpt under all), so the two describe one model.
    tracin_checkpoints: str = "final"
    # (first = the first epoch's checkpoint, eta = 1: not the paper's, but where the known-answer
    # benchmark finds swapped futures best; see README "Known-answer validation".)
    # The TracIn score the curricula read (valuation/tracin.py): the paper's dot product of the total
    # loss by default; cosine / self need tracin_engine=vmap or loop (per-scenario gradient norms).
    tracin_variant: str = "dot"  # dot | cosine | self
    tracin_loss: str = "total"  # total | planning | prediction | planning-l2 | ego-prediction
    # TracIn and loss scores in this many shards on the grid's backend (a GPU each on a Ray cluster with
    # GPUs; valuation/sharded.py); 0: one pass in this process. The scores do not depend on it.
    score_shards: int = 0
    # Closed loop (SUMO stores, which it can re-simulate): each finished run is also driven in SUMO
    closed_loop: bool = False
    closed_loop_limit: int = 16  # validation scenarios (0 = all)
    closed_loop_horizon_s: float = 8.0
    closed_loop_replan_every: int = 2  # planner calls every N steps of 0.1 s
    # Agent modes driven (CLS-NR, CLS-R). A reactive window re-runs its SUMO simulation and costs about 3x a
    # non-reactive one (16 windows: 43 s against 14.5 s per run), so the demo drives the non-reactive mode only.
    closed_loop_agents: list[str] = field(default_factory=lambda: ["nonreactive", "reactive"])
    # Training: overrides applied on top of the preset's (key=value, as for `gradcurriculum train`)
    train: list[str] = field(default_factory=list)
    progress: bool = True
    # Report: one all-pairs comparison table per metric (results metrics; `report --metrics` overrides)
    report_metrics: list[str] = field(default_factory=lambda: ["plan_ade"])


# The recipe that makes the small planners learn within CPU budgets (measured in the closing notes of
# the planner-learning issue; each is a documented config field, and `paper` sets none of them):
# inputs in O(1) units; the plan's accelerations as residuals over 0.75 x the ego's present one, its
# curvatures as residuals over steering onto the route (plan_anchor=route: an untrained planner then
# follows its lane; the demo grid, 3 seeds: planADE 2.60 m against 3.52 with the acceleration anchor
# alone, closed loop CLS-NR 64.9 against 36.8), and the predictions as residuals over the extrapolation
# that fits the store's training neighbours best (prediction_anchor=auto: constant acceleration on the
# removed family simulator's smooth traffic, held acceleration on SUMO; an untrained planner then
# predicts it); curvature outputs in units of 0.01 1/m (raw curvature outputs were the largest single
# cause of slow learning); no dropout (short runs underfit; dropout's mask draws were also 20 % of a CPU
# step); cosine LR with warm-up; the planning terms weighted 3x against the 2 x 11 prediction terms; clipping at 1.
LEARNING_RECIPE = [
    "planner_overrides.input_normalization=true", "planner_overrides.prediction_anchor=auto",
    "planner_overrides.plan_anchor=route",
    "planner_overrides.curvature_output_scale=0.01", "planner_overrides.dropout=0.0",
    "lr_schedule=cosine", "plan_loss_weight=3.0", "grad_clip=1.0",
]

# What each preset sets: train overrides and curriculum/grid fields. The data size belongs to the
# dataset (`data synth`); `demo` documents the size it is tuned for.
GRID_PRESETS: dict[str, dict] = {
    # Seconds per run: for tests.
    "tiny": {"train": ["preset=tiny", "epochs=3", "batch_size=4", "accumulate=1", "lr=1e-3", "lr_step_epochs=2"],
             "e_warm": 1, "e_ramp": 2},
    # The main job on a 2-core CPU: the whole default grid (7 methods x 3 seeds) on the demo data
    # (800 + 200 scenarios) with the tiny planner and the learning recipe. lr 1.5e-3 rather than 2e-3: over
    # 14 seeds its uniform planADE spreads 1.7 % against 2.4 % (CV) at a mean 1.2 % higher (neither
    # difference is significant at 14 seeds; the closing note of the planner-learning issue).
    "demo": {"train": ["preset=tiny", *LEARNING_RECIPE, "epochs=6", "batch_size=16", "accumulate=1", "lr=1.5e-3",
                       "warmup_steps=25"],
             # Non-reactive only: both modes put the demo at 18 min 55 s (closed_loop_agents above).
             "e_warm": 1, "e_ramp": 4, "closed_loop": True, "closed_loop_agents": ["nonreactive"]},
    # A serious CPU experiment (about an hour per run on 5,148 scenarios): the cpu planner and the recipe.
    "cpu": {"train": ["preset=cpu", *LEARNING_RECIPE, "epochs=6", "batch_size=16", "accumulate=1", "lr=1e-3",
                      "warmup_steps=100"],
            "e_warm": 1, "e_ramp": 4},
    # The paper: GameFormer 9.96M, 20 epochs, AdamW 1e-4 / 1e-4, x0.5 every 5, 8 x 4, FP16 on GPUs. Both sign
    # readings of TracIn (methods.py): the default set plus the opponent-side hard selection and hybrid.
    "paper": {"train": ["preset=paper", "epochs=20", "batch_size=8", "accumulate=4", "lr=1e-4",
                        "lr_step_epochs=5", "precision=16-mixed"],
              "e_warm": 3, "e_ramp": 8, "tracin_checkpoints": "final",
              "methods": [*DEFAULT_METHODS, "tracin_bottom20", "hybrid_opponents"]},
}
# Known-answer validation (issue 16): the demo's training recipe on a store from `data corrupt` (the grid
# refuses a store without the `corrupted` column), both TracIn readings, and the oracle control that drops
# the corrupted scenarios. A preset of its own, not the demo: the demo's time budget belongs to the
# planner-learning issue. Six seeds, because the two-sided exact sign-flip test over n paired seeds cannot
# go below 2 / 2^n (n = 6: p >= 0.03125). No closed loop (closed_loop=true adds it): the known answer is
# an open-loop comparison, oracle vs uniform on planADE.
KNOWN_ANSWER = "known-answer"
GRID_PRESETS[KNOWN_ANSWER] = {
    **{k: v for k, v in GRID_PRESETS["demo"].items() if k not in ("closed_loop", "closed_loop_agents")},
    "methods": ["uniform", "tracin_proponents", "tracin_opponents", "loss_spl", "metadata", "tracin_top20",
                "tracin_bottom20", "hybrid_opponents", "oracle"],
    "seeds": [3407, 42, 2024, 7, 123, 777],
}


class GridError(ValueError):
    """A grid that cannot run as asked (unknown method, config mismatch, bad scores)."""


class GridRunError(GridError):
    """The grid started, but a run every other run depends on (the reference run) failed."""


def load_grid_config(preset: str = "tiny", overrides: list[str] | None = None) -> GridConfig:
    """Defaults <- preset <- ``key=value`` overrides, type-checked by OmegaConf.

    ``train.KEY=VALUE`` overrides are appended to the preset's training overrides.
    """
    if preset not in GRID_PRESETS:
        raise ConfigError(f"unknown grid preset {preset!r}; presets: {sorted(GRID_PRESETS)}")
    base = OmegaConf.structured(GridConfig)
    overrides = list(overrides or [])
    train_extra = [o.removeprefix("train.") for o in overrides if o.startswith("train.")]
    grid_overrides = [o for o in overrides if not o.startswith("train.")]
    preset_fields = {**GRID_PRESETS[preset]}
    preset_fields["train"] = [*preset_fields.get("train", []), *train_extra]  # later keys win in load_config
    try:
        cfg = OmegaConf.merge(base, {"preset": preset, **preset_fields}, parse_overrides(grid_overrides))
    except OmegaConfBaseException as e:
        raise ConfigError(f"grid config: {str(e).splitlines()[0]}") from None
    cfg = OmegaConf.to_object(cfg)
    for m in cfg.methods:
        try:
            get_method(m)
        except ValueError as e:
            raise GridError(str(e)) from None
    choices = (("backend", BACKENDS), ("tracin_checkpoints", TRACIN_CHECKPOINTS), ("mechanism", MECHANISMS))
    from gradcurriculum.valuation.tracin import LOSSES, VARIANTS

    choices += (("tracin_variant", tuple(VARIANTS)), ("tracin_loss", tuple(LOSSES)))
    for key, allowed in choices:
        if getattr(cfg, key) not in allowed:
            raise ConfigError(f"key {key!r}: {getattr(cfg, key)!r} is not one of {allowed}")
    if cfg.tracin_variant != "dot" and cfg.tracin_engine == "jvp":
        raise ConfigError(f"key 'tracin_variant': {cfg.tracin_variant!r} needs per-scenario gradient norms, which "
                          "the jvp engine cannot give; add tracin_engine=vmap (or loop)")
    ranges = [("max_parallel", cfg.max_parallel >= 0, ">= 0"), ("score_shards", cfg.score_shards >= 0, ">= 0"),
              ("threads_per_run", cfg.threads_per_run >= 1, ">= 1"),
              ("e_warm", cfg.e_warm >= 0, ">= 0"), ("e_ramp", cfg.e_ramp > cfg.e_warm, f"> e_warm ({cfg.e_warm})"),
              ("w_max", cfg.w_max >= 1, ">= 1"), ("spl_start_fraction", 0 < cfg.spl_start_fraction <= 1, "in (0, 1]"),
              ("closed_loop_limit", cfg.closed_loop_limit >= 0, ">= 0 (0: all)"),
              ("closed_loop_horizon_s", cfg.closed_loop_horizon_s > 0, "> 0"),
              ("closed_loop_replan_every", cfg.closed_loop_replan_every >= 1, ">= 1")]
    for key, ok, expected in ranges:
        if not ok:
            raise ConfigError(f"key {key!r}: must be {expected}, got {getattr(cfg, key)!r}")
    from gradcurriculum.experiments.grid.closed_loop import CLOSED_LOOP_AGENTS

    modes = [m for m, _ in CLOSED_LOOP_AGENTS]
    agents = list(cfg.closed_loop_agents)
    if not agents or len(set(agents)) != len(agents) or not set(agents) <= set(modes):
        raise ConfigError(f"key 'closed_loop_agents': need distinct modes out of {modes}, got {agents}")
    if cfg.data == "???" or cfg.out == "???":
        raise ConfigError("keys 'data' and 'out' are required")
    if len(set(cfg.seeds)) != len(cfg.seeds) or not cfg.seeds:
        raise ConfigError(f"key 'seeds': need distinct seeds, got {cfg.seeds}")
    return cfg
