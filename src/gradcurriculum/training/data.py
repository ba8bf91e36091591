"""Epoch data order: seeded by (seed, epoch) only, split across DDP ranks, weighted or not.

Seed pairing (DESIGN.md) needs every method of a seed to see the same data order. So the
order of an epoch is a pure function of ``(seed, epoch)`` and, for the ``sampling``
mechanism, of the weights through a fixed stream of uniforms: the same seed gives the
same shuffle under ``loss`` weighting whatever the weights, and the same uniforms (hence
paired draws) under ``sampling``. Worker processes never touch the order: the sampler runs
in the training process and workers only gather rows.

Across ``world_size`` ranks the global order is padded by wrapping to a multiple of
``world_size`` (like ``DistributedSampler``) and rank r takes positions r, r + W, ...
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import torch

from gradcurriculum.scenario.store import ScenarioDataset, ScenarioStore
from gradcurriculum.training.weighting import Weighting, check_weights

_ORDER_STREAM, _DRAW_STREAM, _TORCH_STREAM = 0, 1, 2


def epoch_order(n: int, seed: int, epoch: int, mechanism: str = "loss",
                weights: np.ndarray | None = None) -> np.ndarray:
    """Positions 0..n-1 of the training split in the order epoch ``epoch`` (1-based) visits them.

    ``loss``: a permutation seeded by (seed, epoch). ``sampling``: n draws with replacement,
    P(i) = w_i / sum w, by inverse CDF of uniforms seeded by (seed, epoch).
    """
    if mechanism == "loss":
        return np.random.default_rng([seed, epoch, _ORDER_STREAM]).permutation(n)
    if mechanism != "sampling":
        raise ValueError(f"unknown weighting mechanism {mechanism!r}")
    w = np.ones(n) if weights is None else check_weights(weights, n, "sampling weights")
    cdf = np.cumsum(w)
    u = np.random.default_rng([seed, epoch, _DRAW_STREAM]).random(n) * cdf[-1]
    # side="right": the first i with cdf[i] > u, so zero-weight scenarios are never drawn.
    return np.minimum(np.searchsorted(cdf, u, side="right"), n - 1)


def rank_share(order: np.ndarray, rank: int, world_size: int) -> np.ndarray:
    """This rank's positions: the order padded by wrapping to a multiple of world_size, strided."""
    if world_size == 1:
        return order
    total = -(-len(order) // world_size) * world_size
    padded = np.concatenate([order, order[: total - len(order)]]) if total > len(order) else order
    return padded[rank::world_size]


def torch_seed(seed: int, epoch: int, rank: int = 0) -> int:
    """The torch RNG seed (dropout) of one epoch on one rank, so a resumed epoch replays exactly."""
    return int(np.random.default_rng([seed, epoch, rank, _TORCH_STREAM]).integers(2**62))


class EpochWeights:
    """The weights of each epoch for the training split, computed once per epoch and cached.

    ``split_weights(epoch)`` is aligned to the split's positions (the order of
    ``ScenarioDataset.rows``); ``row_weights(epoch)`` to store rows (0 outside the split),
    so the trainer looks a batch's weights up by ``batch.index``.
    """

    def __init__(self, weighting: Weighting, store: ScenarioStore, rows: np.ndarray):
        self.weighting = weighting
        if hasattr(weighting, "train_subset"):  # hard selection: train on a fixed subset of the split
            keep = np.asarray(weighting.train_subset(store.scenario_ids[rows]), dtype=bool)
            if keep.shape != rows.shape or not keep.any():
                raise ValueError(f"{weighting!r}: train_subset must select at least one of the {len(rows)} scenarios")
            rows = rows[keep]
        self.rows = rows
        self.scenario_ids = store.scenario_ids[rows]
        self.num_rows = len(store)
        # Online curricula (self-paced learning) weigh by the current model's per-scenario losses;
        # the trainer sets this to a function of the split's store rows.
        self.current_losses: Callable[[np.ndarray], np.ndarray] | None = None
        self._cache: dict[int, np.ndarray] = {}

    def split_weights(self, epoch: int) -> np.ndarray:
        if epoch not in self._cache:
            if getattr(self.weighting, "requires_losses", False):
                if self.current_losses is None:
                    raise RuntimeError(f"{self.weighting!r} needs per-scenario losses but none are provided")
                w = self.weighting.weights(self.scenario_ids, epoch, losses=self.current_losses(self.rows))
            else:
                w = self.weighting.weights(self.scenario_ids, epoch)
            self._cache = {epoch: check_weights(w, len(self.rows), f"{type(self.weighting).__name__} epoch {epoch}")}
        return self._cache[epoch]

    def row_weights(self, epoch: int) -> np.ndarray:
        out = np.zeros(self.num_rows, dtype=np.float64)
        out[self.rows] = self.split_weights(epoch)
        return out


class EpochSampler(torch.utils.data.Sampler[int]):
    """Yields split positions for the current epoch; the epoch is read when iteration starts.

    ``current_epoch`` is a callable (1-based), so the sampler follows the trainer (also after
    a resume) without relying on ``set_epoch`` being called before the iterator is created.
    """

    def __init__(self, n: int, seed: int, mechanism: str, weights: EpochWeights, current_epoch: Callable[[], int],
                 rank: int = 0, world_size: int = 1):
        self.n, self.seed, self.mechanism = n, seed, mechanism
        self.weights, self.current_epoch = weights, current_epoch
        self.rank, self.world_size = rank, world_size
        self.last_epoch: int | None = None

    def order(self, epoch: int) -> np.ndarray:
        w = self.weights.split_weights(epoch) if self.mechanism == "sampling" else None
        return rank_share(epoch_order(self.n, self.seed, epoch, self.mechanism, w), self.rank, self.world_size)

    def __iter__(self) -> Iterator[int]:
        self.last_epoch = self.current_epoch()
        return iter(self.order(self.last_epoch).tolist())

    def __len__(self) -> int:
        return -(-self.n // self.world_size)


def _own_generator(seed: int) -> torch.Generator:
    """DataLoader iterators draw a base seed; from their own generator they leave the global
    torch RNG (dropout) alone, which a resumed epoch must replay exactly."""
    return torch.Generator().manual_seed(seed)


def train_loader(dataset: ScenarioDataset, sampler: EpochSampler, batch_size: int, num_workers: int, seed: int = 0):
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, sampler=sampler, collate_fn=ScenarioDataset.collate,
        num_workers=num_workers, persistent_workers=False, drop_last=False, generator=_own_generator(seed),
    )


def eval_loader(dataset: ScenarioDataset, batch_size: int, num_workers: int, rank: int = 0, world_size: int = 1):
    """Each rank evaluates positions rank, rank + W, ... (no padding: sums over ranks are exact)."""
    positions = list(range(rank, len(dataset), world_size))
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, sampler=positions, collate_fn=ScenarioDataset.collate,
        num_workers=num_workers, generator=_own_generator(0),
    )
