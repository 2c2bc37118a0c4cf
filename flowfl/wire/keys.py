"""Every Zenoh key expression of a run, built in one place.

Layout, for a run named R (access control later grants robot N exactly `flowfl/R/robot/N/**`
for put/liveliness and its own `down` for subscribe):

    flowfl/R/robot/N/down     world -> robot N: View, once per step
    flowfl/R/robot/N/up       robot N -> world: Command, once per step
    flowfl/R/robot/N/alive    liveliness token of robot N's process
    flowfl/R/world/alive      liveliness token of the world process
    flowfl/R/server/down      world -> FL server: ServerView, once per step (mode fl)
    flowfl/R/server/up        FL server -> world: ServerCommand, once per step
    flowfl/R/server/alive     liveliness token of the FL server process
    flowfl/R/world/status     world progress (step, sim time, speed, live robots), ~2 Hz
    flowfl/R/world/frame      what the viewer shows of a step (poses, links, states, rounds); DROP
    flowfl/R/config           queryable: the resolved run configuration (TOML text)
"""

from __future__ import annotations

import re

from flowfl.wire.messages import RobotId

ROOT = "flowfl"
_RUN_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_run_name(name: str) -> str:
    """Return `name` if it is a valid run name (one key chunk), else raise ValueError."""
    if not _RUN_NAME.match(name):
        raise ValueError(f"run name {name!r}: use 1-64 letters, digits, '-' or '_'")
    return name


def robot(run: str, rid: RobotId) -> str:
    return f"{ROOT}/{run}/robot/{rid}"


def down(run: str, rid: RobotId) -> str:
    return f"{robot(run, rid)}/down"


def up(run: str, rid: RobotId) -> str:
    return f"{robot(run, rid)}/up"


def robot_alive(run: str, rid: RobotId) -> str:
    return f"{robot(run, rid)}/alive"


def all_up(run: str) -> str:
    return f"{ROOT}/{run}/robot/*/up"


def all_down(run: str) -> str:
    return f"{ROOT}/{run}/robot/*/down"


def all_robot_alive(run: str) -> str:
    return f"{ROOT}/{run}/robot/*/alive"


def world_alive(run: str) -> str:
    return f"{ROOT}/{run}/world/alive"


def server(run: str) -> str:
    return f"{ROOT}/{run}/server"


def server_down(run: str) -> str:
    return f"{server(run)}/down"


def server_up(run: str) -> str:
    return f"{server(run)}/up"


def server_alive(run: str) -> str:
    return f"{server(run)}/alive"


def world_status(run: str) -> str:
    return f"{ROOT}/{run}/world/status"


def world_frame(run: str) -> str:
    return f"{ROOT}/{run}/world/frame"


def config(run: str) -> str:
    return f"{ROOT}/{run}/config"


def any_config() -> str:
    return f"{ROOT}/*/config"


def run_of(key: str) -> str:
    """The run name in a key of this layout."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"not a flowfl key: {key!r}")
    return parts[1]


def robot_of(key: str) -> RobotId:
    """The robot id in a `flowfl/R/robot/N/...` key; ValueError if there is none."""
    parts = key.split("/")
    if len(parts) < 5 or parts[0] != ROOT or parts[2] != "robot":
        raise ValueError(f"not a robot key: {key!r}")
    return int(parts[3])
