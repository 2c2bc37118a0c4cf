"""The live line of `flowfl up`: step, simulated time, speed, live robots, samples, rounds, ETA."""

from __future__ import annotations

import sys
import time

from flowfl import log as flog


class Progress:
    """The live line: step, simulated time, speed, live robots, samples, rounds, ETA.

    On a terminal it is rewritten in place and fitted to the terminal's width (`format`); elsewhere
    a whole line is written every 10 s.
    """

    def __init__(self, stream=None) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.last: dict = {}
        self._last_plain = 0.0

    def update(self, st: dict) -> None:
        self.last = st
        if self.tty:
            flog.show_status(self.stream, self.format(st, flog.status_width(self.stream)))
        elif time.monotonic() - self._last_plain > 10 or st.get("final"):
            self._last_plain = time.monotonic()
            self.stream.write(self.format(st) + "\n")
            self.stream.flush()

    @staticmethod
    def fields(st: dict) -> list[flog.Field]:
        """The line's fields in their order, ranked: a narrow terminal drops the sim time first,
        then the speed, the samples, the rounds, the robots and the ETA; the step stays."""
        step, steps, rate = st.get("step", 0), st.get("steps", 0), st.get("steps_per_s", 0.0)
        eta = (steps - step) / rate if rate > 0 else float("nan")
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if eta == eta else "--:--:--"
        robots = f"robots {st.get('live', 0)}/{st.get('k', 0)}" + (
            f" ({st['suspended']} suspended)" if st.get("suspended") else "")
        return [(f"step {step}/{steps}", 0), (f"sim {st.get('sim_time', 0.0):.1f} s", 7),
                (f"{rate / 10:.1f}x real time", 5), (f"({rate:.0f} steps/s)", 6), (robots, 2),
                (f"samples {st.get('samples', 0)}", 4),
                (f"rounds {st['rounds']}" if "rounds" in st else "", 3), (f"ETA {eta_s}", 1)]

    @staticmethod
    def format(st: dict, width: int | None = None) -> str:
        """The line of status `st`, at most `width` columns (None: all of it)."""
        return flog.fit_fields(Progress.fields(st), width)

    def close(self) -> None:
        if self.tty:
            flog.end_status(self.stream)

