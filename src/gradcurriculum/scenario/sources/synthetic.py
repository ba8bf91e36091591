"""The embedded synthetic source: nuPlan-like scenarios from the traffic simulator (``gradcurriculum.sim``).

    for sample, meta in generate(num=1000, seed=0, split="train", workers=2):
        ...  # sample: the contract's arrays (extract_features of the scene); meta: one manifest row

Determinism: scenario ``index`` of ``(seed, split)`` draws everything from
``np.random.SeedSequence([seed, split_code, index])``; its family comes from exact
per-family counts (largest remainder over ``num``) shuffled with
``SeedSequence([seed, split_code])``. Scenarios are simulated in fixed blocks of
``BLOCK`` consecutive indices (``sim.world.Batch``), but a scenario's result does not
depend on its block companions, so the same arguments give byte-identical samples with
1 or N workers, and ``generate_scene(family_plan(...)[i], scenario_rng(seed, split, i))``
reproduces sample i exactly. Splits use different seed streams, so train and val of one
seed never share a scenario. With ``workers`` > 1 blocks run in a process pool (fork
where available), in order, with a bounded number of blocks in flight.
"""

from __future__ import annotations

import hashlib
import itertools
import multiprocessing as mp
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gradcurriculum.scenario.contract import SPLITS
from gradcurriculum.scenario.features import WorldScene, extract_features
from gradcurriculum.sim import maps
from gradcurriculum.sim.families import DEFAULT_MIX, FAMILIES, assign_families, normalise_mix
from gradcurriculum.sim.families import parse_mix as _parse_mix
from gradcurriculum.sim.world import simulate, simulate_batch

SOURCE = "synthetic"
BLOCK = 64  # scenarios simulated together (amortises numpy's per-call overhead); fixes the work split
PREBUILD_FROM = 512  # with a pool, compile the road-network catalogue once in the parent from this size
IN_FLIGHT = 3  # blocks per worker submitted ahead of the consumer

__all__ = ["BLOCK", "DEFAULT_MIX", "SOURCE", "family_plan", "generate", "generate_scene", "parse_mix",
           "scenario_rng", "scenario_token", "synthesize_store"]


def parse_mix(text: str) -> dict[str, float]:
    """'cut_in=0.2,following_lane_with_lead=0.8' -> {family: share} (normalised); 'default' -> DEFAULT_MIX."""
    return _parse_mix(text)


def _split_code(split: str) -> int:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    return SPLITS.index(split)


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def scenario_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The generator every random choice of scenario ``index`` is drawn from."""
    return np.random.default_rng(np.random.SeedSequence([_check_seed(seed), _split_code(split), int(index)]))


def scenario_token(seed: int, split: str, index: int) -> str:
    """16 hex characters, stable for (seed, split, index)."""
    key = f"gradcurriculum/synthetic/{_check_seed(seed)}/{split}/{int(index)}".encode()
    return hashlib.blake2b(key, digest_size=8).hexdigest()


def family_plan(num: int, seed: int, split: str, mix: dict[str, float] | None = None) -> list[str]:
    """The family of every index: exact counts from the mix, shuffled by (seed, split)."""
    rng = np.random.default_rng(np.random.SeedSequence([_check_seed(seed), _split_code(split)]))
    return assign_families(num, DEFAULT_MIX if mix is None else mix, rng)


def generate_scene(family: str, rng: np.random.Generator) -> WorldScene:
    """Simulate one scenario of ``family`` and return its global-frame scene."""
    if family not in FAMILIES:
        raise ValueError(f"unknown scenario family {family!r}; valid: {', '.join(sorted(FAMILIES))}")
    return simulate(FAMILIES[family].build(rng)).scene


def _block(task: tuple[int, str, int, list[str]]) -> list[tuple[dict[str, np.ndarray], dict[str, str]]]:
    """Build, simulate and featurise one block of consecutive scenario indices."""
    seed, split, start, families = task
    specs = [FAMILIES[f].build(scenario_rng(seed, split, start + k)) for k, f in enumerate(families)]
    out = []
    for k, (family, ro) in enumerate(zip(families, simulate_batch(specs))):
        token = scenario_token(seed, split, start + k)
        name = ro.spec.net.name
        meta = {"scenario_id": f"{name}_{token}", "source": SOURCE, "map_name": name,
                "scenario_type": family, "split": split, "token": token, "group": name}
        out.append((extract_features(ro.scene), meta))
    return out


def _context():
    methods = mp.get_all_start_methods()
    return mp.get_context("fork" if "fork" in methods else "spawn")


def generate(num: int, seed: int, split: str, mix: dict[str, float] | None = None, workers: int = 1,
             progress: bool = True) -> Iterator[tuple[dict[str, np.ndarray], dict[str, str]]]:
    """Yield ``num`` synthetic scenarios ``(sample, meta)`` in index order.

    ``sample`` holds the contract's fields (``contract.FIELDS``); ``meta`` the manifest
    columns (``contract.MANIFEST_COLUMNS``). ``mix`` maps family names to shares
    (default ``DEFAULT_MIX``); ``workers`` > 1 simulates blocks in a process pool.
    """
    if isinstance(num, bool) or not isinstance(num, (int, np.integer)) or num < 0:
        raise ValueError(f"num must be a non-negative integer, got {num!r}")
    _check_seed(seed)
    _split_code(split)
    mix = normalise_mix(DEFAULT_MIX if mix is None else mix)
    families = family_plan(int(num), seed, split, mix)
    tasks = [(int(seed), split, start, families[start:start + BLOCK]) for start in range(0, int(num), BLOCK)]
    with tqdm(total=int(num), disable=not progress, desc=f"synthetic {split}", unit="scenario") as bar:
        if workers <= 1 or len(tasks) <= 1:
            for task in tasks:
                for item in _block(task):
                    yield item
                    bar.update(1)
            return
        if num >= PREBUILD_FROM and "fork" in mp.get_all_start_methods():
            for build, args in maps.catalogue():  # compile once here; forked workers inherit them
                build(*args)
        n_proc = min(int(workers), len(tasks))
        with _context().Pool(n_proc) as pool:
            # Ordered, with at most IN_FLIGHT blocks per worker queued or finished but not yet
            # consumed, so memory stays bounded however slowly the caller writes the samples.
            pending: deque = deque()
            todo = iter(tasks)
            for task in itertools.islice(todo, IN_FLIGHT * n_proc):
                pending.append(pool.apply_async(_block, (task,)))
            while pending:
                block = pending.popleft().get()
                nxt = next(todo, None)
                if nxt is not None:
                    pending.append(pool.apply_async(_block, (nxt,)))
                for item in block:
                    yield item
                    bar.update(1)


def synthesize_store(out: str | Path, train: int, val: int, seed: int = 0, mix: dict[str, float] | None = None,
                     workers: int = 1, overwrite: bool = False, progress: bool = True) -> Path:
    """Generate ``train`` + ``val`` scenarios and write them to a dataset store at ``out``.

    The store is published only once complete (``scenario.store.StoreWriter``); its schema
    records how it was made (seed, mix, counts), so the same call reproduces it exactly.
    """
    from gradcurriculum.scenario.store import StoreWriter  # torch-importing; only needed here

    shares = normalise_mix(DEFAULT_MIX if mix is None else mix)
    made = {"source": SOURCE, "seed": int(seed), "train": int(train), "val": int(val), "mix": shares}
    writer = StoreWriter(out, overwrite=overwrite)
    try:
        for split, num in (("train", train), ("val", val)):
            for sample, meta in generate(num, seed, split, shares, workers, progress):
                writer.add(sample, meta)
    except BaseException:
        writer.abort()  # nothing half-written is left where the store should be
        raise
    return writer.close(extra_schema={"synthetic": made})
