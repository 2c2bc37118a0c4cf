"""The viewer of `flowfl up`: the run's Rerun server (or the user's viewer, mode connect), which
every process of the run logs into, as one recording; and its stop at the run's end."""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from flowfl.config import Config

if TYPE_CHECKING:
    from flowfl.viewer.serve import Viewer

log = logging.getLogger("flowfl.launch")


def start(cfg: Config, out: Path) -> Viewer | None:
    """Start the run's Rerun server (or, mode connect, find the user's viewer) and say where to see
    it; every process logs into one recording on it. A connect URL where nothing answers: one
    warning, no viewer (None; `[viewer] grpc_url` stays empty, so no process logs)."""
    from flowfl.viewer import serve as viewer

    v = cfg.viewer
    if v.mode == "connect":
        found = viewer.connect(out, v.connect_url)
        if found is None:
            return None
    else:
        found = viewer.start_server(out, v.mode, grpc_port=v.grpc_port or None,
                                    web_port=v.web_port or None, bind=v.bind, save_path=save_path(cfg))
    if found.url:
        log.info("viewer: open %s", found.url)
    elif found.rrd_path is not None:
        log.info("viewer: recording to %s (open it later with: flowfl view %s)",
                 found.rrd_path, view_target(found, out))
    return found


def save_path(cfg: Config) -> Path | None:
    """Where mode save writes the recording when [viewer] save_path names a file (absolute)."""
    v = cfg.viewer
    return Path(v.save_path).resolve() if v.mode == "save" and v.save_path else None


def recording_config(cfg: Config, viewer: Viewer) -> Config:
    """`cfg` with the [viewer] grpc_url of `viewer` and a new recording_id (and, mode save, the
    absolute save_path)."""
    from flowfl.viewer import serve

    save = save_path(cfg)
    if save is not None:  # run.toml names the file wherever `flowfl up` ran
        cfg = cfg.replace("viewer", save_path=str(save))
    return cfg.replace("viewer", grpc_url=viewer.grpc_url, recording_id=serve.new_recording_id())


def close(viewer: Viewer | None, out: Path, stop: threading.Event, keep: bool) -> None:
    """Stop the viewer; with `keep` (web mode, a terminal) serve on until Ctrl-C first."""
    if viewer is None:
        return
    if keep and viewer.url and not stop.is_set():
        log.info("run over; the viewer stays up at %s until Ctrl-C", viewer.url)
        while not stop.wait(0.5) and viewer.alive():
            pass
    viewer.close()
    if viewer.rrd_path is not None and viewer.mode == "save":
        log.info("recording saved: %s (open it with: flowfl view %s)", viewer.rrd_path,
                 view_target(viewer, out))


def view_target(viewer: Viewer | None, out: Path) -> Path:
    """What `flowfl view` opens the recording of the run in `out` from: the run directory, or the .rrd saved elsewhere."""
    from flowfl.viewer import serve

    rrd = viewer.rrd_path if viewer is not None else None
    return out if rrd is None or rrd == out / serve.RRD else rrd
