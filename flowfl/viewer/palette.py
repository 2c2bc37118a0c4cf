"""The viewer's colours (uint32 RGBA): robots by learning-tier state, the arena, forecasts."""

from __future__ import annotations

from flowfl.learning.scheduling import State


def rgba(r: int, g: int, b: int, a: int = 255) -> int:
    return (r << 24) | (g << 16) | (b << 8) | a


STATE_COLORS = {
    State.IDLE.value: rgba(66, 133, 244),
    State.BARRIER.value: rgba(251, 140, 0),
    State.LEARNING.value: rgba(229, 57, 53),
    State.SHARING.value: rgba(67, 160, 71),
}
UNKNOWN_COLOR = rgba(66, 133, 244)
KILLED_COLOR = rgba(150, 150, 150)
LINK_COLOR = rgba(120, 144, 156, 140)
TRAIL_COLOR = rgba(90, 90, 90, 110)
WALL_COLOR = rgba(40, 40, 40)
BOX_COLOR = rgba(121, 85, 72)
CYLINDER_COLOR = rgba(141, 110, 99)
NEST_COLOR = rgba(255, 213, 79)
LIGHT_COLOR = rgba(255, 235, 59)
FOOD_COLOR = rgba(46, 125, 50)
#: Forecast colours, apart from the state colours of the robots they are drawn over.
OBSERVED_COLOR = rgba(0, 172, 193)
PREDICTED_COLOR = rgba(216, 27, 196)
TRUTH_COLOR = rgba(33, 33, 33)
SINCE_COLOR = rgba(60, 60, 60, 170)
