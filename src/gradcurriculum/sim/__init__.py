"""The embedded traffic simulator: road networks, agent models, the expert ego, scenario families.

    from gradcurriculum.sim.families import FAMILIES
    from gradcurriculum.sim.world import simulate
    rollout = simulate(FAMILIES["cut_in"].build(np.random.default_rng(0)))
    rollout.scene  # a global-frame scenario.features.WorldScene

- ``geometry``: straights, arcs, Hermite connectors;
- ``roads``: lane graph, routes, signal plans, conflict zones, compiled lookup tables;
- ``maps``: the synthetic networks (straight/curved roads, four-way, T, merge, pickup bay);
- ``agents``: IDM/ACC car following, gap acceptance, zipper merges, MOBIL, pedestrians,
  cyclists, parked cars, sizes and kinematic limits;
- ``expert``: the ego's expert parameters and its nuPlan-style state (rear axle);
- ``world``: the batched 5 Hz simulation recorded at 10 Hz, and the WorldScene it yields;
- ``families``: nuPlan-like scenario types and the default long-tailed mix.

The dataset source built on it is ``gradcurriculum.sim.source`` (engine ``synthetic``). The default engine
is ``sumo`` (``gradcurriculum.sim.sumo``): city traffic from Eclipse SUMO, whose statistics match recorded
urban driving (README, "realism"); the family simulator stays selectable.
"""

ENGINES = ("sumo", "synthetic")  # what ``data synth --engine`` and ``demo --engine`` take
DEFAULT_ENGINE = "sumo"
