"""Level-0 and level-k decoders, batched over all decoded agents and modes.

A = 1 + num_predicted decoded agents (the ego first, then the nearest neighbours), M modes,
T future steps at 0.1 s. Every agent's M queries go through one attention call together,
(B, A * M, d) queries against the shared keys, so there is no Python loop over agents; where
agents need different keys (level k masks each agent's own interaction token) the mask is
per query, (B, A * M, L).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from gradcurriculum.planner.config import PlannerConfig
from gradcurriculum.planner.encoders import SceneEncoding
from gradcurriculum.planner.layers import CrossAttentionBlock, SelfAttentionBlock, mlp
from gradcurriculum.scenario.contract import DT_S
from gradcurriculum.scenario.features import constant_acceleration_path

ACCEL_HOLD_S = 1.0  # how long the held_acceleration anchor keeps the present acceleration [s]


@dataclass
class LevelOutput:
    content: torch.Tensor  # (B, A, M, d) decoded query content (the next level's query)
    trajectories: torch.Tensor  # (B, A, M, T, 4) mu_x, mu_y [m, ego frame], log sigma_x, log sigma_y (raw)
    scores: torch.Tensor  # (B, A, M) mode logits


class GaussianHead(nn.Module):
    """Per mode: 80 x (mu_x, mu_y, log sigma_x, log sigma_y) and one score logit."""

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.horizon = cfg.horizon
        self.trajectory = nn.Sequential(
            nn.Linear(cfg.d_model, cfg.traj_hidden), nn.ELU(), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.traj_hidden, cfg.horizon * 4),
        )
        self.score = mlp(cfg.d_model, cfg.score_hidden, 1, act=nn.ELU)
        # Metres per unit of the mean offsets: below 1, one optimizer step moves a prediction less
        # (as the planning head's curvature unit). The log sigmas stay raw.
        self.register_buffer("output_scale", torch.tensor([cfg.prediction_output_scale] * 2 + [1.0, 1.0]),
                             persistent=False)
        self.scaled = cfg.prediction_output_scale != 1.0
        if cfg.prediction_anchor != "position":
            # Start every mode at the anchor (as the planning head starts near constant velocity):
            # random offsets of the default init put the top-scored mode metres off the anchor.
            # Not exactly zero, so the modes still differ and each learns its own residual.
            nn.init.normal_(self.trajectory[-1].weight, std=1e-3)
            nn.init.zeros_(self.trajectory[-1].bias)

    def forward(self, content: torch.Tensor, anchor_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """content (B, A, M, d), anchor_xy (B, A, T, 2) -> trajectories (B, A, M, T, 4), scores (B, A, M).

        The network regresses displacements from each agent's anchor (``prediction_anchor``).
        """
        B, A, M, _ = content.shape
        out = self.trajectory(content).view(B, A, M, self.horizon, 4)  # (B, A, M, T, 4)
        if self.scaled:
            out = out * self.output_scale.to(out.dtype)
        offset = torch.cat([anchor_xy, torch.zeros_like(anchor_xy)], dim=-1)  # (B, A, T, 4): sigmas untouched
        return out + offset[:, :, None], self.score(content).squeeze(-1)


def prediction_anchor(scene: SceneEncoding, num_agents: int, horizon: int, kind: str = "position") -> torch.Tensor:
    """(B, A, T, 2) [m] what each decoded agent's modes are offsets from.

    ``position``: the present position at every step (the paper). ``constant_velocity``: the
    present position + v t, so an untrained head already predicts constant velocity and the
    network learns the residual. ``constant_acceleration``: on along the present velocity at the
    present along-track acceleration, stopping at 0 m/s (``scenario.features.constant_acceleration_path``).
    ``held_acceleration``: the same for at most ``ACCEL_HOLD_S`` (1 s), then at the speed reached, so an
    agent pulling away from a light or a pedestrian's noisy acceleration does not extrapolate for 8 s.
    """
    xy = scene.agent_xy[:, :num_agents, None, :]  # (B, A, 1, 2)
    if kind == "position":
        return xy.expand(-1, -1, horizon, -1)
    t = DT_S * torch.arange(1, horizon + 1, device=xy.device, dtype=xy.dtype)  # (T,) [s]
    if kind in ("constant_acceleration", "held_acceleration"):
        hold_s = ACCEL_HOLD_S if kind == "held_acceleration" else None
        return constant_acceleration_path(xy[:, :, 0], scene.agent_velocity[:, :num_agents],
                                          scene.agent_velocity_before[:, :num_agents], t, hold_s)  # (B, A, T, 2)
    return xy + scene.agent_velocity[:, :num_agents, None, :] * t[:, None]  # (B, A, T, 2)


def max_over_steps(hidden: torch.Tensor, layer: nn.Linear) -> torch.Tensor:
    """``layer(hidden).max(dim=-2).values`` for hidden (..., T, h) -> (..., d), the same numbers, cheaper.

    The bias is added after the max (exact: adding a constant is monotone in floating point
    too), to (..., d) instead of the T times larger (..., T, d). When h < T / 2 (the cpu and
    tiny presets) the layer is also evaluated only at each channel's winning step t*, found
    on detached values: backward and forward-mode AD then work on (..., d, h) gathered rows
    instead of the (..., T, d) pre-activation (TracIn's jvp about 15 % faster at the cpu
    preset). At h >= T / 2 (paper: h = 64, T = 80) the gathered rows are as large as the
    pre-activation and the plain max is faster.
    """
    *lead, T, h = hidden.shape
    if 2 * h >= T:
        return F.linear(hidden, layer.weight).max(dim=-2).values + layer.bias
    G = math.prod(lead)
    with torch.no_grad():
        winner = F.linear(hidden.detach(), layer.weight.detach()).max(dim=-2).indices  # (..., d) step index
        rows = winner.reshape(G, -1) + torch.arange(G, device=winner.device)[:, None] * T  # (G, d)
    chosen = hidden.reshape(G * T, h).index_select(0, rows.flatten()).view(*lead, -1, h)  # (..., d, h)
    return (chosen * layer.weight).sum(-1) + layer.bias  # (..., d)


class FutureEncoder(nn.Module):
    """Encodes a level's mode trajectories as tokens: per-step (x, y, heading, vx, vy) -> MLP -> max over time.

    Shared by every interaction level. Its input is detached: a level reacts to the previous
    level's futures, it does not steer them.
    """

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.mlp = mlp(5, cfg.future_hidden, cfg.d_model)

    def forward(self, xy: torch.Tensor, origin_xy: torch.Tensor) -> torch.Tensor:
        """xy (B, A, M, T, 2) positions [m], origin_xy (B, A, 2) present positions -> (B, A, M, d)."""
        xy = xy.detach()
        B, A, M, T, _ = xy.shape
        start = origin_xy.detach()[:, :, None, None, :].expand(B, A, M, 1, 2)  # (B, A, M, 1, 2)
        step = torch.diff(torch.cat([start, xy], dim=-2), dim=-2)  # (B, A, M, T, 2) [m per step]
        # Direction of motion over the step; a full atan2 (the release clamps dx >= 1e-3,
        # which folds reversing motion into (-pi/2, pi/2)).
        heading = torch.atan2(step[..., 1], step[..., 0])[..., None]  # (B, A, M, T, 1) [rad]
        features = torch.cat([xy, heading, step / DT_S], dim=-1)  # (B, A, M, T, 5) x, y, heading, vx, vy
        hidden = self.mlp[:-1](features)  # (B, A, M, T, future_hidden)
        return max_over_steps(hidden, self.mlp[-1])  # (B, A, M, d)


class InitialDecoder(nn.Module):
    """Level 0: query = agent token + mode embedding + agent embedding, cross-attending to the scene."""

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.num_agents, self.modes = cfg.num_agents, cfg.modes
        self.horizon, self.anchor = cfg.horizon, cfg.prediction_anchor
        self.mode_embedding = nn.Embedding(cfg.modes, cfg.d_model)
        self.agent_embedding = nn.Embedding(cfg.num_agents, cfg.d_model)
        self.cross = CrossAttentionBlock(cfg.d_model, cfg.heads, cfg.ff, cfg.dropout)
        self.head = GaussianHead(cfg)

    def queries(self, scene: SceneEncoding) -> torch.Tensor:
        """(B, A, M, d): the first A scene tokens are the decoded agents' tokens."""
        A = self.num_agents
        agent_tokens = scene.tokens[:, :A, None, :]  # (B, A, 1, d)
        return (agent_tokens + self.mode_embedding.weight[None, None, :, :]
                + self.agent_embedding.weight[None, :, None, :])

    def forward(self, scene: SceneEncoding) -> LevelOutput:
        query = self.queries(scene)  # (B, A, M, d)
        B, A, M, d = query.shape
        content = self.cross(query.reshape(B, A * M, d), scene.tokens, scene.valid).view(B, A, M, d)
        trajectories, scores = self.head(content, prediction_anchor(scene, A, self.horizon, self.anchor))
        return LevelOutput(content, trajectories, scores)


class InteractionDecoder(nn.Module):
    """Level k: each agent responds to the other agents' level-(k-1) futures and the scene."""

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.num_agents = cfg.num_agents
        self.horizon, self.anchor = cfg.horizon, cfg.prediction_anchor
        self.interaction = SelfAttentionBlock(cfg.d_model, cfg.heads, cfg.ff, cfg.dropout)
        self.cross = CrossAttentionBlock(cfg.d_model, cfg.heads, cfg.ff, cfg.dropout)
        self.head = GaussianHead(cfg)

    def interaction_tokens(self, scene: SceneEncoding, previous: LevelOutput,
                           future_encoder: FutureEncoder) -> tuple[torch.Tensor, torch.Tensor]:
        """-> per-mode future encodings (B, A, M, d) and mixed interaction tokens (B, A, d)."""
        A = self.num_agents
        origin = scene.agent_xy[:, :A]  # (B, A, 2)
        futures = future_encoder(previous.trajectories[..., :2], origin)  # (B, A, M, d)
        weights = previous.scores.softmax(dim=-1)[..., None]  # (B, A, M, 1)
        # The score-weighted average over modes (gameformer.md). If the release's code divides
        # this by M once more (a mean of the weighted terms), its checkpoints need that factor.
        expected = (futures * weights).sum(dim=2)  # (B, A, d)
        return futures, self.interaction(expected, scene.agent_valid[:, :A])

    def keys(self, scene: SceneEncoding, interaction: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys [interaction tokens, scene tokens] (B, A + L, d) and their validity (B, A, A + L).

        Row i is agent i's view: the same keys, with agent i's own interaction token masked.
        """
        A = self.num_agents
        B, L = scene.valid.shape
        others = ~torch.eye(A, dtype=torch.bool, device=interaction.device)  # (A, A)
        agent_keys = scene.agent_valid[:, None, :A] & others[None]  # (B, A, A)
        scene_keys = scene.valid[:, None, :].expand(B, A, L)  # (B, A, L)
        return torch.cat([interaction, scene.tokens], dim=1), torch.cat([agent_keys, scene_keys], dim=-1)

    def forward(self, scene: SceneEncoding, previous: LevelOutput, future_encoder: FutureEncoder) -> LevelOutput:
        futures, interaction = self.interaction_tokens(scene, previous, future_encoder)
        keys, key_valid = self.keys(scene, interaction)  # (B, A + L, d), (B, A, A + L)
        query = previous.content + futures  # (B, A, M, d)
        B, A, M, d = query.shape
        query_valid = key_valid[:, :, None, :].expand(B, A, M, -1).reshape(B, A * M, -1)  # (B, A * M, A + L)
        content = self.cross(query.reshape(B, A * M, d), keys, query_valid).view(B, A, M, d)
        trajectories, scores = self.head(content, prediction_anchor(scene, A, self.horizon, self.anchor))
        return LevelOutput(content, trajectories, scores)


class Decoder(nn.Module):
    """Level 0 then ``levels`` interaction levels; returns every level's output, level 0 first."""

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.level0 = InitialDecoder(cfg)
        self.levels = nn.ModuleList(InteractionDecoder(cfg) for _ in range(cfg.levels))
        # Shared by all levels, so it lives here (and not at all without interaction levels).
        self.future_encoder = FutureEncoder(cfg) if cfg.levels else None

    def forward(self, scene: SceneEncoding) -> list[LevelOutput]:
        outputs = [self.level0(scene)]
        for level in self.levels:
            outputs.append(level(scene, outputs[-1], self.future_encoder))
        return outputs
