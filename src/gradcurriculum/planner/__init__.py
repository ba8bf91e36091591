"""GameFormer planner: model, presets, per-scenario losses and metrics.

    from gradcurriculum.planner import build_model, per_scenario_loss
    model = build_model("cpu")
    out = model(batch)                       # PlannerOutput
    loss = per_scenario_loss(out, batch)     # LossTerms, .total is (B,)
    loss.total.mean().backward()
"""

from gradcurriculum.planner.config import PRESETS, PlannerConfig, get_preset, register_preset
from gradcurriculum.planner.encoders import SceneEncoding
from gradcurriculum.planner.losses import LossTerms, batch_loss, per_scenario_loss, planning_loss
from gradcurriculum.planner.metrics import METRIC_COUNTS, aggregate_metrics, per_scenario_metrics
from gradcurriculum.planner.model import (
    SCOPES,
    GameFormer,
    PlannerOutput,
    build_model,
    forward_ad_safe,
    parameter_counts,
    scope_parameters,
)
from gradcurriculum.planner.planning_head import unicycle_rollout, wrap_angle

__all__ = [
    "GameFormer", "LossTerms", "METRIC_COUNTS", "PRESETS", "PlannerConfig", "PlannerOutput", "SCOPES",
    "SceneEncoding", "aggregate_metrics", "batch_loss", "build_model", "forward_ad_safe", "get_preset",
    "parameter_counts", "per_scenario_loss", "per_scenario_metrics", "planning_loss", "register_preset",
    "scope_parameters", "unicycle_rollout", "wrap_angle",
]
