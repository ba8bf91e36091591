"""The named batch the planner, the losses, the valuation and the trainer consume."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from gradcurriculum.scenario.contract import FIELDS


@dataclass
class ScenarioBatch:
    """B scenarios in the present ego frame (positions [m], headings [rad], 10 Hz).

    Shapes use B = batch, N = 20 neighbours, Tp = 21 past frames, Tf = 80 future steps.
    """

    ego_past: torch.Tensor  # (B, Tp, 7) x, y, heading, vx, vy, ax, ay
    ego_future: torch.Tensor  # (B, Tf, 3) x, y, heading
    neighbors_past: torch.Tensor  # (B, N, Tp, 11) x, y, heading, vx, vy, yaw_rate, length, width, type one-hot
    neighbors_future: torch.Tensor  # (B, N, Tf, 3)
    lanes: torch.Tensor  # (B, 40, 50, 7) x, y, heading, light one-hot (green, yellow, red, unknown)
    crosswalks: torch.Tensor  # (B, 5, 30, 3)
    route_lanes: torch.Tensor  # (B, 10, 50, 3)
    neighbors_valid: torch.Tensor  # (B, N) bool
    neighbors_past_valid: torch.Tensor  # (B, N, Tp) bool
    neighbors_future_valid: torch.Tensor  # (B, N, Tf) bool
    lanes_valid: torch.Tensor  # (B, 40, 50) bool
    crosswalks_valid: torch.Tensor  # (B, 5, 30) bool
    route_lanes_valid: torch.Tensor  # (B, 10, 50) bool
    index: torch.Tensor  # (B,) int64 row of each scenario in its store (maps to scenario_id)

    @classmethod
    def from_numpy(cls, arrays: dict[str, np.ndarray], index: np.ndarray) -> ScenarioBatch:
        """Wrap stacked per-field arrays (leading axis = scenario) without copying where possible."""
        tensors = {f.name: torch.from_numpy(np.ascontiguousarray(arrays[f.name])) for f in FIELDS}
        return cls(**tensors, index=torch.as_tensor(np.asarray(index, dtype=np.int64)))

    @property
    def batch_size(self) -> int:
        return self.ego_past.shape[0]

    def __len__(self) -> int:
        return self.batch_size

    def to(self, device: torch.device | str, non_blocking: bool = False) -> ScenarioBatch:
        return ScenarioBatch(**{k: v.to(device, non_blocking=non_blocking) for k, v in self.items()})

    def select(self, rows: torch.Tensor | slice | list[int]) -> ScenarioBatch:
        """A sub-batch (e.g. one scenario with ``select([i])``), same field layout."""
        return ScenarioBatch(**{k: v[rows] for k, v in self.items()})

    def items(self):
        return ((f.name, getattr(self, f.name)) for f in fields(self))

    def pin_memory(self) -> ScenarioBatch:  # DataLoader(pin_memory=True) calls this
        return ScenarioBatch(**{k: v.pin_memory() for k, v in self.items()})

    @staticmethod
    def concat(batches: list[ScenarioBatch]) -> ScenarioBatch:
        names = [f.name for f in fields(ScenarioBatch)]
        return ScenarioBatch(**{n: torch.cat([getattr(b, n) for b in batches]) for n in names})

    # Element-level validity, derived from the point masks.
    @property
    def lanes_element_valid(self) -> torch.Tensor:  # (B, 40)
        return self.lanes_valid.any(-1)

    @property
    def crosswalks_element_valid(self) -> torch.Tensor:  # (B, 5)
        return self.crosswalks_valid.any(-1)

    @property
    def route_lanes_element_valid(self) -> torch.Tensor:  # (B, 10)
        return self.route_lanes_valid.any(-1)
