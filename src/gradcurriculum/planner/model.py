"""GameFormer: scene encoder -> level-0 and level-k decoders -> planning head.

``forward_features`` (the encoder) and ``forward_head`` (decoders + planning head) are
separate, timm-style, so a caller can encode once and run or differentiate only the heads;
parameters are grouped by name prefix (``encoder.``, ``decoder.``, ``planning_head.``) so
"TracIn on the planning head only" is one argument (``scope_parameters(model, "planning_head")``).
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator

import torch
from torch import nn
from torch.nn.attention import SDPBackend, sdpa_kernel

from gradcurriculum.planner.config import PlannerConfig, get_preset
from gradcurriculum.planner.decoders import Decoder, LevelOutput
from gradcurriculum.planner.encoders import SceneEncoder, SceneEncoding
from gradcurriculum.planner.planning_head import PlanningHead
from gradcurriculum.scenario.batch import ScenarioBatch


@dataclasses.dataclass
class PlannerOutput:
    """Per-level predictions (level 0 first) and the ego plan; A = 1 + num_predicted, ego first."""

    trajectories: tuple[torch.Tensor, ...]  # per level (B, A, M, T, 4) mu_x, mu_y [m], log sigma_x, log sigma_y
    scores: tuple[torch.Tensor, ...]  # per level (B, A, M) mode logits
    plan: torch.Tensor  # (B, T, 3) ego x, y [m], yaw [rad] in [-pi, pi)
    controls: torch.Tensor  # (B, T, 2) clipped acceleration [m/s^2], curvature [1/m]

    @property
    def num_levels(self) -> int:
        return len(self.trajectories)

    @classmethod
    def from_levels(cls, levels: list[LevelOutput], plan: torch.Tensor, controls: torch.Tensor) -> PlannerOutput:
        return cls(tuple(lv.trajectories for lv in levels), tuple(lv.scores for lv in levels), plan, controls)


class GameFormer(nn.Module):
    def __init__(self, config: PlannerConfig):
        super().__init__()
        if config.prediction_anchor == "auto":
            raise ValueError("prediction_anchor='auto' is chosen against a store before a network is built "
                             "(planner.baselines.choose_prediction_anchor, as `gradcurriculum train` does)")
        self.config = config
        self.encoder = SceneEncoder(config)
        self.decoder = Decoder(config)
        self.planning_head = PlanningHead(config)

    def forward_features(self, batch: ScenarioBatch) -> SceneEncoding:
        """The scene encoding (B, L, d) with its masks, agent positions, ego state and route."""
        return self.encoder(batch)

    def forward_head(self, scene: SceneEncoding) -> PlannerOutput:
        """Level-0..K predictions and the plan from a scene encoding."""
        levels = self.decoder(scene)
        ego_content = levels[-1].content[:, 0]  # (B, M, d): the ego is agent 0
        plan, controls = self.planning_head(ego_content, scene.route_lanes, scene.route_valid, scene.ego_state)
        return PlannerOutput.from_levels(levels, plan, controls)

    def forward(self, batch: ScenarioBatch) -> PlannerOutput:
        return self.forward_head(self.forward_features(batch))


def build_model(preset_or_config: str | PlannerConfig = "paper", **overrides) -> GameFormer:
    """``build_model("paper")``, ``build_model("cpu", dropout=0.0)`` or ``build_model(PlannerConfig(...))``."""
    if isinstance(preset_or_config, str):
        config = get_preset(preset_or_config, **overrides)
    elif overrides:
        config = dataclasses.replace(preset_or_config, **overrides)
    else:
        config = preset_or_config
    return GameFormer(config)


# Name prefixes of the parameter groups a caller may pick (e.g. TracIn on the head only).
SCOPES: dict[str, tuple[str, ...]] = {
    "all": ("",),
    "encoder": ("encoder.",),
    "decoder": ("decoder.",),
    "planning_head": ("planning_head.",),
    "heads": ("decoder.", "planning_head."),  # everything after forward_features
}


def scope_parameters(model: GameFormer, scope: str = "all") -> dict[str, nn.Parameter]:
    """Named parameters of one scope (see ``SCOPES``), in ``named_parameters`` order."""
    if scope not in SCOPES:
        raise KeyError(f"unknown parameter scope {scope!r}; known: {sorted(SCOPES)}")
    prefixes = SCOPES[scope]
    return {n: p for n, p in model.named_parameters() if n.startswith(prefixes)}


# Components of the reference parameter table (gameformer.md section 2), by name prefix.
_COMPONENTS = {
    "ego_lstm": "encoder.ego_lstm.",
    "neighbor_lstm": "encoder.neighbor_lstm.",
    "lane_mlp": "encoder.lane_encoder.",
    "crosswalk_mlp": "encoder.crosswalk_encoder.",
    "fusion": "encoder.fusion.",
    "encoder": "encoder.",
    "level_0": "decoder.level0.",
    "future_encoder": "decoder.future_encoder.",
    "decoder": "decoder.",
    "planning_head": "planning_head.",
}


def parameter_counts(model: GameFormer, trainable_only: bool = True) -> dict[str, int]:
    """Parameters per component of the reference table, per interaction level, and the total."""
    named = [(n, p.numel()) for n, p in model.named_parameters() if p.requires_grad or not trainable_only]
    prefixes = dict(_COMPONENTS)
    for k in range(1, model.config.levels + 1):
        prefixes[f"level_{k}"] = f"decoder.levels.{k - 1}."
    counts = {name: sum(c for n, c in named if n.startswith(prefix)) for name, prefix in prefixes.items()}
    counts["total"] = sum(c for _, c in named)
    return counts


@contextlib.contextmanager
def forward_ad_safe() -> Iterator[None]:
    """Backend settings under which ``torch.func.jvp`` runs through the whole planner.

    oneDNN's (and cuDNN's) fused LSTM kernels have no forward-mode derivative, so they are off;
    the planner's attention is explicit math already, and SDPA is pinned to the math backend
    for any caller-side attention. Use it together with ``model.eval()`` (dropout off) so
    scores are deterministic. Restores the previous settings on exit.
    """
    # Only the ``enabled`` switches change: ``backends.*.flags()`` would also reset the
    # caller's determinism and TF32 settings for the duration.
    saved = torch.backends.mkldnn.enabled, torch.backends.cudnn.enabled
    torch.backends.mkldnn.enabled = False
    torch.backends.cudnn.enabled = False
    try:
        with sdpa_kernel(SDPBackend.MATH):
            yield
    finally:
        torch.backends.mkldnn.enabled, torch.backends.cudnn.enabled = saved
