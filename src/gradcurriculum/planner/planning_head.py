"""Planning head: route-aware decoding of the ego's final-level content into a kinematic plan.

The network outputs 80 x (acceleration [m/s^2], curvature [1/m]); a differentiable unicycle
model integrates them at dt = 0.1 s from the ego's present state, so every plan is
kinematically feasible within the clip limits.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from gradcurriculum.planner.config import ROUTE_STEER_STEPS, PlannerConfig
from gradcurriculum.planner.encoders import PolylineEncoder
from gradcurriculum.planner.layers import CrossAttentionBlock
from gradcurriculum.scenario.contract import DT_S, POLYLINE_CHANNELS, ROUTE_LANE_POINTS

MAX_ACCEL_MPS2 = 5.0  # [m/s^2] |acceleration| limit
MAX_CURVATURE_PER_M = 0.5  # [1/m] |curvature| limit
# How the speed floor at 0 differentiates (PlannerConfig.speed_floor, config.SPEED_FLOORS); both give the same plan.
#   clamp: the paper's max(0, v); no gradient where v < 0, so a plan stuck at standstill passes none
#     (on the demo store 9-11 % of the training scenarios: benchmarks/known_answer_detection.py).
#   straight_through: the same value, with the gradient of v everywhere (v + (max(0, v) - v).detach()).
#     Measured there, it does not rescue TracIn's detection of swapped futures (dot on the planning loss
#     0.54 -> 0.50 AUC; self-influence 0.64 -> 0.70), so the paper's clamp stays the default.


def anchor_controls(ego_state: torch.Tensor, gain: float, curvature_gain: float = 0.0) -> torch.Tensor:
    """(B, 1, 2) the controls ``plan_anchor=acceleration`` offsets the MLP's from, broadcast over the
    horizon: ``gain`` x the ego's present acceleration and ``curvature_gain`` x its present curvature
    (yaw rate / speed, the speed at least 1 m/s), each within its limit; ego_state (B, 6).

    Why shares below 1 (measured in closed loop on the demo store, 16 validation scenarios): the next
    call's present acceleration is what the tracker made of this plan, about anchor + residual. At
    gain 1 every call adds its residual to the last, and the planners ran away (demo grid with both
    gains 1: CLS-NR 10.5, uniform, against 41.3 unanchored, though its open-loop planADE was the best,
    3.28 m); at gain g the acceleration settles at residual / (1 - g). Open loop, 0.75 x the present
    acceleration held is also a better plan than all of it (4.13 against 4.29 m, untrained). The
    present curvature is not worth holding (0.5 of it gained 0.08 m open loop over three seeds,
    within their spread); the recipe's curvature anchor steers onto the route (``route_curvature``).
    """
    accel = gain * ego_state[:, 4].clamp(-MAX_ACCEL_MPS2, MAX_ACCEL_MPS2)  # (B,)
    curvature = ego_state[:, 5] / ego_state[:, 3].abs().clamp(min=1.0)  # (B,) yaw rate / speed (>= 1 m/s)
    curvature = curvature_gain * curvature.clamp(-MAX_CURVATURE_PER_M, MAX_CURVATURE_PER_M)
    return torch.stack([accel, curvature], dim=-1)[:, None]  # (B, 1, 2)


ROUTE_CAPTURE_M = 5.0  # [m] route points farther than this from the anchor path steer nothing
ROUTE_LOOKAHEAD_S, ROUTE_LOOKAHEAD_MIN_M = 0.5, 2.0  # the aim point: speed x 0.5 s ahead, at least 2 m


def route_curvature(ego_state: torch.Tensor, accel: torch.Tensor, route: torch.Tensor, route_valid: torch.Tensor,
                    tau_s: float, horizon: int, dt: float = DT_S) -> torch.Tensor:
    """(B, T) curvatures [1/m] that keep turning the ego onto its route: ``plan_anchor=route``.

    A unicycle starts at the present state (ego_state (B, 6)) and holds ``accel`` (B,) [m/s^2]
    (its speed as the rollout's: v0 + a t, at least 0). Every ROUTE_STEER_STEPS steps it aims at a
    point ahead on its route: the nearest valid route-lane point (route (B, R, P, 3) x, y, heading;
    route_valid (B, R, P)) moved along that point's heading by the look-ahead (speed x
    ROUTE_LOOKAHEAD_S, at least ROUTE_LOOKAHEAD_MIN_M), and holds, until the next aim, the curvature
    that closes the heading error to it with time constant ``tau_s``: error / (speed x tau), the
    speed at least 1 m/s, within the curvature limit. So the path turns with the lane and comes back
    to it from a sideways offset; no route point within ROUTE_CAPTURE_M: curvature 0. The inputs are
    data: it adds no parameter and no tangent, and in closed loop it steers the ego back to its route
    instead of holding what it did last.

    Re-aiming every step (80 iterations of about 30 small ops) cost 20 ms per call on a 2-core CPU,
    a quarter of a tiny-planner training step (the demo took 14.5 instead of 12.9 min); every 0.5 s
    it costs 3-5 ms at the same accuracy (untrained, gain 0.75, training splits: 3.38 against 3.39 m
    planADE on the demo store, 5.26 against 5.24 m on 2,000 SUMO windows).
    """
    if tau_s < ROUTE_STEER_STEPS * dt:
        raise ValueError(f"tau_s must be >= the steering period {ROUTE_STEER_STEPS * dt:g} s, got {tau_s}")
    B = route.shape[0]
    far = torch.full_like(route[..., :2], 1e4)  # invalid points: never the nearest within the capture distance
    points = torch.where(route_valid[..., None], route[..., :2], far).reshape(B, -1, 2)  # (B, R * P, 2)
    heading = route[..., 2].reshape(B, -1)  # (B, R * P)
    table = torch.cat([points, torch.cos(heading)[..., None], torch.sin(heading)[..., None]], dim=-1)  # (B, R * P, 4)
    position, yaw = ego_state[:, :2], ego_state[:, 2]  # (B, 2), (B,)
    times = dt * torch.arange(1, horizon + 1, dtype=ego_state.dtype, device=ego_state.device)  # (T,) [s]
    speeds = (ego_state[:, 3:4] + accel[:, None] * times).clamp(min=0.0)  # (B, T) [m/s]
    gains = 1.0 / (speeds.clamp(min=1.0) * tau_s)  # (B, T) [1/m per rad]
    aheads = (speeds * ROUTE_LOOKAHEAD_S).clamp(min=ROUTE_LOOKAHEAD_MIN_M)  # (B, T) [m]
    steps = speeds * dt  # (B, T) [m] travelled per step
    out = []
    for t in range(0, horizon, ROUTE_STEER_STEPS):
        cos, sin = torch.cos(yaw), torch.sin(yaw)
        d2 = (points - position[:, None]).square().sum(-1)  # (B, R * P) [m^2]
        nearest_d2, nearest = d2.min(dim=-1)  # (B,)
        near = table.gather(1, nearest[:, None, None].expand(B, 1, 4))[:, 0]  # (B, 4) x, y, cos, sin
        to_aim = near[:, :2] + aheads[:, t, None] * near[:, 2:] - position  # (B, 2) [m]
        error = torch.atan2(cos * to_aim[:, 1] - sin * to_aim[:, 0], cos * to_aim[:, 0] + sin * to_aim[:, 1])  # [rad]
        captured = (nearest_d2 <= ROUTE_CAPTURE_M**2).to(error.dtype)
        curvature = (error * gains[:, t] * captured).clamp(-MAX_CURVATURE_PER_M, MAX_CURVATURE_PER_M)  # (B,)
        travelled = steps[:, t : t + ROUTE_STEER_STEPS]  # (B, S) [m] the steps until the next aim
        yaws = yaw[:, None] + curvature[:, None] * travelled.cumsum(-1)  # (B, S), the rollout's semi-implicit Euler
        position = position + torch.stack([(travelled * torch.cos(yaws)).sum(-1),
                                           (travelled * torch.sin(yaws)).sum(-1)], dim=-1)
        yaw = yaws[:, -1]
        out.append(curvature[:, None].expand_as(travelled))
    return torch.cat(out, dim=-1)  # (B, T)


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap [rad] to [-pi, pi). The floor has zero derivative, so gradients (and tangents) pass as 1."""
    return angle - 2 * math.pi * torch.floor((angle + math.pi) / (2 * math.pi))


def unicycle_rollout(
    controls: torch.Tensor, state: torch.Tensor, dt: float = DT_S, speed_floor: str = "clamp"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Integrate controls (B, T, 2) = (acceleration [m/s^2], curvature [1/m]) from state (B, >= 4).

    state = present x [m], y [m], yaw [rad], speed [m/s] (further columns are ignored). Semi-implicit
    Euler, as the release:
    speed_t = max(0, v0 + sum_{s<=t} a_s dt), yaw_t = yaw0 + sum kappa_s v_s dt, then positions
    from speed_t and yaw_t. Returns the plan (B, T, 3) x, y [m], yaw [rad] wrapped to [-pi, pi),
    and the clipped controls (B, T, 2). ``speed_floor`` (``config.SPEED_FLOORS``) changes only the gradient.
    """
    # Integrate in at least float32: a cumulative sum in bf16 / fp16 drifts by metres over 8 s.
    dtype = torch.promote_types(controls.dtype, torch.float32)
    controls, state = controls.to(dtype), state[:, :4].to(dtype)
    accel = controls[..., 0].clamp(-MAX_ACCEL_MPS2, MAX_ACCEL_MPS2)  # (B, T)
    curvature = controls[..., 1].clamp(-MAX_CURVATURE_PER_M, MAX_CURVATURE_PER_M)  # (B, T)
    speed = state[:, 3:4] + torch.cumsum(accel * dt, dim=-1)  # (B, T) [m/s], before the floor
    if speed_floor == "straight_through":  # detach drops the tangent too, so jvp sees the same derivative
        speed = speed + (speed.clamp(min=0.0) - speed).detach()
    else:
        speed = speed.clamp(min=0.0)
    yaw = state[:, 2:3] + torch.cumsum(curvature * speed * dt, dim=-1)  # (B, T) [rad], unwrapped
    x = state[:, 0:1] + torch.cumsum(speed * torch.cos(yaw) * dt, dim=-1)  # (B, T)
    y = state[:, 1:2] + torch.cumsum(speed * torch.sin(yaw) * dt, dim=-1)  # (B, T)
    plan = torch.stack([x, y, wrap_angle(yaw)], dim=-1)  # (B, T, 3)
    return plan, torch.stack([accel, curvature], dim=-1)


class PlanningHead(nn.Module):
    """Route polylines -> cross-attention from the ego's mode contents -> MLP -> unicycle rollout."""

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.horizon = cfg.horizon
        self.route_encoder = PolylineEncoder(POLYLINE_CHANNELS, ROUTE_LANE_POINTS, cfg)
        self.route_attention = CrossAttentionBlock(cfg.d_model, cfg.heads, cfg.ff, cfg.dropout)
        self.controls = nn.Sequential(
            nn.Linear(2 * cfg.d_model, cfg.plan_hidden), nn.ELU(), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.plan_hidden, cfg.horizon * 2),
        )
        # Start from near-zero controls, i.e. about the constant-velocity plan, instead of random
        # ones: random outputs mostly land beyond the clip limits, where the clamp passes no
        # gradient, and the plan then learns slowly (tiny preset, 800 family-simulator scenarios, 5 epochs:
        # planADE 16.1 m with the default init, 4.9 m with this one). Not exactly zero, so every
        # earlier layer still gets a gradient at the first step.
        nn.init.normal_(self.controls[-1].weight, std=1e-3)
        nn.init.zeros_(self.controls[-1].bias)
        # Output units: a curvature of 0.01 1/m held at 10 m/s for 8 s moves the plan's end by
        # about 30 m sideways, so one optimizer step on raw curvature outputs swings the plan by
        # metres and the head barely learns (an MLP on crude features with this rollout: 8-13 m
        # planADE in raw units, 3.1 m with curvature in units of 0.01 1/m). The scales set the
        # physical size of one output unit; 1 (raw, the paper) multiplies by nothing.
        scale = (cfg.accel_output_scale, cfg.curvature_output_scale)
        self.register_buffer("output_scale", torch.tensor(scale), persistent=False)
        self.scaled = scale != (1.0, 1.0)
        self.speed_floor = cfg.speed_floor
        self.anchored = cfg.plan_anchor in ("acceleration", "route")
        self.route_tau_s = cfg.plan_anchor_route_tau_s if cfg.plan_anchor == "route" else None
        self.anchor_gain = cfg.plan_anchor_gain
        self.anchor_curvature_gain = cfg.plan_anchor_curvature_gain

    def forward(self, ego_content: torch.Tensor, route: torch.Tensor, route_valid: torch.Tensor,
                ego_state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ego_content (B, M, d), route (B, R, P, 3), route_valid (B, R, P), ego_state (B, 6).

        Returns plan (B, T, 3) and the clipped controls (B, T, 2).
        """
        tokens, token_valid = self.route_encoder(route, route_valid)  # (B, R * S, d), (B, R * S)
        # The first route token always counts, so a scenario without a route still has a key.
        token_valid = torch.cat([torch.ones_like(token_valid[:, :1]), token_valid[:, 1:]], dim=1)
        route_context = self.route_attention(ego_content, tokens, token_valid)  # (B, M, d)
        pooled = torch.cat([ego_content, route_context], dim=-1).max(dim=1).values  # (B, 2d) max over modes
        controls = self.controls(pooled).view(-1, self.horizon, 2)  # (B, T, 2)
        if self.scaled:
            controls = controls * self.output_scale.to(controls.dtype)
        if self.anchored:  # the MLP's outputs are offsets from the present controls
            anchor = anchor_controls(ego_state, self.anchor_gain, self.anchor_curvature_gain)  # (B, 1, 2)
            if self.route_tau_s is not None:  # curvature: onto the route, step by step
                curvature = route_curvature(ego_state, anchor[:, 0, 0], route, route_valid, self.route_tau_s,
                                            self.horizon)  # (B, T)
                anchor = torch.stack([anchor[..., 0].expand_as(curvature), curvature], dim=-1)  # (B, T, 2)
            controls = controls + anchor.to(controls.dtype)
        return unicycle_rollout(controls, ego_state, speed_floor=self.speed_floor)
