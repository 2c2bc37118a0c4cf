"""The viewer's default layout (a Rerun blueprint): the arena, the panels, the forecasts."""

from __future__ import annotations

import rerun.blueprint as rrb

from flowfl.viewer.entities import entities
from flowfl.viewer.stream import STEP


def blueprint(size: float | None = None, k: int | None = None, forecasters: int | None = None) -> rrb.Blueprint:
    """The default layout: the arena | barrier panel, states, losses | forecasts, transitions.

    `size`: the arena side (m), to frame the arena view; `k`: the number of robots, to list
    each robot's series (view contents only take a trailing `/**` wildcard); `forecasters`: the
    robots 0..N-1 that forecast, one tab each for their forecasts in their own frame (None: one
    view of every observer's).
    """
    bounds = None
    if size:
        h = size / 2 + 0.2
        bounds = rrb.VisualBounds2D(x_range=[-h, h], y_range=[-h, h])

    def per_robot(name: str) -> list[str]:
        if k is None:
            return [f"+ /{entities.ROBOT_ROOT}/**"]
        return [f"+ /{getattr(entities, name)(r)}" for r in range(k)]

    arena = rrb.Spatial2DView(name="arena", origin="/", contents=[f"+ /{entities.ARENA}/**"],
                              visual_bounds=bounds)
    barrier = rrb.TimeSeriesView(name="barrier: samples/quota, ready seen/quorum", origin="/",
                                 contents=per_robot("barrier"))
    states = rrb.TimeSeriesView(name="state (0 idle 1 barrier 2 learning 3 sharing), round", origin="/",
                                contents=per_robot("state") + (per_robot("round") if k is not None else []))
    loss = rrb.TimeSeriesView(name="validation loss per robot, federated loss", origin="/",
                              contents=(per_robot("val_loss") if k is not None else
                                        [f"+ /{entities.ROBOT_ROOT}/**"]) + ["+ /federated/**"])
    if forecasters is None:
        forecast = rrb.Spatial2DView(name="forecasts (observer frame)", origin="/",
                                     contents=[f"+ /{entities.PREDICTIONS}/**"])
    else:
        # origin "/" so that the y-up flip logged at /predictions applies.
        forecast = rrb.Tabs(*[rrb.Spatial2DView(name=f"robot {r}'s frame", origin="/",
                                                contents=[f"+ /{entities.observer_frame(r)}/**"])
                              for r in range(max(1, forecasters))])
    events = rrb.TextLogView(name="transitions", origin="/", contents=[f"+ /{entities.ROBOT_ROOT}/**"])
    return rrb.Blueprint(
        rrb.Horizontal(
            arena,
            rrb.Vertical(barrier, states, loss),
            rrb.Vertical(forecast, events),
            column_shares=[3, 2, 1.5],
        ),
        rrb.TimePanel(timeline=STEP, state="collapsed"),  # the play bar only: the views get the height
        collapse_panels=True,
    )
