"""The sweep's runner: a plan's steps, each as its own `flowfl` command, resumably, several at once.

Each step runs as its own process (a crash or a full disk costs one cell, memory is given back
between cells), writes its output to SWEEP_DIR/logs/<step>.log and leaves its files in the
cell's directory; a step whose files are there (`_fresh`) is skipped, so an interrupted sweep
resumes where it stopped. Steps start in the plan's order as soon as the steps they need
(`Step.after`) are done and the executor has a free slot (`flowfl sweep -j N` on this machine,
`--cluster` on a Dask cluster: `flowfl.experiments.executors`); with one slot that is the plan's
order exactly. With several steps running, a terminal shows them all on one line. A step that
writes neither its log nor its status file for `--stall-minutes` (30 by default) is hung, not
slow: it is killed and counted as failed, and the sweep goes on with the steps that do not need it.

Progress on stderr: the running step's own (a replay's step, rounds, speed and ETA, a
centralized training's epoch and losses, which the step's command publishes to its status file,
`flowfl.experiments.status`; the time it has run for the others), behind the step's number and
name. On a terminal that is one line redrawn in place, fitted to the terminal's width; elsewhere
a line when the step starts, one each tenth of its progress and one when it is done.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from flowfl import log as flog
from flowfl.errors import ExitCode, FlowflError
from flowfl.experiments import status
from flowfl.experiments.executors import Executor, Handle, LocalExecutor
from flowfl.experiments.plan import Plan, Step

#: Default of `Runner.stall_s`: 30 minutes without a line of log or a status (`--stall-minutes`).
STALL_S = 1800.0


def stall_s(minutes: float) -> float | None:
    """`Runner.stall_s` from `--stall-minutes` (None for 0: never); a negative one is refused."""
    if not minutes >= 0:
        raise FlowflError(f"--stall-minutes {minutes}: expected minutes >= 0 (0: never kill a quiet step)")
    return minutes * 60.0 if minutes > 0 else None


class Runner:
    """Run the plan's steps not done yet, `executor.slots` at once, each once the steps it needs
    are done (a step after a failed one is skipped and counted as failed); count what ran."""

    def __init__(self, plan: Plan, stream: TextIO | None = None, poll_s: float | None = None,
                 executor: Executor | None = None, stall_s: float | None = STALL_S) -> None:
        self.plan = plan
        self.stream = stream or sys.stderr
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.poll_s = poll_s if poll_s is not None else 0.5 if self.tty else 2.0
        """Seconds between two looks at the running steps' status files."""
        self.stall_s = stall_s
        """A step that writes neither its log nor its status file for this long is killed as hung
        (`status.quiet_s`) and counted as failed; None: never."""
        self.executor = executor or LocalExecutor(1)
        self.log_dir = plan.out / "logs"
        self.failed: list[str] = []
        self.missing: list[str] = []
        """One line per dataset that is not there to replay (with `--no-record`); its cells are skipped."""
        self.ran = 0
        self.skipped = 0
        self.t0 = time.monotonic()

    def _start(self, step: Step, index: int, total: int) -> _Running:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        stem = step.label.replace("/", "_").replace(" ", "_")
        logfile = self.log_dir / (stem + ".log")
        status_file = self.log_dir / (stem + ".status.json")
        status_file.unlink(missing_ok=True)
        elapsed = time.monotonic() - self.t0
        finished = self.ran + len(self.failed)
        eta = elapsed / finished * (total - index + 1) / self.executor.slots if self.ran else float("nan")
        sweep_eta = f"sweep ETA {eta / 60:.0f} min" if eta == eta else ""
        if not self.tty:
            self.stream.write(f"sweep [{index}/{total}] {step.label}  (elapsed {elapsed / 60:.1f} min"
                              + (f", ETA {eta / 60:.0f} min)" if eta == eta else ")") + "\n")
            self.stream.flush()
        prefix = ("" if self.tty else "sweep ") + f"[{index}/{total}] "  # a terminal's line has no room to spare
        handle = self.executor.start(stem, step.cmd, logfile, status_file)
        return _Running(step, handle, logfile, status_file, time.monotonic(),
                        _Live(self.stream, self.tty, prefix, step.label, sweep_eta), time.time())

    def _hung(self, r: _Running) -> str | None:
        """Why `r` is to be killed as hung, or None if it shows signs of life."""
        if self.stall_s is None:
            return None
        quiet = status.quiet_s([r.logfile, r.status_file], r.started)
        if quiet < self.stall_s:
            return None
        return (f"no output for {_duration(quiet)} (its log and status file unchanged): killed as hung; "
                "running the command again retries it")

    def _finish(self, r: _Running, code: int, hung: str | None = None) -> bool:
        self.ran += 1
        last = status.read(r.status_file)
        r.status_file.unlink(missing_ok=True)
        if hung is not None or code != 0 or not _fresh(r.step.done):
            tail = [hung] if hung is not None else \
                (r.logfile.read_text(errors="replace").strip().splitlines()[-1:] if r.logfile.exists() else []) \
                or [getattr(r.handle, "error", "(no output)")]  # a Dask task says why it failed
            self.failed.append(f"{r.step.label}: exit {code}: {tail[0]} (log: {r.logfile})")
            line = f"sweep: FAILED {r.step.label}: {tail[0]}"
            if self.tty:  # over the live line, which the next look draws again below
                flog.show_status(self.stream, line)
                flog.end_status(self.stream)
            else:
                self.stream.write(line + "\n")
                self.stream.flush()
            return False
        r.live.finish(last, time.monotonic() - r.t)
        return True

    def _show(self, running: list[_Running]) -> None:
        """The running steps' progress: one of them as `_Live` draws it, or, with several on a
        terminal, one line with each one's name and own progress (the oldest first)."""
        now = time.monotonic()
        if len(running) == 1 or not self.tty:
            for r in running:
                r.live.show(status.read(r.status_file), now - r.t)
            return
        width = flog.status_width(self.stream)
        share = max(width // len(running) - 3, 24)
        parts = [(r.live.text(status.read(r.status_file), now - r.t, share), i) for i, r in enumerate(running)]
        flog.show_status(self.stream, flog.fit_fields(parts, width, sep=" | "))

    def run(self) -> int:
        """Run every step not done yet; 1 if one failed or a dataset was missing, else 0."""
        plan = self.plan
        steps = self.steps()
        labels = {s.label for s in steps}
        ok: set[str] = set()
        bad: set[str] = set()
        pending: list[tuple[int, Step]] = []
        for i, s in enumerate(steps, 1):
            if _fresh(s.done):
                self.skipped += 1
                ok.add(s.label)
            else:
                pending.append((i, s))
        running: list[_Running] = []
        try:
            while pending or running:
                for i, s in list(pending):
                    needs = [a for a in s.after if a in labels]
                    if any(a in bad for a in needs):
                        pending.remove((i, s))
                        bad.add(s.label)
                        blocker = next(a for a in needs if a in bad)
                        self.failed.append(f"{s.label}: not run: {blocker} failed")
                    elif len(running) < self.executor.slots and all(a in ok for a in needs):
                        pending.remove((i, s))
                        running.append(self._start(s, i, len(steps)))
                if not running:
                    if pending:  # cannot happen with a plan in order (every step after what it needs)
                        raise FlowflError(f"sweep: {pending[0][1].label} needs steps that are not in the plan before it")
                    continue
                time.sleep(self.poll_s)
                for r in list(running):
                    code = r.handle.poll()
                    hung = self._hung(r) if code is None else None
                    if hung is not None:
                        r.handle.kill()
                        code = r.handle.poll()
                        code = -9 if code is None else code  # a Dask task: cancelled, no exit code
                    if code is not None:
                        running.remove(r)
                        (ok if self._finish(r, code, hung) else bad).add(r.step.label)
                if running:
                    self._show(running)
        except BaseException:  # Ctrl-C (local steps got it too) or anything else: the steps end with us
            for r in running:
                r.handle.kill()
            if self.tty:
                flog.end_status(self.stream)
            raise
        finally:
            self.executor.close()
        self.stream.write(f"sweep: {self.ran} steps run, {self.skipped} already done, {len(self.failed)} failed "
                          f"in {(time.monotonic() - self.t0) / 60:.1f} min; cells under {plan.out}\n")
        for line in self.failed:
            self.stream.write(f"  failed: {line}\n")
        for line in self.missing:
            self.stream.write(f"  skipped: {line}\n")
        return ExitCode.FAILED if self.failed or self.missing else ExitCode.OK

    def steps(self) -> list[Step]:
        """The plan's steps (`Plan.all_steps`); the datasets missing go to `missing`."""
        steps, missing = self.plan.all_steps()
        self.missing[:] = missing
        return steps


@dataclass
class _Running:
    step: Step
    handle: Handle
    logfile: Path
    status_file: Path
    t: float
    live: _Live
    started: float
    """When it started, as a `time.time()` (the clock of the files' times)."""


def _fresh(done: list[Path]) -> bool:
    """A step is done when its files exist; an evaluation also when it is newer than its inputs.

    An evaluation made before the cell's centralized baseline was trained (by hand, or by an
    older sweep) is stale: it lacks the centralized model, so it runs again.
    """
    if not all(d.exists() for d in done):
        return False
    for d in done:
        if d.name == "eval.json":
            cell = d.parent.parent
            inputs = [cell / n for n in ("centralized.json", "replay.json", "final_model.npz")]
            newest = max((i.stat().st_mtime for i in inputs if i.exists()), default=0.0)
            if d.stat().st_mtime < newest:
                return False
    return True


#: The status kinds that count a run's steps: a replay's, and a live run's (`flowfl up`, a recording).
STEPPED = ("replay", "run")
#: Columns kept free for the ETA beside a status line's first field when its head is shortened.
ETA_ROOM = len("  ETA 9999 s")


def step_line(st: status.Status, prefix: str, name: str, width: int | None = None) -> str:
    """The line of `st` after `prefix` and `name` (e.g. "[3/40] ", "avoidance-15/flowfl-q0.2-quota20-paper
    replay"), at most `width` columns (None: all of it).

    A replay's line is drawn by `replay.Progress.format`, what `flowfl replay` shows alone; a
    centralized training's has the fields of `centralized.format_progress` in its ranks (drawn
    here: importing that module would import torch into the sweep's process). On a narrow
    terminal the least important fields go first, then the start of `name` (the end names the
    cell's setting and step), so that the step or epoch and the ETA show.
    """
    if st.kind in STEPPED:
        from flowfl.experiments.replay import Progress

        first = len(f": step {st.total}/{st.total}")
        return Progress.format(st.done, st.total, st.rounds if st.kind == "run" else st.rounds or 0, st.elapsed_s,
                               label=head(prefix, name, None if width is None else width - first - ETA_ROOM),
                               width=width)
    done = max(st.done, 1)
    fields: list[flog.Field] = [(f"{st.done}/{st.total}", 0)]
    if st.kind == "centralized":
        eta = st.elapsed_s / done * (st.total - st.done)
        fields = [(f"epoch {st.done}/{st.total}", 0), (_loss("train", st.train_loss), 3),
                  (_loss("val", st.val_loss), 2), (f"{st.elapsed_s:.0f} s", 4), (f"ETA {eta:.0f} s", 1)]
    text = head(prefix, name, None if width is None else width - 2 - len(fields[0][0]) - ETA_ROOM)
    return flog.fit_fields([(text, 0), *((t, rank + 1) for t, rank in fields)], width)


def _loss(name: str, value: float | None) -> str:
    return "" if value is None else f"{name} {value:.5f}"


def head(prefix: str, name: str, width: int | None) -> str:
    """`prefix + name`, the start of `name` cut to "..." so that it takes at most `width` columns
    (but never less than the prefix and 12 columns of the name)."""
    if width is None or len(prefix) + len(name) <= width:
        return prefix + name
    keep = max(width - len(prefix) - 3, 12)
    return prefix + "..." + name[-keep:] if keep < len(name) else prefix + name


#: Off a terminal, a step that tells nothing of its progress gets a "running" line this often (s).
PLAIN_EVERY_S = 600.0


class _Live:
    """The progress of one running step: in place on a terminal, a line per tenth elsewhere."""

    def __init__(self, stream: TextIO, tty: bool, prefix: str, what: str, sweep_eta: str) -> None:
        self.stream = stream
        self.tty = tty
        self.prefix = prefix
        self.what = what
        self.sweep_eta = sweep_eta
        self._decile = 0
        self._plain_at = PLAIN_EVERY_S

    def text(self, st: status.Status | None, running_s: float, width: int | None) -> str:
        if st is not None:
            return step_line(st, self.prefix, self.what, width)
        running = f"running {_duration(running_s)}"
        return flog.fit_fields([(head(self.prefix, self.what, None if width is None else
                                             width - 2 - len(running)), 0), (running, 1), (self.sweep_eta, 2)], width)

    def show(self, st: status.Status | None, running_s: float) -> None:
        if self.tty:
            flog.show_status(self.stream, self.text(st, running_s, flog.status_width(self.stream)))
            return
        decile = 10 * st.done // max(st.total, 1) if st is not None else 0
        if decile > self._decile or st is None and running_s >= self._plain_at:
            self._decile = decile
            self._plain_at = running_s + PLAIN_EVERY_S
            self.stream.write(self.text(st, running_s, None) + "\n")
            self.stream.flush()

    def finish(self, st: status.Status | None, running_s: float) -> None:
        """Replace the live line by one that stays: the step is done, in how long, and its last status."""
        last = ""
        if st is not None:
            last = f"step {st.done}/{st.total}" if st.kind in STEPPED else f"epoch {st.done}/{st.total}" \
                if st.kind == "centralized" else f"{st.done}/{st.total}"
            if st.rounds is not None:
                last += f", {st.rounds} rounds"
        done = f": done in {_duration(running_s)}"
        if self.tty:
            width = flog.status_width(self.stream)
            tail = f"  ({last})" if last else ""
            fields = [(head(self.prefix, self.what, width - len(done) - len(tail)) + done, 0),
                      (tail.strip(), 1)]
            flog.show_status(self.stream, flog.fit_fields(fields, width))
            flog.end_status(self.stream)
        else:
            self.stream.write(flog.fit_fields([(self.prefix + self.what + done, 0), (f"({last})" if last else "", 1)])
                              + "\n")
            self.stream.flush()

    def end(self) -> None:
        if self.tty:
            flog.end_status(self.stream)


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min"
