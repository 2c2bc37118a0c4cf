"""Run configuration: frozen dataclasses loaded from a TOML file in compose/, with overrides.

A file has one table per section below (`[run]`, `[clock]`, ...); every field is optional and
has the default shown. An unknown section or field, or a value of the wrong type or range, is a
`ConfigError` whose one-line message names the file and the field. What a field accepts is
declared in its metadata (`flowfl.config_checks`); the rules between fields are the `_check_*`
functions after `Config`.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flowfl.config_checks import above, at_least, must, one_of, refusal, within
from flowfl.config_checks import is_plugin_path as is_plugin_path
from flowfl.config_overrides import Origins, Override, apply_overrides
from flowfl.config_overrides import apply_override as apply_override
from flowfl.errors import ConfigError
from flowfl.wire.compress import SCHEMES as COMPRESSION
from flowfl.wire.keys import check_run_name

BEHAVIORS = ("avoidance", "flocking", "foraging", "mixed")
CLOCK_MODES = ("lockstep", "realtime")
_FRACTION = within(0, 1, "expected a fraction in (0, 1]", lo_open=True)
_CLOSED_FRACTION = within(0, 1, "expected a fraction in [0, 1]")
_FINITE_POSITIVE = within(0, math.inf, "expected a finite value > 0", lo_open=True, hi_open=True)
_COUNT_OR_DEFAULT = at_least(-1, "expected -1 (default) or a count >= 0")
_PORT = within(0, 65535, "expected a TCP port, 0 to 65535 (0: a free one)")


def _is_run_name(name: str) -> bool:
    """Whether `name` can be a run's name (`flowfl.wire.keys.check_run_name`)."""
    try:
        check_run_name(name)
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class RunSection:
    name: str = field(default="run", metadata=must(_is_run_name, "use 1-64 letters, digits, '-' or '_'"))
    """Run name: the Zenoh key prefix flowfl/<name>/ and the default run-directory name."""
    behavior: str = field(default="avoidance", metadata=one_of(BEHAVIORS))
    """Swarm behaviour and arena: avoidance, flocking, foraging or mixed."""
    robots: int = field(default=15, metadata=within(1, 1000, "expected 1..1000"))
    """Number of robots K."""
    steps: int = field(default=50_000, metadata=at_least(1))
    """Control steps to simulate (10 per simulated second)."""
    seed: int = field(default=0, metadata=at_least(0))
    """Seed of the arena, sensing noise, wheel biases, radio loss and every robot's generator."""
    record_context: bool = False
    """Each sample carries its context (what its observer sensed over the observed steps,
    `flowfl.wire.context`), written to context.bin; the world also writes every robot's own
    readings to readings.bin (the information ablation's oracle). Off by default: the paper's dataset is
    trajectories.dat alone, and at K = 60 the context costs the live swarm about a tenth of its
    step rate (the README's run-directory section)."""


@dataclass(frozen=True)
class ClockSection:
    mode: str = field(default="lockstep", metadata=one_of(CLOCK_MODES))
    """lockstep: a step advances when every live robot answered (or at the deadline); realtime: fixed rate."""
    speed: float = field(default=1.0, metadata=above(0))
    """realtime only: simulated seconds per wall second."""
    deadline_s: float = field(default=30.0, metadata=above(0))
    """lockstep, mode fl only: longest wait for the FL server's answer before the step advances
    without it (robots are bounded by suspend_after_s)."""
    suspend_after_s: float = field(default=2.0, metadata=above(0))
    """lockstep only: a live robot that has not answered its view within this many wall seconds is
    suspended from the step barrier (its body stops; it keeps getting views) until it answers a
    current view. Dead robots are noticed at once through liveliness; a suspension makes the run
    non-repeatable (the world logs and counts it)."""
    router_lost_s: float = field(default=5.0, metadata=above(0))
    """A process whose Zenoh session has had no router for this many wall seconds exits (code 3)."""
    startup_timeout_s: float = field(default=60.0, metadata=above(0))
    """How long the world waits for all K robots to come up before it starts with those that did."""


@dataclass(frozen=True)
class RadioSection:
    range: float = field(default=2.0, metadata=above(0))
    """Communication range, m: a broadcast reaches exactly the robots this close at that step."""
    loss: float = field(default=0.0, metadata=within(0, 1, "expected a probability in [0, 1]"))
    """Probability that one packet on one link is lost."""
    delay_steps: int = field(default=0, metadata=at_least(0))
    """Extra steps a packet waits before delivery (the minimum is one hop per step)."""
    max_payload: int = field(default=1 << 20, metadata=at_least(1))
    """Largest radio payload, bytes; larger ones are dropped and counted."""
    beacon_period: int = field(default=0, metadata=at_least(0, "expected >= 0 (0 = off)"))
    """Every robot broadcasts a small beacon every this many steps (a connectivity probe); 0 = off."""
    bandwidth: int = field(default=0, metadata=at_least(0, "expected >= 0 (0 = unlimited)"))
    """Bytes each robot's radio puts on the air per step (0 = unlimited): broadcasts wait in the
    sender's queue and a payload larger than this takes several steps to leave."""
    queue_bytes: int = field(default=1 << 20, metadata=at_least(1))
    """With a bandwidth: largest backlog of one sender's queue, bytes; a broadcast that does not
    fit is dropped and counted."""


@dataclass(frozen=True)
class SensingSection:
    range: float = field(default=2.0, metadata=above(0))
    """Range-and-bearing sensing range, m."""
    noise: float = field(default=0.01, metadata=at_least(0))
    """Standard deviation of the Gaussian noise on each neighbour coordinate, m."""
    line_of_sight: bool = False
    """Boxes and cylinders between two robots cut both sensing and radio (ARGoS's range-and-bearing)."""
    robots_block: bool = False
    """With line_of_sight, a robot between two others cuts their sensing and radio too."""


@dataclass(frozen=True)
class ArenaSection:
    size: float = field(default=0.0, metadata=at_least(0))
    """Side of the square arena, m; 0 keeps the behaviour's default (4, 5, 4, 6)."""
    boxes: int = field(default=-1, metadata=_COUNT_OR_DEFAULT)
    """Number of 0.3 m boxes; -1 keeps the behaviour's default."""
    cylinders: int = field(default=-1, metadata=_COUNT_OR_DEFAULT)
    """Number of 0.15 m-radius cylinders; -1 keeps the behaviour's default."""
    food: int = field(default=-1, metadata=_COUNT_OR_DEFAULT)
    """Number of food items (foraging, mixed); -1 keeps the default (30 foraging, 20 mixed)."""
    placement: tuple = ()
    """Explicit start poses [[x, y, theta], ...], one per robot; empty = the behaviour's placement."""
    box_placement: tuple = ()
    """Explicit 0.3 m boxes [[x, y, angle], ...] in any arena, replacing the random ones; empty = random."""
    cylinder_placement: tuple = ()
    """Explicit 0.15 m-radius cylinders [[x, y], ...] in any arena, replacing the random ones; empty = random."""


@dataclass(frozen=True)
class RobotSection:
    max_speed: float = field(default=0.0, metadata=at_least(0))
    """Wheel speed, m/s; 0 keeps the behaviour's default (0.05 avoidance, 0.10 otherwise)."""
    sample_length: int = field(default=100, metadata=at_least(2))
    """Steps in one training sample (a neighbour trajectory)."""


LEARNING_MODES = ("none", "flowfl", "fl")
#: The built-in forecasters: `[learning] model` name -> its factory's dotted path. A plug-in is
#: named by its own `package.module:name`; `flowfl.learning.plugins` resolves both alike. Strings,
#: so that loading a config needs no torch; a new built-in is one line here (docs/plugins.md).
MODEL_FACTORIES = {"paper": "flowfl.learning.model:Forecaster", "delta": "flowfl.learning.model:DeltaForecaster",
                   "context": "flowfl.learning.model:ContextForecaster"}
#: Forecaster kinds (`flowfl.learning.model.MODELS`).
LEARNING_MODELS = tuple(MODEL_FACTORIES)
#: The built-in aggregation rules: `[learning] aggregate` name -> the rule's dotted path (as above).
AGGREGATE_RULES = {
    "fedavg": "flowfl.learning.fedavg:fedavg_rule",
    "median": "flowfl.learning.robust:median_rule",
    "trimmed_mean": "flowfl.learning.robust:trimmed_mean_rule",
    "clip": "flowfl.learning.robust:clip_rule",
    "balance": "flowfl.learning.robust:balance_rule",
}


@dataclass(frozen=True)
class LearningSection:
    mode: str = field(default="none", metadata=one_of(LEARNING_MODES))
    """none: robots only move and record; flowfl: serverless Flow-FL through the virtual stigmergy;
    fl: FL with a server process, reached over an infrastructure link (no range filter)."""
    quota: int = field(default=20, metadata=at_least(1))
    """Samples a robot collects before it marks itself ready for the next round."""
    q_f: float = field(default=0.2, metadata=_FRACTION)
    """Quorum fraction: a round starts when the quorum of the K robots are ready. flowfl: max(1, round(q_f * K)),
    halves up (`learning.barrier.quorum_for`); fl: the server's max(1, ceil(q_f * K))
    (`learning.fl_server.server_quorum`)."""
    model: str = field(default="paper", metadata=one_of(LEARNING_MODELS, plugins=True))
    """Forecaster: paper (absolute positions in, the paper's architecture); delta (displacements in,
    a correction on constant velocity out; same budget, 3,040 weights at hidden 16); context (the
    delta recipe in the neighbour's motion frame plus what the observer sensed, 5,424 weights at
    hidden 16; needs `[run] record_context`); or a plug-in's package.module:name (docs/plugins.md)."""
    aggregate: str = field(default="fedavg", metadata=one_of(AGGREGATE_RULES, plugins=True))
    """Aggregation rule of a round's updates: fedavg (the paper's); the robust median, trimmed_mean,
    clip or balance (`flowfl.learning.robust`); or a plug-in's package.module:name (docs/plugins.md);
    the same in Flow-FL, FL and replay."""
    trim: float = field(default=0.2, metadata=within(
        0, 0.5, "expected a fraction in [0, 0.5) of the updates to drop at each end", hi_open=True))
    """aggregate trimmed_mean: the fraction of the updates dropped at each end, per coordinate
    (floor(trim * n) of n updates; none below 5 updates at 0.2)."""
    clip_norm: float = field(default=0.0, metadata=within(
        0, math.inf, "expected a finite radius >= 0 (0: the median change norm)", hi_open=True))
    """aggregate clip: the L2 radius each learner's change to the base model is clipped to; 0: the
    median of the round's change norms."""
    balance_gamma: float = field(default=0.5, metadata=_FINITE_POSITIVE)
    """aggregate balance: an update is accepted if ||w - base|| <= balance_gamma * ||base||. Honest
    learners of a smoke run (quota 8, 8-17 samples) move 0.06-0.15 of ||base|| (delta and paper
    models), about in proportion to their samples; 0.5 leaves room for quota 20 (the compose runs)
    and still refuses N(0, 0.5) noise per weight (about 4) or a 30x scaled update (about 3)."""
    hidden: int = field(default=16, metadata=at_least(1))
    """LSTM hidden size (the paper's text says 16, the authors' scripts 32)."""
    dropout: float = field(default=0.2, metadata=within(0, 1, "expected a probability in [0, 1)", hi_open=True))
    """Dropout after the LSTM."""
    lr: float = field(default=0.001, metadata=above(0))
    """RMSProp learning rate."""
    batch_size: int = field(default=32, metadata=at_least(1))
    """Minibatch size of local training."""
    batches_per_epoch: int = field(default=-1, metadata=at_least(-1, "expected -1, 0 or a count"))
    """-1: as many minibatch steps as training samples (the authors' scripts); 0: one pass; N: N steps."""
    keep_samples: int = field(default=0, metadata=at_least(0, "expected 0 (forget after training) or a sample count"))
    """0: a learner forgets its samples once it trained on them (the paper); N > 0: it keeps its
    newest N trained-on samples and trains each round on them plus its new quota (a local replay
    memory: the data never leaves the robot, the model sees it in more than one round)."""
    lr_decay_rounds: int = field(default=0, metadata=at_least(0, "expected 0 (constant) or a number of rounds"))
    """0: a constant learning rate (the paper); tau > 0: round r trains at lr * tau / (tau + r - 1),
    so late rounds move the shared model less and the final model is less the noise of its last
    few learners (the centralized baseline decays per epoch the same way)."""
    epoch_steps: int = field(default=5, metadata=at_least(1))
    """Control steps a local epoch is accounted for: a learner shares its weights this many steps
    after it saw the quorum (lockstep; in realtime mode it shares when training is done)."""
    share_timeout_steps: int = field(default=600, metadata=at_least(1))
    """mode fl: a robot waiting for the server's DONE gives up after this many steps (a lost link)."""
    member_timeout_steps: int = field(default=0, metadata=at_least(0, "expected >= 0 (0: auto)"))
    """Steps after the quorum after which a round drops the learners whose update has not arrived
    (Flow-FL: the robot writes a drop entry; FL: the server closes the round); 0: auto,
    4 * epoch_steps + 4 * (K - 1) + 20 (training, twice the hop diameter, two query periods)."""
    max_weight: float = field(default=1000.0, metadata=_FINITE_POSITIVE)
    """An update holding a weight of larger magnitude (or NaN, infinity) is rejected before averaging."""
    sign_entries: bool = False
    """flowfl: every stigmergy entry carries its writer's Ed25519 signature, checked by every replica
    before it merges the entry (`flowfl.wire.signing`; the keys come with the run's credentials, so
    this needs [zenoh] auth); fl: every update a robot sends the server carries its signature, checked
    by the server before it accepts the update; false: unsigned (the writer field is a claim)."""
    bundle: bool = True
    """flowfl: the Puts of barrier marks and drop entries a robot sends in one step (its periodic
    re-broadcast of the recent ready lists, above all) go out in one radio payload; each is taken
    in as if it had come alone, so the rounds are the same as with false (one payload each, as
    before), with far fewer packets."""
    relay: str = field(default="flood", metadata=one_of(("flood", "pruned")))
    """flowfl: how a robot passes on a learner's weights it has just taken in. flood (the paper's
    virtual stigmergy): it re-broadcasts every new entry. pruned: it sends its neighbour list
    beside its broadcasts, and does not re-broadcast weights when each of its neighbours was a
    neighbour of a robot it heard them from (they heard them too); what it skips, repair (the
    queries for missing weights) still brings to a robot that missed it."""
    compress: str = field(default="none", metadata=one_of(COMPRESSION))
    """How a learner's shared weights travel (`flowfl.wire.compress`): none (float32, 4 bytes a
    weight), float16 (2 bytes) or int8 (1 byte plus a float32 scale per 256 weights); every
    replica and the FL server decode them alike, the writer's own aggregate included."""
    seed: int = field(default=7, metadata=at_least(0))
    """Seed of the common initial weights."""
    server_latency_steps: int = field(default=1, metadata=at_least(1))
    """mode fl: steps a payload takes on the infrastructure link, each way (robot -> server, server -> robot)."""
    train_fraction: float = field(default=0.8, metadata=_FRACTION)
    """Samples that start in the first this fraction of the run are trained on; the rest are the
    test set (paper Section V-A: the first 4,000 s of 5,000). 1.0 trains on everything."""


VIEWER_MODES = ("none", "web", "save", "connect")
#: Where `[viewer] mode = "connect"` sends the run by default: Rerun's own default (`rerun --connect`).
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
#: The schemes of a Rerun gRPC URL (its path is /proxy).
RERUN_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
_CONNECT_URL = must(
    lambda url: url.isdigit() or url.startswith(RERUN_SCHEMES) and url.rstrip("/").endswith("/proxy"),
    f"expected rerun+http://HOST:PORT/proxy (a Rerun viewer's gRPC URL, default {DEFAULT_CONNECT_URL}) or a port number")


@dataclass(frozen=True)
class ViewerSection:
    mode: str = field(default="none", metadata=one_of(VIEWER_MODES))
    """none; web: live Rerun web viewer (on `bind`); save: one .rrd file (`save_path`);
    connect: send the run to a Rerun viewer that is already open (`connect_url`)."""
    connect_url: str = field(default=DEFAULT_CONNECT_URL, metadata=_CONNECT_URL)
    """connect: the viewer's gRPC URL (rerun+http://HOST:PORT/proxy), or just its port on 127.0.0.1.
    Default: where a native `rerun` listens. A viewer that does not answer: one warning, no viewer."""
    save_path: str = ""
    """save: the .rrd file to write (relative to where `flowfl up` runs); empty: RUN_DIR/run.rrd."""
    bind: str = field(default="127.0.0.1", metadata=must(str.strip, "expected an address such as 127.0.0.1 or 0.0.0.0"))
    """web: the address the viewer's two ports listen on (0.0.0.0: every interface)."""
    web_port: int = field(default=0, metadata=_PORT)
    """web: the port of the web viewer's page (HTTP); 0: a free port."""
    grpc_port: int = field(default=0, metadata=_PORT)
    """web, save: the port of the Rerun gRPC server the processes log into; 0: a free port."""
    grpc_url: str = ""
    """Filled in by the launcher: the Rerun server every process logs into (empty: none answers)."""
    recording_id: str = ""
    """Filled in by the launcher: the recording id shared by all processes of the run."""
    app_id: str = "flowfl"
    """Rerun application id."""
    world_every: int = field(default=1, metadata=at_least(1))
    """The world logs the swarm every this many steps."""
    forecasters: int = field(default=3, metadata=at_least(0))
    """Robots 0..N-1 log the current model's forecasts of the neighbours they record."""
    forecast_every: int = field(default=5, metadata=at_least(1))
    """A forecasting robot logs one forecast for every this many samples it completes."""


@dataclass(frozen=True)
class ZenohSection:
    listen: str = field(default="tcp/127.0.0.1:0", metadata=must(
        lambda s: s.startswith(("tcp/", "udp/")), "expected an endpoint like tcp/127.0.0.1:7447"))
    """Router endpoint; port 0 picks a free port. Use the host's address for robots on other hosts."""
    lease_ms: int = field(default=1000, metadata=at_least(100))
    """Transport lease: a frozen process is declared dead after about this long."""
    auth: bool = True
    """Per-run credentials and an access-control list on the router (README "Access control");
    false: anyone who reaches the router can read and write every key of the run."""
    tls: bool = False
    """TLS on the router's listener (runs across machines; needs auth): listen's tcp/ becomes tls/."""
    tls_cert: str = ""
    """With tls: the router's certificate (PEM path); empty: a CA and certificate made for this run."""
    tls_key: str = ""
    """With tls_cert: the router's private key (PEM path)."""
    tls_ca: str = ""
    """With tls_cert: the CA certificate (PEM path) the clients trust, copied into their credentials."""


@dataclass(frozen=True)
class FaultsSection:
    """Faults the launcher and the world inject, drawn deterministically from run.seed (world.faults)."""

    kill: tuple = ()
    """Robot ids to SIGKILL."""
    kill_fraction: float = field(default=0.0, metadata=_CLOSED_FRACTION)
    """Fraction of the robots (rounded) to SIGKILL, drawn from the seed among those not in `kill`."""
    kill_at: tuple = ()
    """Steps of the kills, one per killed robot in order (cycled); empty = drawn from the seed in `window`."""
    restart_after_s: float = -1.0
    """Restart each killed robot (those in `restart`, if given) this many wall seconds after it exited; < 0 = never."""
    restart: tuple = ()
    """Killed robots to restart; empty = every killed robot (when restart_after_s >= 0)."""
    freeze: tuple = ()
    """Robot ids to SIGSTOP (frozen), then SIGCONT after `freeze_for_s` (or `freeze_for_steps`)."""
    freeze_at: tuple = ()
    """Steps of the freezes (cycled); empty = drawn from the seed in `window`."""
    freeze_for_s: float = field(default=20.0, metadata=above(0))
    """Wall seconds a frozen robot stays frozen."""
    freeze_for_steps: int = field(default=0, metadata=at_least(
        0, "expected an integer >= 0 (0: wake after freeze_for_s)"))
    """If > 0: a frozen robot wakes when the world has gone this many steps past its freeze
    (instead of after `freeze_for_s`), whatever the machine's speed."""
    window: tuple = (0.2, 0.8)
    """Drawn steps fall in [window[0] * steps, window[1] * steps)."""
    partition_at: int = -1
    """Step from which the world's radio drops every link across the arena's vertical midline; < 0 = never."""
    partition_steps: int = field(default=0, metadata=at_least(0))
    """Steps the partition lasts."""


#: `[attack] kind`: what the attacking robots do (`flowfl.learning.attacks` says each in full).
ATTACK_KINDS = ("none", "scale", "sign_flip", "noise", "alie", "ipm", "poison_shift", "poison_reverse",
                "inflate", "drop_live", "replay_old", "flood")
#: Attacks on the virtual stigmergy's protocol: serverless Flow-FL only.
STIGMERGY_ATTACKS = ("drop_live", "flood")


@dataclass(frozen=True)
class AttackSection:
    """Insiders: robots with valid credentials that follow the protocol but lie (`flowfl.learning.attacks`).

    The same in a live run and its replay (every draw is seeded), so a replay of a clean recording
    with an [attack] gives the bytes of the live attacked run."""

    kind: str = field(default="none", metadata=one_of(ATTACK_KINDS))
    """none; scale, sign_flip, noise, alie, ipm (the update a learner shares); poison_shift,
    poison_reverse (the samples it trains on); inflate (its sample count); drop_live, replay_old,
    flood (the protocol; drop_live and flood: Flow-FL only)."""
    robots: tuple = ()
    """Robot ids that attack."""
    fraction: float = field(default=0.0, metadata=_CLOSED_FRACTION)
    """Fraction of the K robots that attack, rounded half up: the ids in `robots` plus as many more as
    it takes, drawn from `seed` and run.seed among the others."""
    start_step: int = field(default=0, metadata=at_least(0))
    """The attackers behave from step 0 and attack from this step on."""
    seed: int = field(default=0, metadata=at_least(0))
    """Seed of the attackers' draws (which robots, the noise)."""
    scale: float = 10.0
    """kind scale: the shared weights are base + scale * (trained - base) (model replacement)."""
    noise_std: float = field(default=0.5, metadata=at_least(0))
    """kind noise: the shared weights are the base plus N(0, noise_std^2) per weight."""
    alie_z: float = field(default=0.0, metadata=at_least(0, "expected >= 0 (0: Baruch et al.'s z_max)"))
    """kind alie: how many standard deviations the update sits from the honest mean; 0: Baruch et
    al.'s z_max for K robots and the number of attackers."""
    ipm_epsilon: float = field(default=0.5, metadata=above(0))
    """kind ipm: the shared change is -ipm_epsilon times the honest mean change."""
    shift: float = 0.5
    """kind poison_shift: metres the predicted part of every training sample is moved sideways."""
    replay_lag: int = field(default=5, metadata=at_least(1))
    """kind replay_old: the shared update is the attacker's own update of this many rounds before."""


@dataclass(frozen=True)
class Config:
    run: RunSection = field(default_factory=RunSection)
    clock: ClockSection = field(default_factory=ClockSection)
    radio: RadioSection = field(default_factory=RadioSection)
    sensing: SensingSection = field(default_factory=SensingSection)
    arena: ArenaSection = field(default_factory=ArenaSection)
    robot: RobotSection = field(default_factory=RobotSection)
    learning: LearningSection = field(default_factory=LearningSection)
    viewer: ViewerSection = field(default_factory=ViewerSection)
    zenoh: ZenohSection = field(default_factory=ZenohSection)
    faults: FaultsSection = field(default_factory=FaultsSection)
    attack: AttackSection = field(default_factory=AttackSection)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The resolved configuration as plain TOML-able data."""
        out: dict[str, dict[str, Any]] = {}
        for f in dataclasses.fields(self):
            sec = getattr(self, f.name)
            out[f.name] = {g.name: _plain(getattr(sec, g.name)) for g in dataclasses.fields(sec)}
        return out

    def replace(self, section: str, **changes: Any) -> Config:
        return dataclasses.replace(
            self, **{section: dataclasses.replace(getattr(self, section), **changes)}
        )


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return v


def _check(source: str, section: str, name: str, typ: Any, value: Any) -> Any:
    where = f"{source}: [{section}] {name}"
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if typ is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(tuple(x) if isinstance(x, list) else x for x in value)
    raise AssertionError(typ)


Bad = typing.Callable[[str, str, str], ConfigError]
"""`bad(section, field, what was expected)`: the error about that field, naming its origin and value."""


def _validate(cfg: Config, origin: Origins) -> None:
    """Check each field against what its metadata accepts, then the rules between fields."""

    def bad(section: str, name: str, why: str) -> ConfigError:
        return ConfigError(
            f"{origin(section, name)}: [{section}] {name}: {why}, got {getattr(getattr(cfg, section), name)!r}"
        )

    for sec in dataclasses.fields(cfg):
        refused = refusal(getattr(cfg, sec.name))
        if refused:
            raise bad(sec.name, *refused)
    for rule in (_check_faults, _check_attack, _check_arena, _check_learning, _check_viewer, _check_auth):
        rule(cfg, bad)


def _numbers(row: Any, width: int) -> bool:
    """Whether `row` is a tuple of `width` numbers (not booleans)."""
    return (isinstance(row, tuple) and len(row) == width
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in row))


def _ids(values: tuple, end: int) -> bool:
    """Whether every one of `values` is an integer in 0..end-1 (not a boolean)."""
    return all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x < end for x in values)


def _check_faults(cfg: Config, bad: Bad) -> None:
    """Robots and steps in range, no robot both killed and frozen, a window inside the run."""
    f, k, steps = cfg.faults, cfg.run.robots, cfg.run.steps
    for name, end in (("kill", k), ("freeze", k), ("restart", k), ("kill_at", steps), ("freeze_at", steps)):
        if not _ids(getattr(f, name), end):
            raise bad("faults", name, f"expected a list of integers in 0..{end - 1}")
    if set(f.kill) & set(f.freeze):
        raise bad("faults", "freeze", "expected robots not also in [faults] kill")
    w = f.window
    if not _numbers(w, 2) or not 0.0 <= w[0] < w[1] <= 1.0:
        raise bad("faults", "window", "expected [start, end] fractions of the run, 0 <= start < end <= 1")


def _check_attack(cfg: Config, bad: Bad) -> None:
    """Attackers among the robots, and an attack only where it can be made."""
    a, k = cfg.attack, cfg.run.robots
    if not _ids(a.robots, k):
        raise bad("attack", "robots", f"expected a list of robot ids in 0..{k - 1}")
    if a.kind == "none":
        return
    if cfg.learning.mode == "none":
        raise bad("attack", "kind", "an attack needs a learning mode: set [learning] mode = \"flowfl\" or \"fl\"")
    if a.kind in STIGMERGY_ATTACKS and cfg.learning.mode != "flowfl":
        raise bad("attack", "kind", "attacks the virtual stigmergy: needs [learning] mode = \"flowfl\"")
    if not a.robots and round_half_up(a.fraction * k) == 0:
        raise bad("attack", "kind", "no robot attacks: give [attack] robots or a fraction of at least one robot")


def round_half_up(x: float) -> int:
    """Round to the nearest integer, halves up (0.5 -> 1), the way fractions of robots are counted."""
    return int(math.floor(x + 0.5))


def _check_arena(cfg: Config, bad: Bad) -> None:
    """One start pose per robot, and poses and obstacles made of numbers."""
    a, k = cfg.arena, cfg.run.robots
    if a.placement and len(a.placement) != k:
        raise bad("arena", "placement", f"expected {k} poses (one per robot)")
    if not all(_numbers(p, 3) for p in a.placement):
        raise bad("arena", "placement", "expected [x, y, theta] numbers for each robot")
    for name, width, what in (("box_placement", 3, "[x, y, angle]"), ("cylinder_placement", 2, "[x, y]")):
        if not all(_numbers(p, width) and all(math.isfinite(x) for x in p) for p in getattr(a, name)):
            raise bad("arena", name, f"expected {what} finite numbers for each obstacle")


def _check_learning(cfg: Config, bad: Bad) -> None:
    """Learning needs samples long enough to forecast; the context model, recorded context."""
    lc = cfg.learning
    if lc.model == "context" and lc.mode != "none" and not cfg.run.record_context:
        raise bad("learning", "model", "'context' trains on the samples' context: set [run] record_context = true "
                  "(a replay: of a run recorded with it)")
    if lc.mode != "none" and cfg.robot.sample_length < 80:
        raise bad("robot", "sample_length", "expected >= 80 when learning (32 observed + 48 predicted steps)")


def _check_viewer(cfg: Config, bad: Bad) -> None:
    """The viewer's two ports differ."""
    if cfg.viewer.web_port and cfg.viewer.web_port == cfg.viewer.grpc_port:
        raise bad("viewer", "web_port", "expected a port other than grpc_port")


def _check_auth(cfg: Config, bad: Bad) -> None:
    """TLS and signed entries need the run's credentials ([zenoh] auth); TLS files come all three or none."""
    z = cfg.zenoh
    if z.tls and not z.auth:
        raise bad("zenoh", "tls", "needs auth = true (the clients' CA travels in their credentials files)")
    if cfg.learning.sign_entries and not z.auth:
        raise bad("learning", "sign_entries", "needs [zenoh] auth = true (the signing keys travel in the "
                  "robots' credentials files)")
    if z.tls and not z.listen.startswith("tcp/"):
        raise bad("zenoh", "tls", "needs a tcp/HOST:PORT listen endpoint (it becomes tls/HOST:PORT)")
    given = [n for n in ("tls_cert", "tls_key", "tls_ca") if getattr(z, n)]
    if given and not z.tls:
        raise bad("zenoh", given[0], "is only used with tls = true")
    if given and len(given) < 3:
        missing = sorted({"tls_cert", "tls_key", "tls_ca"} - set(given))
        raise bad("zenoh", given[0], f"needs {' and '.join(missing)} too (or none of them: generated per run)")


def from_dict(data: dict[str, Any], source: str = "<config>",
              origins: Mapping[tuple[str, str | None], str] | None = None) -> Config:
    """Build and validate a Config from parsed TOML data.

    `origins` maps (section, field) (or (section, None) for a whole section) to where that value
    came from when it was not `source`, e.g. `--set run.steps=5`: errors name that instead.
    """
    origin = Origins(source, origins)
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a table of sections")
    sections: dict[str, Any] = {}
    fields = {f.name: f for f in dataclasses.fields(Config)}
    for sec_name, values in data.items():
        if sec_name not in fields:
            raise ConfigError(f"{origin(sec_name)}: unknown section [{sec_name}]; known: {', '.join(fields)}")
        if not isinstance(values, dict):
            raise ConfigError(f"{origin(sec_name)}: [{sec_name}] must be a table")
        cls = fields[sec_name].default_factory  # type: ignore[misc]
        hints = typing.get_type_hints(cls)
        known = {f.name for f in dataclasses.fields(cls)}
        kwargs = {}
        for k, v in values.items():
            if k not in known:
                raise ConfigError(
                    f"{origin(sec_name, k)}: [{sec_name}] {k}: unknown field; known: {', '.join(sorted(known))}"
                )
            kwargs[k] = _check(origin(sec_name, k), sec_name, k, hints[k], v)
        sections[sec_name] = cls(**kwargs)
    cfg = Config(**sections)
    _validate(cfg, origin)
    return cfg


def viewer_option(values: typing.Sequence[str]) -> tuple[str, str | None]:
    """`--viewer MODE [URL|PATH]` -> (MODE, the URL or PATH or None), or a ConfigError saying why not.

    Only connect (URL) and save (PATH) take a value. A PATH ending in .toml is refused: it is
    the run's CONFIG, written after `--viewer save` (which takes what follows it).
    """
    mode, *rest = values
    if mode not in VIEWER_MODES:
        raise ConfigError(f"MODE is one of {', '.join(VIEWER_MODES)}, got {mode!r}")
    takes = {"connect": "URL", "save": "PATH"}
    if len(rest) > (mode in takes):
        what = f"{mode} takes one {takes[mode]}" if mode in takes else f"{mode} takes no value"
        raise ConfigError(f"{what} (connect [URL], save [PATH]); CONFIG goes before --viewer")
    if mode == "save" and rest and rest[0].endswith(".toml"):
        raise ConfigError(f"save PATH is the .rrd to write, not {rest[0]}; CONFIG goes before --viewer")
    return mode, rest[0] if rest else None


#: The folder of the run configs: compose/ at the top of the source tree (their one source),
#: installed inside the package as flowfl/compose/ (setup.py).
COMPOSE = "compose"


def compose_dirs() -> list[Path]:
    """Where the shipped run configs are: the installed package's flowfl/compose/, else (a source
    checkout, an editable install) the source tree's compose/."""
    package = Path(__file__).resolve().parent
    return [d for d in (package / COMPOSE, package.parent / COMPOSE) if d.is_dir()]


def shipped_configs() -> dict[str, Path]:
    """The shipped run configs by name (`smoke` -> .../compose/smoke.toml), the first folder's first."""
    out: dict[str, Path] = {}
    for d in compose_dirs():
        for p in sorted(d.glob("*.toml")):
            out.setdefault(p.stem, p)
    return out


def find_config(arg: str | Path) -> Path:
    """The config file that `flowfl up ARG` runs.

    A path that exists is used as given. Otherwise `compose/NAME.toml`, `NAME.toml` or `NAME`
    names the shipped config NAME (so these work from any folder and in any install); anything
    else, or an unknown NAME, is a `ConfigError` that lists the shipped names.
    """
    path = Path(arg)
    if path.exists():
        return path
    shipped = shipped_configs()
    name = path.stem if path.suffix == ".toml" else path.name
    if path.parent in (Path("."), Path(COMPOSE)) and name in shipped:
        return shipped[name]
    raise ConfigError(f"{arg}: no such config file; give a TOML file, or compose/NAME.toml or NAME for a "
                      f"shipped one, NAME one of: {', '.join(shipped) or '(none shipped)'}")


def load(path: str | Path, overrides: typing.Iterable[Override] = ()) -> Config:
    """Load a TOML config file, apply `section.field=value` overrides, validate.

    An error about an overridden field names the override (`--set run.robts=3: [run] robts:
    unknown field`), one about any other field names the file.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return from_dict(data, str(path), apply_overrides(data, overrides))
