"""The embedded traffic source: city traffic from Eclipse SUMO (``gradcurriculum.sim.sumo``).

- ``sumo.networks``: the shipped street networks and the user's ``.net.xml`` (lanes, connectors, lights,
  crosswalks);
- ``sumo.demand``: vehicles of several classes and pedestrians, drawn per simulation;
- ``sumo.events``: scripted cut-ins and hard brakes, the long tail SUMO's own models rarely give;
- ``sumo.simulate``: one libsumo run, recorded at 10 Hz;
- ``sumo.windows``: scenario windows cut from a recording, any car as ego;
- ``sumo.source``: the dataset source (``data synth``), deterministic over workers.

Its statistics match recorded urban driving (README, "realism").
"""

ENGINES = ("sumo",)  # what ``data synth --engine`` takes
DEFAULT_ENGINE = "sumo"
