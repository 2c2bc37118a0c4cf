"""Wire messages between the world and the robots (typed, frozen; bytes live in `codec`).

One message each way per robot per control step:

- `View`, world -> robot N: the step, the robot's own pose (positioning sensor), the
  neighbours in sensing range in the robot's frame with sensing noise, the controller's
  sensors, and every radio packet the world delivered to this robot at this step.
- `Command`, robot N -> world: the step it answers, its wheel speeds, the radio payloads it
  broadcasts this step, and the training samples its recorder completed this step (the world
  writes them to the run's `trajectories.dat`).

In mode fl the world also relays an infrastructure link between the robots and the FL server
(`View.downlink`, `Command.uplink`, `ServerView`, `ServerCommand`) with a fixed latency, and the
payloads on it are the FL messages `FlReady`, `FlUpdate` (robot -> server), `FlStart`, `FlDone`
(server -> robot).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

RobotId = int
Step = int

#: Number of Khepera IV-like proximity rays, evenly spaced, ray 0 pointing forward.
N_PROXIMITY = 8

#: Zones of the mixed arena (`Sensors.zone`); NO_ZONE in the single-behaviour arenas.
NO_ZONE, ZONE_AVOIDANCE, ZONE_FLOCKING, ZONE_FORAGING = -1, 0, 1, 2


class Neighbour(NamedTuple):
    """A neighbour seen by range-and-bearing: its id and noisy position in the robot's frame.

    A named tuple, as `Packet`: a robot decodes a dozen of them every step."""

    id: RobotId
    x: float
    y: float


@dataclass(frozen=True)
class Sensors:
    """What a controller reads besides its neighbours."""

    proximity: tuple[float, ...] = (0.0,) * N_PROXIMITY
    """Proximity ray readings in [0, 1] (0 nothing in range, 1 touching); ray k at angle 2*pi*k/8."""
    light: tuple[float, float] = (0.0, 0.0)
    """Sum over visible lights of (intensity * unit vector to the light), in the robot's frame."""
    on_nest: bool = False
    """The ground sensor sees the nest area (foraging)."""
    carrying: bool = False
    """The robot carries a food item (the world picks items up and drops them in the nest)."""
    zone: int = NO_ZONE
    """Behaviour zone of the mixed arena the robot is in, or NO_ZONE."""


class Packet(NamedTuple):
    """A radio packet as delivered: who broadcast it, and its opaque payload.

    A named tuple (immutable, compared by value like the frozen messages): a robot's inbox
    holds dozens per step, and a tuple is made several times faster than a frozen dataclass."""

    sender: RobotId
    payload: bytes


class Heard(NamedTuple):
    """One payload of a view's inbox and every robot it came from this step, in arrival order."""

    payload: bytes
    senders: tuple[RobotId, ...]


class Inbox:
    """The radio packets of one view, grouped by identical payload, as the radio delivers them.

    In a flood every neighbour re-broadcasts the same stigmergy entry at the same step: a view
    holds one payload from many senders. A robot reads each payload once (`groups`: one `Heard`
    per distinct payload, in order of first arrival) and counts senders where it must, so the
    packets are never taken apart on the hot path. Iterating gives the `Packet`s one by one in
    arrival order (`packets()`, made on first use); an Inbox equals the tuple of its packets.
    """

    __slots__ = ("groups", "n", "_positions", "_packets")

    def __init__(self, groups: tuple[Heard, ...] = (), positions: tuple[tuple[int, ...], ...] | None = None) -> None:
        """`positions[g]`: where group g's packets stand in arrival order (None: group after group)."""
        self.groups = groups
        self.n = sum(len(h.senders) for h in groups)
        """How many packets (one per sender per payload)."""
        self._positions = positions
        self._packets: tuple[Packet, ...] | None = None

    @classmethod
    def of(cls, packets) -> Inbox:
        """The Inbox of `packets` (in arrival order)."""
        by: dict[bytes, tuple[list[int], list[RobotId]]] = {}
        for i, (sender, payload) in enumerate(packets):
            pos, ids = by.setdefault(payload, ([], []))
            pos.append(i)
            ids.append(sender)
        return cls(tuple(Heard(p, tuple(ids)) for p, (_, ids) in by.items()),
                   tuple(tuple(pos) for pos, _ in by.values()))

    def positions(self) -> tuple[tuple[int, ...], ...]:
        """Each group's positions in arrival order."""
        if self._positions is None:
            out, i = [], 0
            for h in self.groups:
                out.append(tuple(range(i, i + len(h.senders))))
                i += len(h.senders)
            self._positions = tuple(out)
        return self._positions

    def packets(self) -> tuple[Packet, ...]:
        """Every packet, in arrival order."""
        if self._packets is None:
            out: list = [None] * self.n
            for h, pos in zip(self.groups, self.positions(), strict=True):
                for i, s in zip(pos, h.senders, strict=True):
                    out[i] = Packet(s, h.payload)
            self._packets = tuple(out)
        return self._packets

    def nbytes(self) -> int:
        """Payload bytes over all packets (a payload heard from n senders counts n times)."""
        return sum(len(h.payload) * len(h.senders) for h in self.groups)

    def __iter__(self):
        return iter(self.packets())

    def __len__(self) -> int:
        return self.n

    def __bool__(self) -> bool:
        return bool(self.groups)

    def __getitem__(self, i):
        return self.packets()[i]

    def __eq__(self, other: object) -> bool:
        if isinstance(other, Inbox):
            return self.packets() == other.packets()
        if isinstance(other, tuple):
            return self.packets() == other
        return NotImplemented

    def __hash__(self) -> int:
        return hash(self.packets())

    def __repr__(self) -> str:
        return f"Inbox({list(self.packets())!r})"


EMPTY_INBOX = Inbox()



@dataclass(frozen=True)
class View:
    """World -> robot, once per step."""

    step: Step
    robot: RobotId
    pose: tuple[float, float, float]
    """Own pose (x, y, theta) in the arena frame, from the positioning sensor."""
    neighbours: tuple[Neighbour, ...] = ()
    sensors: Sensors = field(default_factory=Sensors)
    inbox: Inbox = EMPTY_INBOX
    """The radio packets delivered at this step (a tuple of `Packet`s given here becomes an Inbox)."""
    stop: bool = False
    """The run is over: the robot flushes what it holds and exits."""
    downlink: tuple[bytes, ...] = ()
    """Payloads from the FL server over the infrastructure link (mode fl), in the server's order."""

    def __post_init__(self) -> None:
        if type(self.inbox) is not Inbox:
            object.__setattr__(self, "inbox", Inbox.of(self.inbox) if self.inbox else EMPTY_INBOX)


#: Points per sample in the paper's datasets (10 s at 10 steps per second).
SAMPLE_LENGTH = 100


@dataclass(frozen=True, eq=False)
class Sample:
    """One training sample: a neighbour's trajectory in the observer's frame fixed at `start`.

    `xy` has shape (length, 2), float64; row k was observed at step `start + k`.
    """

    observer: RobotId
    neighbour: RobotId
    start: Step
    xy: np.ndarray
    origin: tuple[float, float, float] | None = None
    """The observer's pose (x, y, theta; arena frame) at `start`: the frame `xy` is in. Known
    where the sample is recorded (the robot's recorder, so that its viewer can draw forecasts
    in the arena); not sent on the wire nor written to trajectories.dat, hence None in samples
    read back, and not part of a sample's equality."""
    context: np.ndarray | None = None
    """What the observer sensed at the sample's first observed steps (`flowfl.wire.context`: float32,
    (CONTEXT_STEPS, CONTEXT_FEATURES)), or None (not recorded). Travels with the sample to the
    world, which writes it to context.bin; not part of a sample's equality."""

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sample):
            return NotImplemented
        return (
            self.observer == other.observer
            and self.neighbour == other.neighbour
            and self.start == other.start
            and self.xy.shape == other.xy.shape
            and bool(np.array_equal(self.xy, other.xy))
        )

    __hash__ = None  # type: ignore[assignment]


#: Learning-tier roles in a round (rounds.csv `role`).
LEARNER, OBSERVER = "learner", "observer"


@dataclass(frozen=True)
class RoundRecord:
    """One robot's account of one learning round (a row of rounds.csv); -1 / NaN = did not happen."""

    round: int
    robot: RobotId
    role: str
    """LEARNER if the robot marked itself ready in this round, else OBSERVER."""
    step_ready: Step = -1
    step_quorum_seen: Step = -1
    step_shared: Step = -1
    step_done: Step = -1
    """When the robot saw every learner's weights (or gave up waiting) and went back to IDLE."""
    n_samples: int = 0
    val_loss: float = float("nan")
    bytes_sent: int = 0
    bytes_received: int = 0

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RoundRecord):
            return NotImplemented
        a, b = self.__dict__.copy(), other.__dict__.copy()
        la, lb = a.pop("val_loss"), b.pop("val_loss")
        return a == b and (la == lb or (la != la and lb != lb))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Command:
    """Robot -> world, once per step."""

    step: Step
    robot: RobotId
    wheels: tuple[float, float] = (0.0, 0.0)
    """Left and right wheel speeds, m/s."""
    broadcast: tuple[bytes, ...] = ()
    """Radio payloads for every robot in communication range at this step."""
    samples: tuple[Sample, ...] = ()
    rounds: tuple[RoundRecord, ...] = ()
    """Rounds this robot finished accounting for at this step (the world writes rounds.csv)."""
    state: str = ""
    """The robot's learning-tier state after this step (IDLE, BARRIER, ...); "" without learning."""
    uplink: tuple[bytes, ...] = ()
    """Payloads for the FL server over the infrastructure link (mode fl; no range filter)."""


@dataclass(frozen=True, eq=False)
class Frame:
    """World -> viewer feed: what the viewer shows of one step (lossy: frames may be dropped)."""

    step: Step
    poses: np.ndarray
    """(K, 3) ground-truth poses."""
    pairs: np.ndarray
    """(M, 2) ordered pairs in communication range."""
    live: tuple[RobotId, ...]
    states: tuple[str, ...]
    """Learning-tier state per robot ("" unknown)."""
    rounds: tuple[RoundRecord, ...] = ()
    """Round records the world received since the previous frame."""
    geometry: dict | None = None
    """The arena (`Sim.geometry()`), sent now and then (lights and food move)."""


# ---------------------------------------------------------------- Virtual stigmergy entries (radio payloads)


@dataclass(frozen=True)
class Entry:
    """One tuple of the stigmergy: an opaque value, its Lamport timestamp and its writer."""

    value: bytes
    timestamp: int
    writer: RobotId
    sig: bytes = field(default=b"", compare=False)
    """The writer's signature (`flowfl.wire.signing`; b"" unsigned). Not part of an entry's
    identity: replicas compare and merge entries by (value, timestamp, writer) only."""


@dataclass(frozen=True)
class Put:
    """Broadcast an entry: a neighbour adopts it if newer, answers with its own if older."""

    key: str
    value: bytes
    timestamp: int
    writer: RobotId
    sig: bytes = b""
    """The writer's signature of the entry, forwarded unchanged by relays (b"" unsigned)."""

    @property
    def entry(self) -> Entry:
        """Return the entry this message carries."""
        return Entry(self.value, self.timestamp, self.writer, self.sig)


@dataclass(frozen=True)
class Query:
    """Ask neighbours for a key, carrying the asker's entry (`value` None: the asker has none)."""

    key: str
    value: bytes | None = None
    timestamp: int = 0
    writer: RobotId = 0
    sig: bytes = b""
    """The writer's signature of the carried entry (b"": unsigned, or no entry)."""

    @property
    def entry(self) -> Entry | None:
        """Return the entry this message carries, or None."""
        if self.value is None:
            return None
        return Entry(self.value, self.timestamp, self.writer, self.sig)


StigmergyMessage = Put | Query
"""What replicas broadcast to each other (`flowfl.learning.stigmergy`)."""


@dataclass(frozen=True)
class Bundle:
    """Several `Put`s of small entries (barrier marks, drops) in one radio payload, in key order.

    A receiver takes each in as if it had come alone (`flowfl.learning.stigmergy_board`); one
    payload instead of many is what a robot's periodic re-broadcast of its recent ready lists
    costs the radio."""

    puts: tuple[Put, ...]


@dataclass(frozen=True)
class SyncRequest:
    """A rejoining robot asks its neighbours for the newest complete round (the board's "Rejoin").

    No replica stores it: a board that hears one re-broadcasts the ready list, drop entries and
    updates of its newest complete round and the ready list of its open round."""


@dataclass(frozen=True)
class NeighbourList:
    """`[learning] relay = "pruned"`: the robots the sender had in radio range this step, sent beside
    its weights (`flowfl.learning.relay`). It names no sender: receivers key it by the radio's."""

    neighbours: tuple[RobotId, ...]
    """Ascending, no repeats, at least one."""


BoardMessage = Put | Query | Bundle | SyncRequest | NeighbourList
"""What a Flow-FL board broadcasts: stigmergy messages and its own control traffic (`codec.decode_vs`)."""


# ---------------------------------------------------------------- FL with a server (mode fl)


@dataclass(frozen=True)
class Addressed:
    """A payload the FL server sends to one robot over the infrastructure link."""

    dest: RobotId
    payload: bytes


@dataclass(frozen=True)
class ServerView:
    """World -> FL server, once per step: the uplink payloads due at this step, in order."""

    step: Step
    packets: tuple[Packet, ...] = ()
    """(sender robot, payload), stamped by the world from the sender's key."""
    stop: bool = False
    """The run is over: the server writes its files and exits."""


@dataclass(frozen=True)
class ServerCommand:
    """FL server -> world, once per step: the payloads to deliver to robots."""

    step: Step
    packets: tuple[Addressed, ...] = ()
    completed: int = 0
    """Rounds the server has aggregated so far (the world's progress line)."""


@dataclass(frozen=True)
class FlReady:
    """Robot -> server: the robot has its quota of samples and asks to learn (from `round` on)."""

    robot: RobotId
    round: int
    n_samples: int


@dataclass(frozen=True, eq=False)
class FlUpdate:
    """Robot -> server: a learner's result of `round` (flat float32 weights)."""

    robot: RobotId
    round: int
    n_samples: int
    val_loss: float
    weights: np.ndarray
    sig: bytes | None = None
    """`[learning] sign_entries`: the robot's Ed25519 signature (`flowfl.wire.signing`); None: unsigned."""
    packed: list | None = None
    """Sending only: the weights' wire form (`codec.encode_weights`, `[learning] compress`), of which
    `weights` is the decoding; None: float32 as they are. Not compared."""

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FlUpdate):
            return NotImplemented
        same_loss = self.val_loss == other.val_loss or (self.val_loss != self.val_loss and other.val_loss != other.val_loss)
        return ((self.robot, self.round, self.n_samples, self.sig) == (other.robot, other.round, other.n_samples, other.sig)
                and same_loss and self.weights.dtype == other.weights.dtype
                and bool(np.array_equal(self.weights, other.weights)))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class FlStart:
    """Server -> each learner of `round`: the round's learners and its base (global) weights."""

    round: int
    learners: tuple[RobotId, ...]
    weights: np.ndarray

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FlStart):
            return NotImplemented
        return ((self.round, self.learners) == (other.round, other.learners)
                and self.weights.dtype == other.weights.dtype and bool(np.array_equal(self.weights, other.weights)))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class FlDone:
    """Server -> every robot: `round` is aggregated; these were its learners."""

    round: int
    learners: tuple[RobotId, ...]
