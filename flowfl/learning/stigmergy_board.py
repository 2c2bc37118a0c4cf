"""The Flow-FL board: rounds' shared state in one robot's virtual-stigmergy replica (Section IV-A).

The ready list of round r is the set of barrier keys `barrier/{r}/{robot}` the replica holds
(Algorithm 1); learners share `weights/{r}/{robot}` (weights, sample count, validation loss).
A round has started here when the replica holds quorum = round(q_F * K) ready robots. Every entry
is checked before it is merged (`flowfl.learning.entry_checks`): a refused one is never stored, averaged
or re-broadcast.

Membership (learning under faults). A learner may die, freeze or be cut off. The rule:

- Round r is *complete* in a replica when every robot of its ready list has an update of r in the
  replica or is named in a drop entry of r (`drop/{r}/{w}`: the learners robot w gave up on).
- A robot that has waited `member_timeout_steps` since it saw round r's quorum writes its own drop
  entry naming the learners still missing (`give_up`), which completes the round here and, as the
  entry floods, everywhere. The timeout is short (a few epochs plus the hop diameter), not the
  600-step share timeout; a dead learner costs each of its rounds one timeout, and it has at most
  one ready mark ahead (a robot marks only the round after the current one), so a dead robot's
  mark weighs on at most one later round, once.
- The model of round r is the aggregate (the run's rule, FedAvg by default) of exactly the valid
  updates of r the replica holds, with a positive sample count, recomputed whenever one more
  arrives (a late update of a dropped learner included); it never depends on when or in which
  order entries arrived. The rule's base model of round r is the model of round r - 1 as the
  replica holds it (the initial weights for round 1; a round without a model passes its own base
  on), so a change to it is carried to the later rounds; None for the first round a rejoining
  replica holds the updates of (it lacks the one before).
- A robot's final model is the model of its newest complete round.

Why replicas agree: completion and the model of a round are functions of the replica's contents
only (ready marks, updates, drop entries), every entry is accepted or refused by the same rule
everywhere, and the contents are a CRDT whose replicas converge once the radio has delivered
(repair below); so robots that completed the same rounds hold the same final model, bit for bit
(FedAvg sums in a canonical order). A robot that wrote a drop and one that still got the late
update agree as soon as the update reaches the first (it keeps asking for the weights of every
learner of its recent rounds, dropped ones included).

Signed entries (`[learning] sign_entries`): every entry this board writes is signed with the
robot's key and every entry it receives is checked against its writer's public key before it is
merged (`flowfl.learning.entry_checks`, `flowfl.wire.signing`); relays forward entries with the
signature they came with. So a robot can drop learners only by a drop entry under its own key,
signed by itself. What a signed but lying drop (naming live learners) can still do, and no more:
it ends the wait for those learners early, everywhere, so the round completes without their
updates and robots move on (the next round's learners train from that model). It never removes
an update: the model of a round is the aggregate of every valid update the replica holds, so a
dropped learner's update, which it shares anyway, is counted as soon as it arrives, and every
later round's model is recomputed from it. A robot has one drop entry per round (under its own
key), and naming a robot that is not a learner of that round changes nothing; `drops_contradicted`
in the summary counts, per writer, the learners its drops named whose update arrived anyway.

Anti-entropy (robots move, so a flood can miss a robot that was out of range): on meeting a new
neighbour a robot re-broadcasts the ready list of the open round, and every `ANNOUNCE_PERIOD`
steps the ready lists and drop entries of the last `RECENT_ROUNDS` complete rounds; a robot
missing a learner's weights of a recent round, or behind on a round, asks for the keys it lacks
(stigmergy `get`) every `QUERY_PERIOD` steps.

Pruned relay (`[learning] relay = "pruned"`; the default "flood" re-broadcasts every new entry, as
the paper's virtual stigmergy does). A learner's weights are most of what the flood carries, and
in a dense swarm most of their re-broadcasts reach only robots that already heard them. A robot
that broadcasts weights adds its neighbour list (a `NeighbourList`, from its view of that step);
a robot that takes in new weights re-broadcasts them only if one of its own neighbours was a
neighbour of none of the robots it heard them from this step (self-pruning of a broadcast: the
sender's neighbours heard the sender). Lists are keyed by the radio's sender, not by a claimed id.
What it decides is a function of the step's packets and neighbours, so live and replay still
agree; a neighbour that missed the weights anyway (a lost packet, a robot that moved between
two steps) gets them by the queries for missing weights, as with the flood. Barrier marks and
drops are small and always flooded (`flowfl.learning.relay` holds the bookkeeping).

Bounded replica: a replica keeps the weights of its last `KEEP_ROUNDS` complete rounds. When
round c completes here, the updates of round c - KEEP_ROUNDS are forgotten (their model's digest
and learner list are kept for the summary, and the newest pruned model for `final_model`), and
entries of pruned rounds' weights that arrive again are ignored (counted, never stored or
re-broadcast: no repair needs them, since repair asks only for the last `RECENT_ROUNDS`). A robot
that finds itself more than `KEEP_ROUNDS` rounds behind the newest round it knows of
(`far_behind`) cannot repair those rounds from neighbours that pruned them: it rejoins, as below.
Barrier and drop entries are small and kept.

Rejoin: a robot that starts late or comes back after a gap has an empty replica (`reset`). It
sends a `SyncRequest` every `QUERY_PERIOD` steps; a neighbour that hears one re-broadcasts the
ready list, drop entries and updates of its newest complete round and the ready list of its open
round, so the rejoining replica holds a complete round (and its model) after one exchange,
instead of replaying every round from round 1 (`flowfl.learning.scheduling` adopts it).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from flowfl.errors import MessageError
from flowfl.learning import shared
from flowfl.learning.barrier import (
    WEIGHTS,
    Barrier,
    barrier_key,
    barrier_prefix,
    decode_drop,
    drop_key,
    drop_prefix,
    encode_drop,
    parse_drop_key,
    parse_weights_key,
    quorum_for,
    weights_key,
    weights_prefix,
)
from flowfl.learning.entry_checks import REASONS, Limits, check_entry, unbounded
from flowfl.learning.fedavg import aggregate, fedavg_rule
from flowfl.learning.plugins import AggregationRule
from flowfl.learning.relay import KnownPayloads, PrunedRelay
from flowfl.learning.reputation import Tally, judge, report
from flowfl.learning.robust import round_updates, treatment
from flowfl.learning.scheduling import Outgoing, Update, digest
from flowfl.learning.stigmergy import Entry, Put, Query, Stigmergy
from flowfl.learning.update_check import check_update
from flowfl.wire import codec
from flowfl.wire.messages import (
    BoardMessage,
    Bundle,
    Heard,
    NeighbourList,
    RobotId,
    Step,
    SyncRequest,
    View,
)
from flowfl.wire.signing import Keyring

log = logging.getLogger("flowfl.learning")

#: Steps between two rounds of queries for missing keys.
QUERY_PERIOD = 10
#: Steps between two re-broadcasts of the ready lists of the recent complete rounds.
ANNOUNCE_PERIOD = 50
#: How many complete rounds back a robot keeps repairing (ready lists, missing weights).
RECENT_ROUNDS = 3
RELAYS = ("flood", "pruned")
WEIGHTS_PREFIX = f"{WEIGHTS}/"
#: Complete rounds whose weights a replica keeps (the bounded replica, module docstring); more
#: than RECENT_ROUNDS plus the rounds a neighbour may lag behind, or repair would miss them.
KEEP_ROUNDS = 20


class StigmergyBoard:
    """A robot's Flow-FL board over its own virtual-stigmergy replica."""

    TAG = codec.TAG_VS
    drops_learners = True
    """The scheduler drops a silent learner after the member timeout (`give_up`)."""
    ready_waits_for_sync = True
    """A rejoining robot marks ready only once it has adopted a complete round."""

    def __init__(self, robot: RobotId, k: int, q_f: float, size: int, limits: Limits | None = None,
                 rule: AggregationRule = fedavg_rule, initial: np.ndarray | None = None,
                 keyring: Keyring | None = None, compress: str = "none", relay: str = "flood",
                 bundle: bool = True) -> None:
        if keyring is not None and (keyring.robot != robot or len(keyring.public) != k):
            raise ValueError(f"robot {robot} of {k} was given the keyring of robot {keyring.robot} "
                             f"of {len(keyring.public)}")
        self.robot = robot
        self.keyring = keyring
        """Signing (`[learning] sign_entries`): this robot's key and every robot's public key; None: unsigned."""
        self.rule = rule
        """The aggregation rule (`[learning] aggregate`)."""
        self.compress = compress
        """How this robot's updates travel (`[learning] compress`); received ones say their own form."""
        if relay not in RELAYS:
            raise ValueError(f"relay {relay!r}: expected one of {', '.join(RELAYS)}")
        self.relay = relay
        """`[learning] relay`: flood (re-broadcast every new entry) or pruned (not the weights every
        neighbour already heard; module docstring)."""
        self.relays_skipped = 0
        self.bundle = bundle
        """`[learning] bundle`: a step's barrier marks and drops go out in one payload."""
        self.initial = initial
        """The common initial weights: round 1's base model for the rule (None: not known)."""
        self.k = k
        self.quorum = quorum_for(q_f, k)
        self.size = size
        self.limits = limits if limits is not None else unbounded(k, size)
        self.decode: Callable[[bytes], BoardMessage] = codec.decode_vs
        """Payload -> message; a replay shares one cached decoder among all K boards."""
        self.malformed = 0
        self.rejected_updates = 0
        self.rejections: dict[str, int] = {}
        self.syncs_answered = 0
        self.ignored_pruned = 0
        """Received weight entries (and queries) of pruned rounds, ignored."""
        self.syncing = False
        """Set by the scheduler while this robot rejoins: it asks for a complete round, nothing else."""
        self._fresh()

    def _fresh(self) -> None:
        self.vs = Stigmergy(self.robot, validate=self._check, sign=self._sign if self.keyring is not None else None)
        self.barrier = Barrier(self.vs)
        self._neighbours: frozenset[int] = frozenset()
        self._neighbour_views: tuple = ()
        """The `view.neighbours` that `_neighbours` was read from (a replay passes the same one)."""
        self._complete: tuple[int, int, int, int, bool] = (0, -1, -1, -1, False)
        """(round, barrier, weights and drop stamps, complete) of the last `complete` answer."""
        self._models: dict[int, tuple[int, np.ndarray | None, np.ndarray | None]] = {}
        """round -> (weights stamp, base model, model) of `aggregate_round`."""
        self._sync_asked = False
        self._invalid_before: dict[str, int] = {}
        self._known = KnownPayloads()
        """Received `Put`s and `Bundle`s whose every entry the replica took in."""
        self._pruned_to = 0
        """Rounds up to this one have had their weights forgotten (`_prune`)."""
        self._pruned: dict[int, tuple[list[int], str | None]] = {}
        """Pruned round -> (learners with a positive sample count, digest of its model or None)."""
        self._pruned_model: tuple[int, np.ndarray] | None = None
        """(round, model) of the newest pruned round that had a model."""
        self._judged_pruned = Tally()
        """Reputation verdicts of the pruned rounds (`flowfl.learning.reputation`), final."""
        self._judged: dict[int, tuple[int, object, dict]] = {}
        """Round -> (weights stamp, base, verdicts) of a kept round's last judgement."""
        self._suspects: tuple[int, tuple[int, ...]] = (-1, ())

    def reset(self) -> None:
        """Empty the replica (a robot that rejoins after a restart or a gap); counters are kept."""
        for why, n in self.vs.invalid().items():
            self._invalid_before[why] = self._invalid_before.get(why, 0) + n
        before = dict(self._invalid_before)
        self._fresh()
        self._invalid_before = before

    def _check(self, key: str, entry: Entry | None) -> str | None:
        return check_entry(key, entry, self.limits, self._verify if self.keyring is not None else None)

    def _sign(self, key: str, entry: Entry) -> bytes:
        assert self.keyring is not None
        return self.keyring.sign(key, entry.writer, entry.timestamp, entry.value)

    def _verify(self, key: str, entry: Entry) -> bool:
        assert self.keyring is not None
        return self.keyring.verify(key, entry.writer, entry.timestamp, entry.value, entry.sig)

    # ---------------------------------------------------------------- radio

    def receive(self, step: Step, view: View, heard: list[Heard], completed: int) -> None:
        if view.neighbours is self._neighbour_views:
            neighbours = self._neighbours
        else:
            neighbours = frozenset(n.id for n in view.neighbours)
            self._neighbour_views = view.neighbours
        if heard:
            self._take_in(heard, neighbours)
        if not self.syncing:
            self._anti_entropy(step, completed, neighbours)
        self._neighbours = neighbours

    def _take_in(self, heard: list[Heard], neighbours: frozenset[int]) -> None:
        """This step's payloads, each distinct one once: entries merged, control traffic read."""
        seen: set[bytes] = set()
        relay = PrunedRelay() if self.relay == "pruned" else None
        for h in heard:
            payload = h.payload
            if payload in seen:
                continue  # the same entry in two groups (a forged view): receiving it again is a no-op
            seen.add(payload)
            if self._known.take_again(payload, self.vs):
                continue  # flooded again: entries this replica holds, already checked
            try:
                msg = self.decode(payload)
            except MessageError as exc:
                self.malformed += 1
                log.warning("dropped a malformed stigmergy payload heard from robot(s) %s: %s",
                            ", ".join(map(str, h.senders)), exc)
                continue
            if type(msg) is Put or type(msg) is Query:
                self._merge(payload, msg, h.senders, relay)
            elif type(msg) is Bundle:
                self._merge_bundle(payload, msg)
            elif type(msg) is SyncRequest:
                self._sync_asked = True
            elif type(msg) is NeighbourList and relay is not None:
                relay.hear(h.senders, msg.neighbours)
        if relay is not None:
            forward, skipped = relay.to_forward(neighbours)
            self.relays_skipped += skipped
            for key in forward:
                self.vs.forward(key)

    def _merge(self, payload: bytes, msg: Put | Query, senders: tuple[int, ...], relay: PrunedRelay | None) -> None:
        """Algorithm 1: merge a received entry, or answer a query (new weights held back by a pruned relay)."""
        if self._pruned_to and self._is_pruned(msg.key):
            self.ignored_pruned += 1
            return
        hold = relay is not None and type(msg) is Put and parse_weights_key(msg.key) is not None
        if self.vs.receive(msg, relay=not hold) and hold:
            assert relay is not None
            relay.hold(msg.key, senders)
        if type(msg) is Put:
            self._known.remember(payload, self.vs, (msg,))

    def _merge_bundle(self, payload: bytes, msg: Bundle) -> None:
        """Merge each `Put` of a bundle as if it had come alone."""
        vs = self.vs
        for put in msg.puts:
            if self._pruned_to and self._is_pruned(put.key):
                self.ignored_pruned += 1
            elif not vs.receive_same(put.key, put.value, put.timestamp, put.writer):
                vs.receive(put)
        self._known.remember(payload, vs, msg.puts)

    def _anti_entropy(self, step: Step, completed: int, neighbours: frozenset[int]) -> None:
        """Re-broadcast the open round's ready list to new neighbours, the recent rounds' now and then."""
        if neighbours - self._neighbours:
            self.vs.announce(barrier_prefix(completed + 1))
        if step % ANNOUNCE_PERIOD == 0:
            for r in range(max(1, completed - RECENT_ROUNDS + 1), completed + 1):
                self.vs.announce(barrier_prefix(r))
                self.vs.announce(drop_prefix(r))

    def _is_pruned(self, key: object) -> bool:
        """Whether `key` is a weights key of a round whose weights this replica forgot."""
        if not isinstance(key, str) or not key.startswith(WEIGHTS_PREFIX):
            return False
        parsed = parse_weights_key(key)
        return parsed is not None and parsed[0] <= self._pruned_to

    def _prune(self, completed: int) -> None:
        """Forget the weights of the rounds more than `KEEP_ROUNDS` before `completed` (module docstring)."""
        upto = completed - KEEP_ROUNDS
        if upto <= self._pruned_to:
            return
        for r in range(self._pruned_to + 1, upto + 1):
            model = self.aggregate_round(r)
            learners = sorted(j for j, u in self.updates(r).items() if u.n_samples != 0)
            self._pruned[r] = (learners, digest(model) if model is not None else None)
            self._judged_pruned.add(self._verdicts(r))
            self._judged.pop(r, None)
            if model is not None:
                self._pruned_model = (r, model)
            self._models.pop(r, None)
            self.vs.prune(weights_prefix(r))
            self._pruned_to = r  # round r + 1's base is now the newest pruned model
        # Payloads of the pruned entries stay in `_known` until they age out: heard again, they
        # are no longer held, so they are decoded and ignored as pruned, as if never remembered.

    def far_behind(self, completed: int) -> bool:
        """Whether this replica knows of a round more than `KEEP_ROUNDS` after `completed` (then it rejoins)."""
        return self.barrier.last_known_round() > completed + KEEP_ROUNDS

    def _encode(self, messages: list, sync: bool) -> tuple[bytes, ...]:
        """The radio payloads of this step's messages: with `bundle`, the Puts of barrier marks
        and drops (two or more) in one `Bundle`, the rest one payload each (module docstring); a
        `SyncRequest` (`sync`) after the barrier marks and drops and before the weights."""
        head: list[bytes] = []
        alone = messages
        if self.bundle:
            small = [m for m in messages if type(m) is Put and not m.key.startswith(WEIGHTS_PREFIX)]
            if len(small) >= 2:
                head.append(codec.encode_bundle(small))
                alone = [m for m in messages if not (type(m) is Put and not m.key.startswith(WEIGHTS_PREFIX))]
        out = [*head, *(codec.encode_vs(m) for m in alone)]
        if sync:
            at = next((i for i, m in enumerate(alone) if m.key.startswith(WEIGHTS_PREFIX)), len(alone))
            out.insert(len(head) + at, codec.encode_vs(SyncRequest()))
        return tuple(out)

    def outgoing(self, step: Step, completed: int) -> Outgoing:
        if not self.syncing:
            if self._sync_asked and completed >= 1:
                self._answer_sync(completed)
            if step % QUERY_PERIOD == 0:
                self._ask_for_missing(completed)
        self._sync_asked = False
        if not self.syncing:
            self._prune(completed)
        messages = self.vs.outgoing()
        radio = self._encode(messages, sync=self.syncing and step % QUERY_PERIOD == 0)
        if self.relay == "pruned" and self._neighbours and any(
                type(m) is Put and m.key.startswith(WEIGHTS_PREFIX) for m in messages):
            radio += (codec.encode_vs(NeighbourList(tuple(sorted(self._neighbours)))),)
        return Outgoing(radio=radio)

    def _answer_sync(self, completed: int) -> None:
        """Re-broadcast what a rejoining neighbour needs: the newest complete round and the open one."""
        self.syncs_answered += 1
        for prefix in (barrier_prefix(completed), drop_prefix(completed), weights_prefix(completed),
                       barrier_prefix(completed + 1)):
            self.vs.announce(prefix)

    def _ask_for_missing(self, completed: int) -> None:
        """Query the keys this replica lacks: learners' weights, ready lists of rounds it is behind on."""
        r = completed + 1
        for q in range(max(1, r - RECENT_ROUNDS), r + 1):
            ready_q = self.barrier.ready(q)
            if len(ready_q) >= self.quorum:
                for j in sorted(ready_q):
                    if self.vs.peek(weights_key(q, j)) is None:
                        self.vs.get(weights_key(q, j))
        if self.barrier.last_known_round() > r:
            ready = self.barrier.ready(r)
            for j in range(self.k):
                if j not in ready:
                    self.vs.get(barrier_key(r, j))

    # ---------------------------------------------------------------- reputation

    def _verdicts(self, r: int) -> dict:
        """`reputation.judge` of round r's updates against its base model (cached while they stay)."""
        stamp = self.vs.changed(weights_prefix(r))
        base = self.initial if r == 1 else self.aggregate_round(r - 1)
        cached = self._judged.get(r)
        if cached is not None and cached[0] == stamp and cached[1] is base:
            return cached[2]
        ups = {j: (u.weights, u.n_samples) for j, u in sorted(self.updates(r).items())}
        verdicts = shared.VERDICTS.get(
            (shared.rule_key(self.rule), tuple((j, n) for j, (_, n) in ups.items())),
            (base, *(w for w, _ in ups.values())), lambda: judge(ups, base, treatment(self.rule, round_updates(ups), base)))
        self._judged[r] = (stamp, base, verdicts)
        return verdicts

    def reputation(self, completed: int) -> dict:
        """This replica's view of every writer's updates and drops (`flowfl.learning.reputation.report`)."""
        tally = Tally()
        for r in range(self._pruned_to + 1, completed + 1):
            tally.add(self._verdicts(r))
        return report(self._judged_pruned.merged(tally), self.drops_contradicted(), completed)

    def suspects(self, completed: int) -> tuple[int, ...]:
        """The robots this replica suspects, as of `completed` (recomputed when a round completes)."""
        if self._suspects[0] != completed:
            self._suspects = (completed, tuple(self.reputation(completed)["suspects"]))
        return self._suspects[1]

    # ---------------------------------------------------------------- insiders (`[attack]`)

    def restamp(self, round_: int, completed: int) -> int:
        """A "flood" attacker's step: write its own barrier mark of `round_` and its own updates of
        the recent rounds again, same values, new Lamport stamps (all valid); return how many."""
        n = 0
        keys = [barrier_key(round_, self.robot)]
        keys += [weights_key(r, self.robot) for r in range(max(1, completed - RECENT_ROUNDS + 1), round_ + 1)]
        for key in keys:
            held = self.vs.peek(key)
            if held is not None and held.writer == self.robot:
                self.vs.put(key, held.value)
                n += 1
        return n

    def rebroadcast_old(self, step: int, completed: int) -> int:
        """A "replay_old" attacker's step: every `ANNOUNCE_PERIOD` steps, re-broadcast what it holds of
        one old round (barrier marks, updates, drops), cycling through its kept rounds before the
        recent ones; return how many entries."""
        if step % ANNOUNCE_PERIOD:
            return 0
        old = list(range(self._pruned_to + 1, completed - RECENT_ROUNDS + 1))
        if not old:
            return 0
        r = old[(step // ANNOUNCE_PERIOD) % len(old)]
        return sum(self.vs.announce(prefix) for prefix in (barrier_prefix(r), weights_prefix(r), drop_prefix(r)))

    # ---------------------------------------------------------------- the board

    def next_round(self) -> int:
        # The round after the newest one this replica saw reach its quorum: a robot that knows a
        # round has started does not join it late.
        return self.barrier.next_round(self.quorum)

    def mark_ready(self, r: int, n_samples: int) -> None:
        self.barrier.mark_ready(r)

    def ready(self, r: int) -> frozenset[RobotId]:
        return self.barrier.ready(r)

    def started(self, r: int) -> bool:
        return self.barrier.reached(r, self.quorum)

    def learning_round(self, marked: int) -> int | None:
        # Every robot of a round's ready list is a learner of it, late markers included.
        return marked if self.started(marked) else None

    def base_model(self, r: int) -> np.ndarray | None:
        return self.aggregate_round(r - 1)

    def refuses(self, update: Update) -> str | None:
        """Why the other replicas would refuse this robot's own update (None: they accept it)."""
        lim = self.limits
        return check_update(codec.roundtrip_weights(update.weights, self.compress), update.n_samples, lim.size,
                            lim.max_weight, lim.max_samples, abstention=True)

    def put_update(self, r: int, update: Update) -> None:
        self.vs.put(weights_key(r, self.robot),
                    codec.encode_update(update.n_samples, update.val_loss, update.weights, self.compress))

    def dropped(self, r: int) -> frozenset[RobotId]:
        """The learners of round r some robot gave up on, as the replica holds the drop entries."""
        out: set[RobotId] = set()
        for key in self.vs.keys_under(drop_prefix(r)):
            entry = self.vs.peek(key)
            ids = decode_drop(entry.value) if entry is not None else None
            if ids is not None and parse_drop_key(key) is not None:
                out |= ids
        return frozenset(out)

    def drops_contradicted(self) -> dict[str, int]:
        """Writer -> how many learners its drop entries named whose update of that round is here anyway.

        A drop only ends the wait for a round (module docstring, "Signed drops"); a learner named
        by an honest drop is late, one named by a lying drop was live. A robot that drops live
        learners again and again stands out here, in every replica alike.
        """
        out: dict[int, int] = {}
        for r in self.barrier.known_rounds():
            keys = self.vs.keys_under(drop_prefix(r))
            if not keys:
                continue
            if r in self._pruned:
                held = set(self._pruned[r][0])
            else:
                held = {p[1] for p in map(parse_weights_key, self.vs.keys_under(weights_prefix(r))) if p}
            for key in keys:
                parsed, entry = parse_drop_key(key), self.vs.peek(key)
                ids = decode_drop(entry.value) if entry is not None else None
                if parsed is not None and ids:
                    n = len(ids & held)
                    if n:
                        out[parsed[1]] = out.get(parsed[1], 0) + n
        return {str(w): out[w] for w in sorted(out)}

    def missing(self, r: int) -> frozenset[RobotId]:
        """The learners of round r whose update is not here and that no one dropped."""
        held = self.vs.keys_under(weights_prefix(r))
        waiting = {j for j in self.barrier.ready(r) if weights_key(r, j) not in held}
        return frozenset(waiting - self.dropped(r)) if waiting else frozenset()

    def give_up(self, r: int, missing: frozenset[RobotId]) -> None:
        """Drop `missing` from round r: write (or extend) this robot's drop entry of r."""
        mine = self.vs.peek(drop_key(r, self.robot))
        before = decode_drop(mine.value) if mine is not None else None
        names = frozenset(missing) | (before or frozenset())
        if names and names != before:
            self.vs.put(drop_key(r, self.robot), encode_drop(names))

    def complete(self, r: int) -> bool:
        wprefix = weights_prefix(r)
        stamps = (self.vs.changed(barrier_prefix(r)), self.vs.changed(wprefix), self.vs.changed(drop_prefix(r)))
        last = self._complete
        if last[0] == r and last[1:4] == stamps:
            return last[4]
        done = not self.missing(r)
        self._complete = (r, *stamps, done)
        return done

    def newest_complete_round(self) -> int:
        """The newest round that has started and is complete in this replica (0: none)."""
        for r in reversed(self.barrier.known_rounds()):
            if self.started(r) and self.complete(r):
                return r
        return 0

    def updates(self, r: int) -> dict[RobotId, Update]:
        """The updates of round r in this replica (every one was checked when it arrived)."""
        out = {}
        for key, entry in self.vs.items(weights_prefix(r)).items():
            parsed = parse_weights_key(key)
            if parsed is None:
                continue
            try:
                n, loss, w = codec.decode_update(entry.value)
            except MessageError as exc:  # own entries are not checked: a second line of defence
                self._reject(f"undecodable update of robot {parsed[1]}: {exc}")
                continue
            out[parsed[1]] = Update(w, n, loss)
        return out

    def aggregate_round(self, r: int) -> np.ndarray | None:
        """The aggregate of round r's updates with a positive sample count in this replica (None: none).

        A pruned round's model is gone, but for the newest pruned one that had a model. The
        rule's base model is round r - 1's model (module docstring; a round without a model
        passes its own base on): the rounds from the newest one whose base needs no aggregate of
        this replica (round 1, the round after the pruned ones or after one without updates
        here) up to r are aggregated in order, each from its cache unless its updates or its
        base changed.
        """
        if r < 1:
            return None
        if r <= self._pruned_to:
            kept = self._pruned_model
            return kept[1] if kept is not None and kept[0] == r else None
        low = r
        while low > 1 and low - 1 > self._pruned_to and self.vs.keys_under(weights_prefix(low - 1)):
            low -= 1
        if low == 1:
            base = self.initial
        elif low - 1 <= self._pruned_to:
            base = self._pruned_model[1] if self._pruned_model is not None else None
        else:
            base = None  # round low - 1 has no update here: its model is not known
        for q in range(low, r):
            model = self._aggregate(q, base)
            if model is not None:  # a round without a model (abstentions only) keeps the base
                base = model
        return self._aggregate(r, base)

    def _aggregate(self, r: int, base: np.ndarray | None) -> np.ndarray | None:
        """Round r's model from `base` (cached while round r's updates and `base` stay the same)."""
        stamp = self.vs.changed(weights_prefix(r))
        cached = self._models.get(r)
        if cached is not None and cached[0] == stamp and cached[1] is base:
            return cached[2]
        ups = {j: (u.weights, u.n_samples) for j, u in sorted(self.updates(r).items()) if u.n_samples != 0}  # 0: an abstention
        lim = self.limits
        res = shared.AGGREGATES.get(
            (shared.rule_key(self.rule), self.size, lim.max_weight, lim.max_samples,
             tuple((j, n) for j, (_, n) in ups.items())),
            (base, *(w for w, _ in ups.values())),
            lambda: _read_only(aggregate(ups, self.size, lim.max_weight, self.rule, base, lim.max_samples)))
        for j, reason in res.rejected.items():
            self._reject(f"update of robot {j} in round {r}: {reason}")
        self._models[r] = (stamp, base, res.weights)
        return res.weights

    def _reject(self, reason: str) -> None:
        self.rejected_updates += 1
        n = self.rejections.get(reason, 0) + 1
        self.rejections[reason] = n
        if n == 1:
            log.warning("rejected %s", reason)

    def refused(self) -> dict[str, int]:
        """Received entries refused before merging, by reason (`flowfl.learning.entry_checks.REASONS`)."""
        out = dict(self._invalid_before)
        for why, n in self.vs.invalid().items():
            out[why] = out.get(why, 0) + n
        return {why: out[why] for why in REASONS if why in out}

    def rejected(self) -> int:
        return self.rejected_updates + sum(self.refused().values())

    def summary(self, completed: int) -> dict:
        rounds = {}
        for r, ready in self.barrier.rounds().items():
            if r in self._pruned:
                learners, model_digest = self._pruned[r]
            else:
                w = self.aggregate_round(r) if r <= completed else None
                learners = sorted(j for j, u in self.updates(r).items() if u.n_samples != 0)
                model_digest = digest(w) if w is not None else None
            rounds[str(r)] = {"ready": sorted(ready), "complete": r <= completed,
                              "dropped": sorted(self.dropped(r)), "updates": learners,
                              "aggregate": model_digest}
        return {"rounds": rounds, "rejected_updates": self.rejected_updates, "malformed": self.malformed,
                "signed": self.keyring is not None, "drops_contradicted": self.drops_contradicted(),
                "reputation": self.reputation(completed),
                "refused": self.refused(), "syncs_answered": self.syncs_answered,
                "pruned_rounds": self._pruned_to, "ignored_pruned": self.ignored_pruned,
                "relays_skipped": self.relays_skipped,
                "stigmergy": self.vs.stats().__dict__}


def _read_only(res):
    """An aggregate shared by the replicas of a process (`flowfl.learning.shared`): its model read-only."""
    if res.weights is not None:
        res.weights.flags.writeable = False
    return res
