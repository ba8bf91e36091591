"""Planner hyper-parameters and the registry of named presets.

``paper`` is the network the paper trains (9,962,979 trainable parameters, see
``shared/reference/gameformer.md`` section 2); ``cpu`` trains on a 2-core laptop in tens of
minutes over ~5k scenarios; ``tiny`` is for tests (a forward+backward of 4 scenarios in a
small fraction of a second).

The dataclass is plain (not frozen) so that OmegaConf can build a structured config from it
and merge ``key=value`` overrides; ``get_preset`` therefore always returns a fresh copy.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from gradcurriculum.scenario.contract import DT_S, NUM_FUTURE, NUM_PREDICTED

PREDICTION_ANCHORS = ("position", "constant_velocity", "constant_acceleration", "held_acceleration", "auto")
# What ``auto`` chooses among (planner.baselines.choose_prediction_anchor), resolved before a network is built.
EXTRAPOLATION_ANCHORS = ("constant_velocity", "constant_acceleration", "held_acceleration")
PLAN_ANCHORS = ("zero", "acceleration", "route")
ROUTE_STEER_STEPS = 5  # plan_anchor=route re-aims every 5 steps (0.5 s), holding its curvature between
SPEED_FLOORS = ("clamp", "straight_through")  # planning_head.unicycle_rollout: how the floor at 0 m/s differentiates


@dataclass
class PlannerConfig:
    d_model: int = 256  # width of every token
    heads: int = 8  # attention heads (d_model must divide evenly)
    ff: int = 1024  # feed-forward width inside transformer blocks
    dropout: float = 0.1
    encoder_layers: int = 3  # fusion transformer layers over the 236 scene tokens
    levels: int = 2  # interaction levels k = 1..levels after level 0
    modes: int = 6  # trajectory hypotheses per agent
    num_predicted: int = NUM_PREDICTED  # neighbours decoded besides the ego (the nearest ones)
    lstm_layers: int = 2  # ego and neighbour history encoders
    point_hidden: int = 64  # polyline point MLP: F -> point_hidden -> point_hidden2 -> d_model
    point_hidden2: int = 128
    segment_points: int = 10  # polyline points max-pooled into one token
    traj_hidden: int = 512  # Gaussian head, trajectory branch
    score_hidden: int = 64  # Gaussian head, score branch
    future_hidden: int = 64  # future encoder MLP 5 -> future_hidden -> d_model
    plan_hidden: int = 256  # planning MLP 2*d_model -> plan_hidden -> horizon*2
    horizon: int = NUM_FUTURE  # predicted steps at 0.1 s
    # --- training-recipe options of the network (off in ``paper``: the paper feeds raw inputs)
    input_normalization: bool = False  # divide inputs by fixed per-channel scales (encoders.INPUT_SCALES)
    curvature_output_scale: float = 1.0  # curvature [1/m] per unit of the planning MLP's output (see planning_head)
    accel_output_scale: float = 1.0  # acceleration [m/s^2] per unit of the planning MLP's output
    prediction_output_scale: float = 1.0  # metres per unit of the Gaussian head's mean offsets (1 = raw, paper)
    prediction_anchor: str = "position"  # position: modes regress offsets from the present position |
    #   constant_velocity: from each agent's constant-velocity extrapolation (present position + v t) |
    #   constant_acceleration: from its present along-track acceleration held, stopping at 0 m/s |
    #   held_acceleration: the same for at most 1 s, then at the speed reached (decoders.ACCEL_HOLD_S) |
    #   auto: whichever of those three extrapolates the training split's neighbours best (lowest ADE); the
    #   trainer resolves it against the store before building the network, and the checkpoint keeps the choice
    plan_anchor: str = "zero"  # zero: the planning MLP's controls are absolute (paper) | acceleration: its
    #   accelerations are offsets from plan_anchor_gain x the ego's present acceleration, so an untrained
    #   head plans about that acceleration held instead of constant speed (planning_head.anchor_controls) |
    #   route: the same accelerations, and curvatures that steer, every 0.5 s, at a point ahead on the
    #   nearest route lane (planning_head.route_curvature), so an untrained head follows its route
    plan_anchor_gain: float = 0.75  # share of the present acceleration the anchor holds (below 1, so a
    #   planner driving on its own outputs in closed loop settles instead of integrating its residuals)
    plan_anchor_curvature_gain: float = 0.0  # share of the present curvature (yaw rate / speed) it holds
    plan_anchor_route_tau_s: float = 0.5  # route: time constant [s] of the steering, at least its 0.5 s period
    #   (ROUTE_STEER_STEPS; on the training splits of both engines, untrained, 0.3-0.5 s with
    #   re-aiming every step were within 0.03 m of each other)
    speed_floor: str = "clamp"  # SPEED_FLOORS: clamp (paper: no gradient below 0 m/s) |
    #   straight_through (the same plans; the gradient passes the floor, so a plan stuck at standstill has one)

    def __post_init__(self):
        if self.d_model % self.heads:
            raise ValueError(f"d_model={self.d_model} is not divisible by heads={self.heads}")
        for name in ("encoder_layers", "modes", "lstm_layers", "segment_points", "horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.levels < 0:
            raise ValueError(f"levels must be >= 0, got {self.levels}")
        if min(self.curvature_output_scale, self.accel_output_scale, self.prediction_output_scale) <= 0:
            raise ValueError("curvature_output_scale, accel_output_scale and prediction_output_scale must be > 0")
        if self.prediction_anchor not in PREDICTION_ANCHORS:
            raise ValueError(f"prediction_anchor must be one of {PREDICTION_ANCHORS}, got {self.prediction_anchor!r}")
        for name in ("plan_anchor_gain", "plan_anchor_curvature_gain"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.plan_anchor not in PLAN_ANCHORS:
            raise ValueError(f"plan_anchor must be one of {PLAN_ANCHORS}, got {self.plan_anchor!r}")
        if self.plan_anchor == "route" and self.plan_anchor_curvature_gain:
            raise ValueError("plan_anchor=route sets the curvature anchor from the route; plan_anchor_curvature_gain "
                             f"must be 0 with it, got {self.plan_anchor_curvature_gain}")
        if self.plan_anchor_route_tau_s < ROUTE_STEER_STEPS * DT_S:  # a shorter one overshoots each aim
            raise ValueError(f"plan_anchor_route_tau_s must be >= {ROUTE_STEER_STEPS * DT_S:g} s, the anchor's "
                             f"steering period; got {self.plan_anchor_route_tau_s}")
        if self.speed_floor not in SPEED_FLOORS:
            raise ValueError(f"speed_floor must be one of {SPEED_FLOORS}, got {self.speed_floor!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    @property
    def num_agents(self) -> int:
        """Decoded agents: the ego plus the predicted neighbours."""
        return 1 + self.num_predicted


PRESETS: dict[str, PlannerConfig] = {
    # The paper's network: 3 encoder layers, 2 interaction levels.
    "paper": PlannerConfig(),
    # The paper's structure (two interaction levels) at 1/8 of its parameters and about 1/4 of
    # its time per scenario: 20-35 scenarios/s on 2 CPU cores, so an epoch of 5k scenarios
    # takes 3-4 minutes and a 10-epoch run about half an hour.
    "cpu": PlannerConfig(
        d_model=96, heads=4, ff=384, encoder_layers=2, levels=2, lstm_layers=1,
        point_hidden=32, point_hidden2=64, traj_hidden=192, score_hidden=32, future_hidden=32, plan_hidden=96,
    ),
    # For tests: every code path (one interaction level), nothing of the width.
    "tiny": PlannerConfig(
        d_model=32, heads=2, ff=64, encoder_layers=1, levels=1,
        point_hidden=16, point_hidden2=32, traj_hidden=64, score_hidden=16,
        future_hidden=16, plan_hidden=32,
    ),
}


def get_preset(name: str, **overrides) -> PlannerConfig:
    """A fresh copy of a registered preset, with optional field overrides."""
    if name not in PRESETS:
        raise KeyError(f"unknown planner preset {name!r}; known: {sorted(PRESETS)}")
    return dataclasses.replace(PRESETS[name], **overrides)


def register_preset(name: str, config: PlannerConfig) -> None:
    """Add a preset (tests parametrised over ``PRESETS`` then cover it)."""
    if name in PRESETS:
        raise KeyError(f"planner preset {name!r} already registered")
    PRESETS[name] = config
