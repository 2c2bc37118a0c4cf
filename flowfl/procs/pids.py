"""Processes by pid: whether one is alive (a zombie is not), and a signal that may find it gone."""

from __future__ import annotations

import os


def pid_alive(pid: int) -> bool:
    """Whether process `pid` runs (or is another user's); a zombie child of the template is gone."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie child of the template counts as gone.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def signal_pid(pid: int, sig: int) -> None:
    """Send `sig` to `pid`; one that has exited already is no error."""
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass
