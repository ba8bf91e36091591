"""The SUMO source: urban windows cut from Eclipse SUMO simulations of signalised street networks.

    for sample, meta in generate(num=1000, seed=0, split="train", workers=2):
        ...  # sample: the contract's arrays; meta: one manifest row (source "sumo")

Each split of a seed is an ordered sequence of simulations, ``sim_plan(seed, split, k)`` for
k = 0, 1, 2, ...: simulation k draws its network (one of the shipped networks, or the user's
``net``), its demand (``sim.sumo.demand.draw_demand``) and SUMO's seed from
``SeedSequence([seed, split_code, k])``; with the shipped networks, consecutive simulations
take consecutive networks of the catalogue from a start drawn per (seed, split), so the
simulations of a split cover different networks. It simulates ``WARMUP_S`` + ``RECORD_S`` seconds and
offers every admissible window (``sim.sumo.windows``): any car as ego, a present every
``PRESENT_EVERY_S``. It keeps ``KEEP_FRACTION`` of them, at most ``windows_per_sim`` (default
``WINDOWS_PER_SIM``) and at most a tenth of the split (``split_cap``: even a small split spans
``MIN_SIMS_PER_SPLIT`` simulations, each of the ten shipped networks once), the first ones of a random
order drawn from the same seed; windows of one simulation share their ``group`` (they overlap in
time), so a split by group never leaks. The split takes the windows of simulation 0, then 1, ...
until ``num``, so the output does not depend on the worker count: the same arguments give the
same bytes with 1 or N workers on the same SUMO version (``schema.json`` records it). Simulations
are planned in rounds from an estimate of their yield; the last ones of a round featurise only about
what is still needed (``LIMIT_SLACK``), which changes nothing kept, since a simulation's windows are a
prefix of its random order.

Scenario types are the rule-based tags of ``scenario.tags`` (the first matching rule). With
``mix`` (type -> share), each simulation fills per-type quotas of its windows (largest
remainder) from its own windows of those types, in its random order; a type a simulation lacks
is made up from the other requested types, and the store's achieved mix is written to its
schema. Windows of types outside the mix are never kept. When the requested types are so rare
that ``MAX_SIMS_PER_1000`` simulations per 1000 windows do not give ``num`` windows, it stops
with an error that says what was found.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gradcurriculum.parallel import ray_session, task_map
from gradcurriculum.scenario.contract import FIELDS, SPLITS
from gradcurriculum.scenario.features import extract_features

SOURCE = "sumo"
WARMUP_S = 10.0  # [s] simulated before recording: the t = 0 population settles into traffic
RECORD_S = 60.0  # [s] recorded; windows are 10 s, so presents span [2, 52] s of it
# (Recording only as long as a simulation's cap needs was tried: 30 s for the demo's 40 windows per simulation
# cut generation by a third, but its windows lie in the first half minute of traffic, which the planner learns
# less well: planADE 4.12 m (0.65 x constant velocity) against 3.69 (0.54 x) from 60 s recordings; demo
# recipe, seed 3407, 800 + 200 windows.)
PRESENT_EVERY_S = 1.0  # [s] between the presents a window may have (traffic lights are polled there)
KEEP_FRACTION = 0.3  # of a simulation's admissible windows, this share is kept (a car's windows overlap)
WINDOWS_PER_SIM = 2000  # ... but at most this many
# ... and at most 1/10 of a split's windows: each shipped network once. Measured (the demo recipe, 3 seeds):
# planADE on 800 windows 3.83 m from 4 simulations, 3.52 from 10; on 4,800 at the same 300 steps 3.81 from 4,
# 3.47 from 10 or 32 (README, "windows per simulation"). Few simulations overfit their networks.
MIN_SIMS_PER_SPLIT = 10
MIX_OVERSAMPLE = 4  # with a mix, featurise and tag up to this many times the kept count to find the types
MAX_SIMS_PER_1000 = 20  # give up (types too rare) after this many simulations per 1000 windows asked for
LIMIT_SLACK = 1.15  # a round's last simulation may give 15 % more than the estimate says is still needed
CANDIDATES_PER_VEHICLE = 50.0  # admissible windows per t = 0 vehicle, for planning (measured 45-55)


def _split_code(split: str) -> int:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    return SPLITS.index(split)


@dataclass(frozen=True)
class SimPlan:
    """Everything that makes simulation ``index`` of (seed, split): enough to re-simulate it."""

    seed: int
    split: str
    index: int
    net_name: str
    net_path: str
    net_sha256: str
    demand: dict
    sumo_seed: int

    @property
    def group(self) -> str:
        return f"sumo_{self.net_name}_{self.seed}_{self.split}_{self.index}"


def network_name(path: Path) -> str:
    name = path.name
    for suffix in (".gz", ".xml", ".net"):
        name = name.removesuffix(suffix)
    return name


def sim_plan(seed: int, split: str, index: int, net: str | Path | None = None) -> SimPlan:
    from gradcurriculum.sim.sumo.demand import draw_demand
    from gradcurriculum.sim.sumo.networks import catalogue, file_sha256, shipped_network

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _split_code(split), int(index)]))
    if net is None:
        # Consecutive simulations take consecutive shipped networks from a start drawn per (seed, split),
        # so a split of k simulations covers k different networks.
        entries = catalogue()
        start = np.random.default_rng(np.random.SeedSequence([int(seed), _split_code(split)])).integers(len(entries))
        entry = entries[int((start + index) % len(entries))]
        path, name, sha = shipped_network(entry["name"]), entry["name"], entry["sha256"]
    else:
        path = Path(net).resolve()
        if not path.is_file():
            raise FileNotFoundError(f"--net {net}: no such file (expected a SUMO .net.xml or .net.xml.gz)")
        name, sha = network_name(path), file_sha256(path)
    demand = draw_demand(rng, WARMUP_S + RECORD_S)
    return SimPlan(int(seed), split, int(index), name, str(path), sha, demand.to_dict(),
                   int(rng.integers(2**31 - 1)))


def window_token(plan: SimPlan, vehicle: str, present_s: float) -> str:
    key = f"gradcurriculum/sumo/{plan.seed}/{plan.split}/{plan.index}/{vehicle}/{present_s:.1f}".encode()
    return hashlib.blake2b(key, digest_size=8).hexdigest()


def _quotas(total: int, mix: dict[str, float]) -> dict[str, int]:
    """Largest-remainder integer split of ``total`` over the mix's shares."""
    names = list(mix)
    raw = np.array([mix[n] for n in names]) * total
    base = np.floor(raw).astype(int)
    order = np.argsort(-(raw - base), kind="stable")
    base[order[:total - base.sum()]] += 1
    return dict(zip(names, base.tolist()))


def _select(types: list[str], quota: int, mix: dict[str, float] | None) -> list[int]:
    """Indices into ``types`` (candidates in random order) of the windows to keep."""
    if mix is None:
        return list(range(min(quota, len(types))))
    want = _quotas(quota, mix)
    chosen, spare = [], []
    for i, t in enumerate(types):
        if t not in want:
            continue
        if want[t] > 0:
            want[t] -= 1
            chosen.append(i)
        else:
            spare.append(i)
    return sorted(chosen + spare[:max(0, quota - len(chosen))])  # short types made up from the others


def simulate_windows(task: tuple[SimPlan, dict | None, int]) -> tuple[dict[str, np.ndarray], list[dict[str, str]]]:
    """Run one planned simulation; its kept windows as one stacked array per contract field (K, ...)
    and their K manifest rows, in order. (A few large arrays cross the process boundary much
    faster than K dicts of small ones.)"""
    from gradcurriculum.scenario.tags import primary_type, tag_batch
    from gradcurriculum.sim.sumo.demand import DemandSpec
    from gradcurriculum.sim.sumo.networks import load_network
    from gradcurriculum.sim.sumo.simulate import STEP_S, simulate
    from gradcurriculum.sim.sumo.windows import window_candidates, window_scene

    plan, mix, cap = task
    road = load_network(plan.net_path)
    every = int(round(PRESENT_EVERY_S / STEP_S))
    rec = simulate(plan.net_path, road, DemandSpec(**plan.demand), WARMUP_S, RECORD_S, tls_every=every,
                   sumo_seed=plan.sumo_seed)
    cand = window_candidates(rec, every, road)
    rng = np.random.default_rng(np.random.SeedSequence([plan.seed, _split_code(plan.split), plan.index, 1]))
    cand = cand[rng.permutation(len(cand))]
    quota = min(cap, int(np.ceil(KEEP_FRACTION * len(cand))))
    cand = cand[:quota * (MIX_OVERSAMPLE if mix else 1)]
    samples = [extract_features(window_scene(rec, road, int(a), int(p))) for a, p in cand]
    batch = {f.name: np.stack([s[f.name] for s in samples]) if samples else np.zeros((0, *f.shape), f.dtype)
             for f in FIELDS}  # (M, ...) per field
    types = [str(t) for t in primary_type(tag_batch(batch))] if samples else []
    chosen = _select(types, quota, mix)
    metas = []
    for i in chosen:
        agent, present = int(cand[i, 0]), int(cand[i, 1])
        vehicle, t_s = str(rec.ids[agent]), float(rec.t[present])
        token = window_token(plan, vehicle, t_s)
        metas.append({
            "scenario_id": f"{plan.net_name}_{token}", "source": SOURCE, "map_name": plan.net_name,
            "scenario_type": types[i], "split": plan.split, "token": token, "group": plan.group,
            "sumo_sim": str(plan.index), "sumo_vehicle": vehicle, "sumo_time_s": f"{t_s:.1f}"})
    return {name: a[chosen] for name, a in batch.items()}, metas


@dataclass
class _Split:
    """Progress of one split while its windows are generated."""

    name: str
    num: int
    cap: int
    max_sims: int
    made: int = 0
    index: int = 0  # next simulation to plan
    yields: list = field(default_factory=list)
    kept: dict = field(default_factory=dict)  # scenario_type -> windows kept

    def check(self, mix) -> None:
        if self.made < self.num and self.index >= self.max_sims:
            have = ", ".join(f"{t}={n}" for t, n in sorted(self.kept.items())) or "none"
            if mix is None:
                raise ValueError(f"sumo {self.name}: {self.index} simulations gave only {self.made} of {self.num} "
                                 "windows; the network is too small or too empty for this many (a --net of a few "
                                 "streets?)")
            raise ValueError(f"sumo {self.name}: {self.index} simulations gave only {self.made} of {self.num} windows "
                             f"of the requested types (kept per type: {have}); the requested types are too rare in "
                             "SUMO traffic: widen --mix (data info shows a store's natural mix)")


def generate_splits(requests: list[tuple[str, int]], seed: int, net: str | Path | None = None,
                    mix: dict[str, float] | None = None, workers: int = 1, backend: str = "local",
                    address: str | None = None, progress: bool = True, plans: list | None = None,
                    windows_per_sim: int = WINDOWS_PER_SIM) -> Iterator[tuple[dict[str, np.ndarray], dict[str, str]]]:
    """Yield the windows ``(sample, meta)`` of each (split, num) request, split after split, in order.

    The simulations of all splits share one task map (a split's last simulations overlap the next
    split's first ones). ``plans``, when given, receives the ``SimPlan`` of every simulation whose
    windows were used.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(windows_per_sim, bool) or not isinstance(windows_per_sim, (int, np.integer)) or windows_per_sim < 1:
        raise ValueError(f"windows_per_sim must be a positive integer, got {windows_per_sim!r}")
    splits = []
    for name, num in requests:
        if isinstance(num, bool) or not isinstance(num, (int, np.integer)) or num < 0:
            raise ValueError(f"num must be a non-negative integer, got {num!r}")
        _split_code(name)
        cap = split_cap(int(num), int(windows_per_sim))
        # Give up after MAX_SIMS_PER_1000 per 1000 windows, or 4 x the simulations the cap alone needs.
        max_sims = max(4 * MIN_SIMS_PER_SPLIT, int(np.ceil(num / 1000 * MAX_SIMS_PER_1000)), 4 * -(-int(num) // cap))
        splits.append(_Split(name, int(num), cap, max_sims))
    if mix is not None:
        mix = normalise_mix(mix)
    bars = {sp.name: tqdm(total=sp.num, disable=not progress, desc=f"sumo {sp.name}", unit="window") for sp in splits}
    # On Ray, one instance for every round (each round's task map reuses it) instead of a start per round.
    with ray_session(address, workers) if backend == "ray" else contextlib.nullcontext():
        try:
            while any(sp.made < sp.num for sp in splits):
                # Plan simulations until their expected yield covers each split's rest; a shortfall adds a round.
                # A split's windows are the first ``num`` of its simulations 0, 1, 2, ... whatever the rounds were.
                tasks = []
                for sp in splits:
                    sp.check(mix)
                    expected = 0.0
                    while sp.made + expected < sp.num and sp.index < sp.max_sims:
                        plan = sim_plan(seed, sp.name, sp.index, net)
                        # The last simulations of a round need not give their whole cap: featurising windows
                        # past the split's end is wasted (a shortfall from an optimistic estimate adds a round).
                        limit = min(sp.cap, int(np.ceil(LIMIT_SLACK * (sp.num - sp.made - expected))))
                        tasks.append((sp, plan, limit))
                        per_sim = float(np.mean(sp.yields)) if sp.yields else expected_yield(plan, sp.cap)
                        # At least one window each: simulations that all gave none so far would otherwise plan
                        # every simulation up to max_sims in this round.
                        expected += max(per_sim, 1.0)
                        sp.index += 1
                with task_map(backend, min(workers, len(tasks)), address) as imap:
                    results = imap(simulate_windows, [(plan, mix, limit) for _sp, plan, limit in tasks])
                    for (sp, plan, limit), (arrays, metas) in zip(tasks, results):
                        if limit >= sp.cap:  # a natural yield (not cut by the limit): an estimate for later rounds
                            sp.yields.append(len(metas))
                        used = metas[:sp.num - sp.made]
                        if used and plans is not None:
                            plans.append(plan)
                        for i, meta in enumerate(used):
                            sample = {name: a[i] for name, a in arrays.items()}
                            sp.kept[meta["scenario_type"]] = sp.kept.get(meta["scenario_type"], 0) + 1
                            yield sample, meta
                            sp.made += 1
                            bars[sp.name].update(1)
        finally:
            for bar in bars.values():
                bar.close()


def generate(num: int, seed: int, split: str, net: str | Path | None = None, mix: dict[str, float] | None = None,
             workers: int = 1, backend: str = "local", address: str | None = None, progress: bool = True,
             plans: list | None = None, windows_per_sim: int = WINDOWS_PER_SIM
             ) -> Iterator[tuple[dict[str, np.ndarray], dict[str, str]]]:
    """Yield ``num`` windows ``(sample, meta)`` of (seed, split) in order; see the module docstring."""
    yield from generate_splits([(split, num)], seed, net, mix, workers, backend, address, progress, plans,
                               windows_per_sim)


def split_cap(num: int, windows_per_sim: int = WINDOWS_PER_SIM) -> int:
    """Windows one simulation of a split of ``num`` may give: ``windows_per_sim``, and 1 / MIN_SIMS_PER_SPLIT."""
    return max(1, min(windows_per_sim, -(-num // MIN_SIMS_PER_SPLIT)))


def expected_yield(plan: SimPlan, cap: int) -> float:
    """Windows simulation ``plan`` should give, from its network's size and demand (for planning only)."""
    from gradcurriculum.sim.sumo.demand import road_extent
    from gradcurriculum.sim.sumo.networks import load_network

    lane_km = road_extent(load_network(plan.net_path))[0]
    vehicles = plan.demand["vehicles_per_lane_km"] * lane_km
    return float(min(cap, KEEP_FRACTION * CANDIDATES_PER_VEHICLE * vehicles))


def parse_mix(text: str) -> dict[str, float]:
    """'cut_in=0.2,following_lane_with_lead=0.8' -> {type: share} as written (``normalise_mix`` checks it)."""
    mix: dict[str, float] = {}
    for item in text.split(","):
        if not item.strip():
            continue
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--mix item {item!r} is not type=share")
        try:
            share = float(value)
        except ValueError:
            raise ValueError(f"--mix share {value!r} of {name.strip()!r} is not a number") from None
        name = name.strip()
        if name in mix:
            raise ValueError(f"--mix: scenario type {name!r} appears twice")
        mix[name] = share
    return mix


def normalise_mix(mix: dict[str, float]) -> dict[str, float]:
    """Check the mix's names against ``scenario.tags.TAGS`` and normalise its shares to 1."""
    from gradcurriculum.scenario.tags import TAGS

    unknown = sorted(set(mix) - set(TAGS))
    if unknown:
        raise ValueError(f"--mix: unknown SUMO scenario types {unknown}; valid: {', '.join(TAGS)}")
    if any(v < 0 for v in mix.values()) or sum(mix.values()) <= 0:
        raise ValueError(f"--mix: shares must be >= 0 and sum to > 0, got {mix}")
    total = float(sum(mix.values()))
    return {k: v / total for k, v in mix.items() if v > 0}


def synthesize_store(out: str | Path, train: int, val: int, seed: int = 0, net: str | Path | None = None,
                     mix: dict[str, float] | None = None, workers: int = 1, overwrite: bool = False,
                     progress: bool = True, backend: str = "local", address: str | None = None,
                     windows_per_sim: int = WINDOWS_PER_SIM) -> Path:
    """Generate ``train`` + ``val`` SUMO windows and publish them as a store at ``out`` (atomically).

    ``schema.json`` gets a ``sumo`` section with everything re-simulation needs: SUMO's version,
    and per simulation used its network (name, path, sha256), demand and seeds.
    """
    from gradcurriculum.scenario.store import StoreWriter
    from gradcurriculum.sim.sumo.simulate import sumo_version

    mix = normalise_mix(mix) if mix is not None else None
    plans: list[SimPlan] = []
    counts: dict[str, int] = {}
    writer = StoreWriter(out, overwrite=overwrite)
    try:
        for sample, meta in generate_splits([("train", train), ("val", val)], seed, net, mix, workers, backend,
                                            address, progress, plans, windows_per_sim):
            writer.add(sample, meta)
            counts[meta["scenario_type"]] = counts.get(meta["scenario_type"], 0) + 1
    except BaseException:
        writer.abort()
        raise
    total = max(sum(counts.values()), 1)
    made = {"source": SOURCE, "seed": int(seed), "train": int(train), "val": int(val), "net": None if net is None
            else str(net), "mix": mix, "achieved_mix": {k: v / total for k, v in sorted(counts.items())},
            "sumo_version": sumo_version(), "warmup_s": WARMUP_S, "record_s": RECORD_S,
            "present_every_s": PRESENT_EVERY_S, "keep_fraction": KEEP_FRACTION, "windows_per_sim": int(windows_per_sim),
            "simulations": [vars(p) | {"group": p.group} for p in plans]}
    return writer.close(extra_schema={"sumo": made})
