"""The one colour palette of every figure, scene drawing and animation: Okabe-Ito (colour-blind safe).

Figures, scene plots (``scenario.plot``), closed-loop GIFs (``closedloop.animation``) and the score
analysis figures take their colours from here, so a colour means one thing everywhere (the ego is
``EGO`` in a scene plot and in a GIF alike; a reference planner is a dashed grey line in every figure).
"""

from __future__ import annotations

BLUE, ORANGE, GREEN, VERMILLION = "#0072B2", "#E69F00", "#009E73", "#D55E00"
PURPLE, SKY, YELLOW, BLACK = "#CC79A7", "#56B4E9", "#F0E442", "#000000"
# Method colours in order (the first method gets blue, the next orange, ...).
OKABE_ITO = (BLUE, ORANGE, GREEN, VERMILLION, PURPLE, SKY, YELLOW, BLACK)
# Score tiers low .. top (analysis scatter plots, schedule trajectories): cool to warm.
TIERS = (BLUE, GREEN, ORANGE, VERMILLION)

# Neutral greys: map geometry and reference lines, never a method.
GREY_DARK, GREY, GREY_LIGHT, GREY_PALE = "#333333", "#777777", "#BBBBBB", "#EEEEEE"
# Reference planners: dashed grey lines, each its own dash pattern so coinciding lines stay apart.
BASELINE_STYLES = ((GREY_DARK, (0, (6, 3))), (GREY, (0, (3, 2))), ("#999999", (0, (8, 2, 2, 2))),
                   (GREY_DARK, (0, (1, 2))))  # one per planner.baselines.BASELINES entry

# Scene roles.
EGO = ORANGE  # the ego box and its executed / past path
EGO_FUTURE = VERMILLION  # the ego's logged future or the plan being tracked
EXPERT = BLACK  # the logged expert path (dashed)
AGENT_PAST, AGENT_FUTURE = GREY, BLUE  # agents are blue (vehicles) in the GIFs too
AGENT_KINDS = (BLUE, PURPLE, GREEN)  # contract.AGENT_TYPES order: vehicle, pedestrian, bicycle
COLLISION = VERMILLION
LANE, CROSSWALK, ROUTE = GREY_LIGHT, GREY_PALE, SKY
CROSSWALK_EDGE = "#555555"
# Traffic lights in contract.LIGHT_STATES order: green, yellow, red, unknown.
LIGHTS = (GREEN, ORANGE, VERMILLION, "#C8C8C8")


def method_colours(methods) -> dict[str, str]:
    """{method: colour}, in the order given (cycling through ``OKABE_ITO``)."""
    return {m: OKABE_ITO[i % len(OKABE_ITO)] for i, m in enumerate(methods)}
