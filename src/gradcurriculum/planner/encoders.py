"""Scene encoder: agent histories (LSTMs), map polylines (point MLPs) and their fusion.

Token order of the scene encoding (236 tokens at the contract's sizes):
``[ego, 20 neighbours, 40 lanes x 5 segments, 5 crosswalks x 3 segments]``.
Positions [m] and headings [rad] are in the present ego frame, as the data contract stores them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from gradcurriculum.planner.config import PlannerConfig
from gradcurriculum.planner.layers import SelfAttentionBlock, mlp
from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.contract import (
    CROSSWALK_POINTS,
    EGO_PAST_CHANNELS,
    LANE_CHANNELS,
    LANE_POINTS,
    NEIGHBOR_PAST_CHANNELS,
    POLYLINE_CHANNELS,
)
from gradcurriculum.scenario.features import ACCEL_WINDOW, ego_present_state

# Fixed divisors per input channel when ``input_normalization`` is on: positions in units of 20 m,
# speeds of 10 m/s, accelerations of 2 m/s^2, sizes of 5 m, so every input is O(1). Raw inputs of
# tens of metres saturate the LSTM gates and the first point-MLP layers from the first step.
INPUT_SCALES = {"x": 20.0, "y": 20.0, "vx": 10.0, "vy": 10.0, "ax": 2.0, "ay": 2.0, "length": 5.0, "width": 5.0}


def input_scale(channels: tuple[str, ...], enabled: bool) -> torch.Tensor:
    """(F,) multipliers of the input channels: 1 / INPUT_SCALES[channel], or ones when disabled."""
    return torch.tensor([1.0 / INPUT_SCALES.get(c, 1.0) if enabled else 1.0 for c in channels])


@dataclass
class SceneEncoding:
    """What the decoders and the planning head read; ``forward_features`` returns it."""

    tokens: torch.Tensor  # (B, L, d) fused scene tokens, L = 1 + N + lane and crosswalk segments
    valid: torch.Tensor  # (B, L) bool, False = padding (never attended to)
    agent_xy: torch.Tensor  # (B, 1 + N, 2) present position of the ego and every neighbour slot [m]
    agent_valid: torch.Tensor  # (B, 1 + N) bool, the ego is always valid
    agent_velocity: torch.Tensor  # (B, 1 + N, 2) present vx, vy [m/s] in the ego frame
    agent_velocity_before: torch.Tensor  # (B, 1 + N, 2) vx, vy ACCEL_WINDOW frames earlier (present if unobserved)
    ego_state: torch.Tensor  # (B, 6) present ego x [m], y [m], heading [rad], speed [m/s], and
    #   along-track acceleration [m/s^2] and yaw rate [rad/s], each over the last 0.5 s
    route_lanes: torch.Tensor  # (B, R, P, 3) raw route polylines, padded points zeroed
    route_valid: torch.Tensor  # (B, R, P) bool


def fill_unobserved_frames(history: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """Replace each unobserved frame by the latest earlier observation (or the first one after it).

    history (..., T, F), observed (..., T) bool -> (..., T, F). This is the release's convention
    (frames before the first observation copy the nearest observed state), applied from the
    explicit mask so that whatever an unobserved frame holds cannot reach the network. A history
    with no observed frame is returned as its last frame repeated (its slot is masked anyway).
    """
    T = history.shape[-2]
    t = torch.arange(T, device=history.device).expand_as(observed)  # (..., T)
    latest = torch.where(observed, t, -1).cummax(dim=-1).values  # (..., T) last observed frame <= t
    first = torch.where(observed, t, T).amin(dim=-1, keepdim=True)  # (..., 1) first observed frame
    source = torch.where(latest >= 0, latest, first).clamp(max=T - 1)  # (..., T)
    return history.gather(-2, source[..., None].expand_as(history))


class HistoryEncoder(nn.Module):
    """A multi-layer LSTM over a 21-frame history; its last output is the agent's token."""

    def __init__(self, channels: tuple[str, ...], d_model: int, layers: int, normalize: bool = False):
        super().__init__()
        self.lstm = nn.LSTM(len(channels), d_model, layers, batch_first=True)
        self.normalize = normalize
        self.register_buffer("scale", input_scale(channels, normalize), persistent=False)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        """history (S, T, F) -> (S, d), S sequences (for neighbours S = B * N, one call for all slots)."""
        if self.normalize:
            history = history * self.scale.to(history.dtype)
        if history.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            # oneDNN has a bf16 LSTM only on CPUs with AVX-512 (BF16); elsewhere it fails to build the
            # primitive. The LSTM is a small share of the work, so it runs in its weights' dtype everywhere.
            with torch.autocast("cpu", enabled=False):
                out, _ = self.lstm(history.to(self.lstm.weight_ih_l0.dtype))  # (S, T, d)
        else:
            out, _ = self.lstm(history)  # (S, T, d)
        return out[:, -1]


def sinusoidal_encoding(length: int, d_model: int) -> torch.Tensor:
    """The fixed transformer position encoding over a point index: (length, d_model)."""
    if d_model % 2:
        raise ValueError(f"sinusoidal encoding needs an even width, got {d_model}")
    position = torch.arange(length, dtype=torch.float32)[:, None]  # (length, 1)
    freq = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
    pe = torch.zeros(length, d_model)
    pe[:, 0::2] = torch.sin(position * freq)
    pe[:, 1::2] = torch.cos(position * freq)
    return pe


class PolylineEncoder(nn.Module):
    """Point MLP + position encoding, then max-pool over windows of ``segment_points`` points.

    A polyline of P points becomes P / segment_points tokens. A token is padding if any of its
    points is padding (the release's rule), so a token never mixes real and padded points.
    """

    def __init__(self, channels: tuple[str, ...], points: int, cfg: PlannerConfig):
        super().__init__()
        if points % cfg.segment_points:
            raise ValueError(f"{points} polyline points do not split into windows of {cfg.segment_points}")
        self.segment_points = cfg.segment_points
        self.point_mlp = mlp(len(channels), cfg.point_hidden, cfg.point_hidden2, cfg.d_model)
        self.normalize = cfg.input_normalization
        self.register_buffer("scale", input_scale(channels, self.normalize), persistent=False)
        self.register_buffer("position", sinusoidal_encoding(points, cfg.d_model), persistent=False)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, points: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points (B, E, P, F), valid (B, E, P) bool -> tokens (B, E * S, d), token_valid (B, E * S)."""
        B, E, P, _ = points.shape
        W = self.segment_points
        S = P // W
        points = torch.where(valid[..., None], points, 0.0)  # padding is zero whatever the store holds
        if self.normalize:
            points = points * self.scale.to(points.dtype)
        # The last layer's bias joins the position encoding: one pass over (B, E, P, d) less.
        hidden, last = self.point_mlp[:-1](points), self.point_mlp[-1]
        h = self.drop(F.linear(hidden, last.weight) + (self.position + last.bias))  # (B, E, P, d)
        h = h.view(B, E, S, W, -1).max(dim=3).values  # (B, E, S, d)
        token_valid = valid.view(B, E, S, W).all(dim=-1)  # (B, E, S)
        return h.reshape(B, E * S, -1), token_valid.reshape(B, E * S)


class SceneEncoder(nn.Module):
    """Ego LSTM + one shared neighbour LSTM + lane / crosswalk polylines -> post-norm transformer."""

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        d = cfg.d_model
        norm = cfg.input_normalization
        self.ego_lstm = HistoryEncoder(EGO_PAST_CHANNELS, d, cfg.lstm_layers, norm)
        self.neighbor_lstm = HistoryEncoder(NEIGHBOR_PAST_CHANNELS, d, cfg.lstm_layers, norm)
        self.lane_encoder = PolylineEncoder(LANE_CHANNELS, LANE_POINTS, cfg)
        self.crosswalk_encoder = PolylineEncoder(POLYLINE_CHANNELS, CROSSWALK_POINTS, cfg)
        self.fusion = nn.ModuleList(
            SelfAttentionBlock(d, cfg.heads, cfg.ff, cfg.dropout) for _ in range(cfg.encoder_layers)
        )

    @property
    def dtype(self) -> torch.dtype:
        """The parameters' dtype; inputs are cast to it (autocast then does the rest)."""
        return self.ego_lstm.lstm.weight_ih_l0.dtype

    def agent_histories(self, batch: ScenarioBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Network inputs of the agents: ego (B, Tp, 7) and neighbours (B, N, Tp, 11), padding zeroed."""
        dtype = self.dtype
        ego = batch.ego_past.to(dtype)
        neighbors = fill_unobserved_frames(batch.neighbors_past.to(dtype), batch.neighbors_past_valid)
        neighbors = torch.where(batch.neighbors_valid[:, :, None, None], neighbors, 0.0)  # (B, N, Tp, 11)
        return ego, neighbors

    def encode_agents(self, ego: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
        """ego (B, Tp, 7), neighbours (B, N, Tp, 11) -> agent tokens (B, 1 + N, d)."""
        B, N, Tp, F = neighbors.shape
        ego_token = self.ego_lstm(ego)  # (B, d)
        neighbor_tokens = self.neighbor_lstm(neighbors.reshape(B * N, Tp, F)).view(B, N, -1)  # (B, N, d)
        return torch.cat([ego_token[:, None], neighbor_tokens], dim=1)

    def fuse(self, batch: ScenarioBatch, agent_tokens: torch.Tensor, ego: torch.Tensor,
             neighbors: torch.Tensor) -> SceneEncoding:
        """Encode the map, fuse it with the agent tokens (B, 1 + N, d) and package the result."""
        dtype = self.dtype
        B = agent_tokens.shape[0]
        lanes, lanes_valid = self.lane_encoder(batch.lanes.to(dtype), batch.lanes_valid)  # (B, 200, d)
        crosswalks, crosswalks_valid = self.crosswalk_encoder(
            batch.crosswalks.to(dtype), batch.crosswalks_valid
        )  # (B, 15, d)
        ego_valid = torch.ones(B, 1, dtype=torch.bool, device=agent_tokens.device)
        agent_valid = torch.cat([ego_valid, batch.neighbors_valid], dim=1)  # (B, 1 + N)

        x = torch.cat([agent_tokens, lanes, crosswalks], dim=1)  # (B, L, d)
        valid = torch.cat([agent_valid, lanes_valid, crosswalks_valid], dim=1)  # (B, L)
        for layer in self.fusion:
            x = layer(x, valid)

        present = torch.cat([ego[:, None, -1, :2], neighbors[:, :, -1, :2]], dim=1)  # (B, 1 + N, 2)
        velocity = torch.cat([ego[:, None, -1, 3:5], neighbors[:, :, -1, 3:5]], dim=1)  # (B, 1 + N, 2)
        before = -1 - ACCEL_WINDOW
        velocity_before = torch.cat([ego[:, None, before, 3:5], neighbors[:, :, before, 3:5]], dim=1)  # (B, 1 + N, 2)
        observed = torch.cat([ego_valid, batch.neighbors_past_valid[:, :, before]], dim=1)  # (B, 1 + N)
        velocity_before = torch.where(observed[..., None], velocity_before, velocity)
        ego_state = ego_present_state(ego)  # (B, 6) x, y, heading, speed, acceleration, yaw rate
        route_valid = batch.route_lanes_valid
        route = torch.where(route_valid[..., None], batch.route_lanes.to(dtype), 0.0)  # (B, R, P, 3)
        return SceneEncoding(x, valid, present, agent_valid, velocity, velocity_before, ego_state, route, route_valid)

    def forward(self, batch: ScenarioBatch) -> SceneEncoding:
        ego, neighbors = self.agent_histories(batch)
        return self.fuse(batch, self.encode_agents(ego, neighbors), ego, neighbors)
