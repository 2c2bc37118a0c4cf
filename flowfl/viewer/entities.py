"""Every Rerun entity path of a run, built in one place (`entities`)."""

from __future__ import annotations

from flowfl.wire.messages import RobotId


class entities:
    """Every Rerun entity path of a run, built in one place."""

    ARENA = "arena"
    WALLS = "arena/walls"
    BOXES = "arena/boxes"
    CYLINDERS = "arena/cylinders"
    NEST = "arena/nest"
    ZONES = "arena/zones"
    LIGHTS = "arena/lights"
    FOOD = "arena/food"
    ROBOTS = "arena/robots"
    KILLED = "arena/killed"
    TRAILS = "arena/trails"
    LINKS = "arena/links"
    FORECASTS = "arena/forecasts"
    ROBOT_ROOT = "robots"
    PREDICTIONS = "predictions"
    FEDERATED_LOSS = "federated/loss"

    @staticmethod
    def robot(r: RobotId) -> str:
        return f"robots/{r}"

    @staticmethod
    def barrier(r: RobotId) -> str:
        """samples, quota, ready-list size, quorum (one Scalars, four series)."""
        return f"robots/{r}/barrier"

    @staticmethod
    def round(r: RobotId) -> str:
        return f"robots/{r}/round"

    @staticmethod
    def state(r: RobotId) -> str:
        """The learning-tier state as a code (`STATE_CODES`)."""
        return f"robots/{r}/state"

    @staticmethod
    def events(r: RobotId) -> str:
        """State transitions as text."""
        return f"robots/{r}/events"

    @staticmethod
    def refused(r: RobotId) -> str:
        """Counters under faults: entries refused, learners dropped, rejoins (one Scalars, three series)."""
        return f"robots/{r}/refused"

    @staticmethod
    def suspected_by(r: RobotId, observer: RobotId) -> str:
        """1 while robot `observer` suspects robot `r` (`flowfl.learning.reputation`), else 0."""
        return f"robots/{r}/suspected_by/{observer}"

    @staticmethod
    def val_loss(r: RobotId) -> str:
        return f"robots/{r}/val_loss"

    @staticmethod
    def prediction(observer: RobotId, neighbour: RobotId) -> str:
        return f"predictions/{observer}/{neighbour}"

    @staticmethod
    def observed(observer: RobotId, neighbour: RobotId) -> str:
        return f"predictions/{observer}/{neighbour}/observed"

    @staticmethod
    def predicted(observer: RobotId, neighbour: RobotId) -> str:
        return f"predictions/{observer}/{neighbour}/predicted"

    @staticmethod
    def truth(observer: RobotId, neighbour: RobotId) -> str:
        return f"predictions/{observer}/{neighbour}/truth"

    @staticmethod
    def observer_frame(observer: RobotId) -> str:
        """Every forecast of `observer` in its own frame."""
        return f"predictions/{observer}"

    @staticmethod
    def arena_forecast(observer: RobotId, neighbour: RobotId, part: str) -> str:
        """`observer`'s forecast of `neighbour` in the arena; `part` is one of `FORECAST_PARTS`."""
        return f"arena/forecasts/{observer}/{neighbour}/{part}"


#: The entities of a forecast drawn in the arena: its paths (observed, truth, since, predicted) and
#: its points (where the observed path starts, labelled, and where the two futures end).
FORECAST_PARTS = ("paths", "points")
