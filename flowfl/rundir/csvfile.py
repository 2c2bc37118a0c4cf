"""`rounds.csv`: one row per robot per learning round it took part in or saw (`RoundRecord`).

Columns `round,robot_id,role,step_ready,step_quorum_seen,step_shared,step_done,n_samples,
val_loss,bytes_sent,bytes_received`; -1 for a step that did not happen, empty val_loss for none.
"""

from __future__ import annotations

import math

from flowfl.errors import RunDirError
from flowfl.rundir.base import PathArg, TextWriter
from flowfl.wire.messages import RoundRecord

ROUND_COLUMNS = ("round", "robot_id", "role", "step_ready", "step_quorum_seen", "step_shared",
                 "step_done", "n_samples", "val_loss", "bytes_sent", "bytes_received")


class RoundsWriter(TextWriter):
    """Write round records to a `rounds.csv`, header first."""

    def __init__(self, path: PathArg) -> None:
        super().__init__(path)
        self._put(",".join(ROUND_COLUMNS) + "\n")

    def write(self, r: RoundRecord) -> None:
        loss = "" if math.isnan(r.val_loss) else repr(float(r.val_loss))
        self._put(f"{r.round},{r.robot},{r.role},{r.step_ready},{r.step_quorum_seen},{r.step_shared},"
                  f"{r.step_done},{r.n_samples},{loss},{r.bytes_sent},{r.bytes_received}\n")


def read_rounds(path: PathArg) -> list[RoundRecord]:
    """Read a `rounds.csv`; RunDirError names the line of a malformed row."""
    out = []
    with open(path, encoding="ascii") as f:
        header = f.readline().strip()
        if header != ",".join(ROUND_COLUMNS):
            raise RunDirError(f"header is {header!r}, expected {','.join(ROUND_COLUMNS)!r}", path, 1)
        for n, line in enumerate(f, start=2):
            if not line.strip():
                continue
            cells = line.rstrip("\n").split(",")
            try:
                if len(cells) != len(ROUND_COLUMNS):
                    raise ValueError(f"{len(cells)} cells")
                ints = [int(cells[i]) for i in (0, 1, 3, 4, 5, 6, 7, 9, 10)]
                loss = float(cells[8]) if cells[8] else float("nan")
            except ValueError as exc:
                raise RunDirError(f"malformed row ({exc})", path, n) from None
            out.append(RoundRecord(ints[0], ints[1], cells[2], *ints[2:7], loss, ints[7], ints[8]))
    return out
