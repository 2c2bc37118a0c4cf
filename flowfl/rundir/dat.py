"""The run's `.dat` text files (paper Section IV-B, "Data format", for the first two).

- `trajectories.dat`: rows `robot_id neighbor_id t x y z`, one per point of a sample (t the
  step of that point, x y in metres in the observer's frame fixed at the sample's start, 6
  decimals, z always 0); every sample is followed by one blank line, so samples are separated
  by one blank line. A parsed copy is cached beside it (`TRAJECTORY_CACHE_SUFFIX`).
- `comm_graph.dat`: rows `t robot_id neighbor_id`, every ordered pair in communication range at
  every step (a step with no pair has no row).
- `poses.dat`: rows `t robot_id x y theta`, every robot's ground-truth pose at every step.

Readers raise `RunDirError` naming the file and the first malformed line.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from flowfl.errors import RunDirError
from flowfl.rundir.base import PathArg, TextWriter
from flowfl.wire.messages import Sample, Step

# ---------------------------------------------------------------------------------------------
# trajectories.dat


class TrajectoryWriter(TextWriter):
    """Append samples to a `trajectories.dat`."""

    def write(self, sample: Sample) -> None:
        """Write one sample's rows, then the blank line that ends it (one format call)."""
        xy = np.asarray(sample.xy, dtype=np.float64)
        n = len(xy)
        rows = np.empty((n, 3), dtype=np.float64)
        rows[:, 0] = np.arange(sample.start, sample.start + n)
        rows[:, 1:] = xy
        template = (f"{sample.observer} {sample.neighbour} %d %.6f %.6f 0\n") * n + "\n"
        self._put(template % tuple(rows.ravel().tolist()))


def iter_trajectories(path: PathArg) -> Iterator[Sample]:
    """Yield the samples of a `trajectories.dat` in file order."""
    block: list[tuple[float, float]] = []
    observer = neighbour = start = 0
    with open(path, encoding="ascii", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            fields = line.split()
            if not fields:
                if block:
                    yield Sample(observer, neighbour, start, np.array(block, dtype=np.float64))
                    block = []
                continue
            if len(fields) != 6:
                raise RunDirError(
                    f"expected 6 fields, got {len(fields)}: {line.strip()!r}", path, lineno
                )
            try:
                o, n, t = int(fields[0]), int(fields[1]), int(fields[2])
                x, y = float(fields[3]), float(fields[4])
                float(fields[5])
            except ValueError:
                raise RunDirError(
                    f"not 'robot_id neighbor_id t x y z': {line.strip()!r}", path, lineno
                ) from None
            if block:
                if (o, n) != (observer, neighbour):
                    raise RunDirError(
                        f"robot/neighbour {o} {n} inside the sample of {observer} {neighbour}"
                        " (missing blank line?)",
                        path,
                        lineno,
                    )
                if t != start + len(block):
                    raise RunDirError(f"step {t}, expected {start + len(block)}", path, lineno)
            else:
                observer, neighbour, start = o, n, t
            block.append((x, y))
    if block:
        yield Sample(observer, neighbour, start, np.array(block, dtype=np.float64))


def read_trajectories(path: PathArg) -> list[Sample]:
    """Return every sample of a `trajectories.dat`, in file order.

    A vectorised pass reads a well-formed file; anything it does not accept is read again line
    by line (`iter_trajectories`), which names the first malformed line.
    """
    cached = _read_trajectory_cache(path)
    if cached is not None:
        return cached
    fast = _read_trajectories_fast(path)
    if fast is None:
        return list(iter_trajectories(path))
    _write_trajectory_cache(path, fast)
    return fast


#: Beside a trajectories.dat, a binary copy of what it parsed to (valid while the .dat keeps its
#: size and modification time): a sweep reads the same 50,000-step dataset dozens of times.
TRAJECTORY_CACHE_SUFFIX = ".parsed.npz"


def _cache_path(path: PathArg) -> Path:
    real = Path(path).resolve()
    return real.with_name(real.name + TRAJECTORY_CACHE_SUFFIX)


def _stamp(path: PathArg) -> np.ndarray:
    st = Path(path).resolve().stat()
    return np.array([st.st_size, st.st_mtime_ns], dtype=np.int64)


def _read_trajectory_cache(path: PathArg) -> list[Sample] | None:
    cache = _cache_path(path)
    try:
        with np.load(cache) as z:
            if not np.array_equal(z["stamp"], _stamp(path)):
                return None
            head, xy = z["head"], z["xy"]
    except (OSError, KeyError, ValueError):
        return None
    lengths = head[:, 3]
    if head.ndim != 2 or head.shape[1] != 4 or int(lengths.sum()) != len(xy):
        return None
    parts = np.split(xy, np.cumsum(lengths)[:-1]) if len(head) else []
    return [Sample(int(o), int(n), int(s), x) for (o, n, s, _), x in zip(head.tolist(), parts, strict=True)]


def _write_trajectory_cache(path: PathArg, samples: list[Sample]) -> None:
    """Write the cache if the directory is writable; a failure only costs the next read its speed."""
    cache = _cache_path(path)
    head = np.array([(s.observer, s.neighbour, s.start, len(s.xy)) for s in samples], dtype=np.int64).reshape(-1, 4)
    xy = np.concatenate([np.asarray(s.xy, dtype=np.float64) for s in samples]) if samples else np.zeros((0, 2))
    tmp = cache.with_name(cache.name + f".{os.getpid()}.tmp.npz")
    try:
        np.savez(tmp, stamp=_stamp(path), head=head, xy=xy)
        os.replace(tmp, cache)
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass


def _read_trajectories_fast(path: PathArg) -> list[Sample] | None:
    """Read a well-formed `trajectories.dat` with numpy, or return None to fall back."""
    buf = np.frombuffer(Path(path).read_bytes(), dtype=np.uint8)
    newlines = np.flatnonzero(buf == 10)
    starts = np.concatenate(([0], newlines + 1))
    ends = np.append(newlines, buf.size)
    # A line is filled if it has any byte; a line of only whitespace other than "\n" makes
    # loadtxt's row count disagree below, and the careful reader takes over.
    filled = ends > starts
    if not filled.any():
        return []
    block = np.cumsum(~filled)[filled]  # a new sample after every blank line
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            data = np.loadtxt(path, dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        return None
    if data.shape != (block.size, 6):
        return None
    ids = data[:, :3]
    if not np.array_equal(ids, np.trunc(ids)) or np.abs(ids).max() >= 2**53:
        return None
    o, n, t = (ids[:, i].astype(np.int64) for i in range(3))
    same = block[1:] == block[:-1]
    chained = (o[1:] == o[:-1]) & (n[1:] == n[:-1]) & (t[1:] == t[:-1] + 1)
    if np.any(same & ~chained):
        return None
    first = np.concatenate(([0], np.flatnonzero(~same) + 1))
    xy = np.split(np.ascontiguousarray(data[:, 3:5]), first[1:])
    return [
        Sample(int(o[i]), int(n[i]), int(t[i]), x) for i, x in zip(first.tolist(), xy, strict=True)
    ]


# ---------------------------------------------------------------------------------------------
# comm_graph.dat


class CommGraphWriter(TextWriter):
    """Write the ordered pairs in range at each step to a `comm_graph.dat`.

    Row text " i j" is cached per pair, so a step costs a few numpy calls and one `str.join`.
    """

    def __init__(self, path: PathArg) -> None:
        super().__init__(path)
        self._size = 0
        self._names = np.empty(0, dtype=object)
        """Row text "i j" of the pair (i, j) at index i * _size + j."""

    def write(self, step: Step, pairs: np.ndarray) -> None:
        """Write the rows of one step; `pairs` is (M, 2) of robot ids."""
        links = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if links.shape[0] == 0:
            return
        if links.min() < 0:
            raise ValueError("robot ids must be >= 0")
        top = int(links.max()) + 1
        if top > self._size:
            self._size = max(top, 2 * self._size)
            n = self._size
            self._names = np.array([f"{i} {j}" for i in range(n) for j in range(n)], dtype=object)
        names = self._names.take(links[:, 0] * self._size + links[:, 1]).tolist()
        self._put(f"{step} " + f"\n{step} ".join(names) + "\n")


def _load(path: PathArg, columns: int, kind: type = float) -> np.ndarray:
    """Load a file of numeric rows fast, or raise `RunDirError` at the first malformed line."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "Empty input file"
            data = np.loadtxt(path, dtype=np.int64 if kind is int else np.float64, ndmin=2, comments=None)
    except ValueError:
        _diagnose(path, columns, kind)
        raise RunDirError("malformed file", path) from None
    return _check_shape(path, data, columns)


def _load_ints(path: PathArg, columns: int) -> np.ndarray:
    return _load(path, columns, int)


def _load_floats(path: PathArg, columns: int) -> np.ndarray:
    return _load(path, columns, float)


def _check_shape(path: PathArg, data: np.ndarray, columns: int) -> np.ndarray:
    if data.size == 0:
        return np.empty((0, columns), dtype=data.dtype)
    if data.shape[1] != columns:
        _diagnose(path, columns, float)
        raise RunDirError(f"expected {columns} fields per row", path)
    return data


def _diagnose(path: PathArg, columns: int, kind: type) -> None:
    """Raise `RunDirError` for the first line that does not hold `columns` numbers."""
    with open(path, encoding="ascii", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != columns:
                raise RunDirError(
                    f"expected {columns} fields, got {len(fields)}: {line.strip()!r}", path, lineno
                )
            for i, v in enumerate(fields):
                parse = int if kind is int or i < 2 else float
                try:
                    parse(v)
                except ValueError:
                    raise RunDirError(
                        f"field {i + 1} is not a number: {line.strip()!r}", path, lineno
                    ) from None


def _by_step(data: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Split rows whose column 0 is a step into groups, one per step, steps ascending."""
    if data.shape[0] == 0:
        return np.empty(0, dtype=np.int64), []
    t = data[:, 0].astype(np.int64)
    if np.any(t[1:] < t[:-1]):
        order = np.argsort(t, kind="stable")
        data, t = data[order], t[order]
    cuts = np.flatnonzero(t[1:] != t[:-1]) + 1
    starts = np.concatenate(([0], cuts))
    return t[starts], np.split(data[:, 1:], cuts)


def read_comm_graph(path: PathArg) -> dict[Step, np.ndarray]:
    """Return step -> (M, 2) int64 ordered pairs in range; steps without pairs are absent."""
    steps, groups = _by_step(_load_ints(path, 3))
    return {int(s): np.ascontiguousarray(g) for s, g in zip(steps.tolist(), groups, strict=True)}


# ---------------------------------------------------------------------------------------------
# poses.dat


class PoseWriter(TextWriter):
    """Write every robot's ground-truth pose at each step to a `poses.dat`."""

    def __init__(self, path: PathArg) -> None:
        super().__init__(path)
        self._template = ""
        self._robots = -1

    def write(self, step: Step, poses: np.ndarray) -> None:
        """Write the rows of one step; `poses` is (K, 3) of x, y, theta, robot i in row i."""
        arr = np.asarray(poses, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"poses must have shape (K, 3), got {arr.shape}")
        k = arr.shape[0]
        if k != self._robots:
            self._template = "".join(f"{{t}} {i} %.6f %.6f %.6f\n" for i in range(k))
            self._robots = k
        self._put(self._template.replace("{t}", str(step)) % tuple(arr.ravel().tolist()))


def read_poses(path: PathArg) -> tuple[np.ndarray, np.ndarray]:
    """Return (steps (T,), poses (T, K, 3)); every step must list robots 0..K-1 in order."""
    steps, groups = _by_step(_load_floats(path, 5))
    if not groups:
        return steps, np.empty((0, 0, 3), dtype=np.float64)
    k = groups[0].shape[0]
    ids = np.arange(k, dtype=np.float64)
    for s, g in zip(steps.tolist(), groups, strict=True):
        if g.shape[0] != k or not np.array_equal(g[:, 0], ids):
            raise RunDirError(f"step {s} does not list robots 0..{k - 1} in order", path)
    return steps, np.stack([g[:, 1:] for g in groups])
