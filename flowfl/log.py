"""The `flowfl` logger, and the counter of dropped input every receiving loop keeps.

Each process calls `setup(role)` once; records then read `12:00:01.234 robot-3 WARNING ...`.
Library code only calls `logging.getLogger("flowfl")` (or a child); it never prints.
"""

from __future__ import annotations

import logging
import sys
from collections import Counter

LOGGER = "flowfl"
log = logging.getLogger(LOGGER)


def setup(role: str, level: str | int = "INFO", stream=None) -> logging.Logger:
    """Configure the flowfl logger for this process, tagging every record with `role`."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(
        logging.Formatter(f"%(asctime)s.%(msecs)03d {role} %(levelname)s %(message)s", "%H:%M:%S")
    )
    root = logging.getLogger(LOGGER)
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False
    return root


class Drops:
    """Counts input dropped per reason; logs the first of each reason, then every 100th."""

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self.counts: Counter[str] = Counter()
        self._log = logger or log

    def drop(self, reason: str, detail: str = "") -> None:
        self.counts[reason] += 1
        n = self.counts[reason]
        if n == 1 or n % 100 == 0:
            self._log.warning(
                "dropped %s (%d so far)%s", reason, n, f": {detail}" if detail else ""
            )

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))
