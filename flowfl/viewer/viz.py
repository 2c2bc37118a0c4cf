"""Visualization adapter: what a run shows in Rerun, one module per part.

    flowfl.viewer.stream      timelines ("step", "round"), Arrow arrays, `Batch`, `put`
    flowfl.viewer.entities    every entity path (`entities`)
    flowfl.viewer.palette     the colours
    flowfl.viewer.arena       the arena and each step's swarm (robots, links, trails)
    flowfl.viewer.panels      the barrier and learning panels, the losses
    flowfl.viewer.forecasts   forecasts, in the arena and in the observer's frame
    flowfl.viewer.layout      the default blueprint

The algorithms never import these. This module re-exports the names the end-to-end tests take
from it.
"""

from __future__ import annotations

from flowfl.viewer.entities import entities
from flowfl.viewer.layout import blueprint
from flowfl.viewer.palette import OBSERVED_COLOR, PREDICTED_COLOR, STATE_COLORS
from flowfl.viewer.stream import ROUND, STEP

__all__ = ["OBSERVED_COLOR", "PREDICTED_COLOR", "ROUND", "STATE_COLORS", "STEP", "blueprint", "entities"]
