"""The learning tier of a robot, for the configured mode (paper Section IV-A).

A `RoundScheduler` (Fig. 3's state machine, `flowfl.learning.scheduling`) over the board of the
mode: the robot's virtual-stigmergy replica in serverless Flow-FL (`flowfl.learning.stigmergy_board`), or
the server at the far end of the infrastructure link in FL (`flowfl.learning.server_board`). The
live robot process and the one-process replay of a recorded run build their tiers here, so both
run the same code.
"""

from __future__ import annotations

import numpy as np

from flowfl.config import Config
from flowfl.learning.attacks import attack_for
from flowfl.learning.entry_checks import run_limits
from flowfl.learning.scheduling import RoundScheduler, Submit, Train
from flowfl.learning.timesplit import test_start
from flowfl.wire.messages import RobotId


def make_board(rid: RobotId, cfg: Config, size: int, initial: np.ndarray | None = None, keyring=None):
    """The board of `cfg.learning.mode` for robot `rid` (`initial`: the common initial weights).

    `keyring` (`flowfl.wire.signing.Keyring`): robot `rid`'s signing keys, which both modes need with
    `[learning] sign_entries` (from the robot's credentials file live; derived in a replay)."""
    lc = cfg.learning
    k = cfg.run.robots
    if lc.sign_entries and (keyring is None or len(keyring.public) != k):
        from flowfl.errors import ConfigError

        raise ConfigError(f"robot {rid}: [learning] sign_entries is on, but its credentials hold no "
                          f"signing keys of this {k}-robot run: copy RUN_DIR/credentials/robot-{rid}.json "
                          "again from the run")
    if lc.mode == "flowfl":
        from flowfl.learning.plugins import aggregation_rule
        from flowfl.learning.stigmergy_board import StigmergyBoard

        limits = run_limits(cfg, size)
        return StigmergyBoard(rid, k, lc.q_f, size, limits, aggregation_rule(lc.aggregate, lc), initial,
                              keyring if lc.sign_entries else None, lc.compress, lc.relay,
                              lc.bundle)
    if lc.mode == "fl":
        from flowfl.learning.server_board import ServerBoard

        return ServerBoard(rid, k, lc.q_f, size, lc.max_weight, keyring if lc.sign_entries else None, lc.compress,
                           run_limits(cfg, size).max_samples)
    raise ValueError(f"no learning tier for mode {lc.mode!r}")


def make_tier(rid: RobotId, cfg: Config, train: Train, submit: Submit, initial: np.ndarray,
              keyring=None) -> RoundScheduler:
    """Robot `rid`'s learning tier: the mode's board under the round scheduler (and, if `rid` is
    one of the `[attack]`'s robots, its `flowfl.learning.attacks.Attack`)."""
    initial = np.asarray(initial, dtype=np.float32)
    board = make_board(rid, cfg, int(initial.size), initial, keyring)
    attack = attack_for(rid, cfg, run_limits(cfg, int(initial.size)).max_samples)
    return RoundScheduler(rid, cfg.learning, board, train, submit, initial,
                          lockstep=cfg.clock.mode == "lockstep",
                          test_start=test_start(cfg.run.steps, cfg.learning.train_fraction), attack=attack)
