"""Ed25519 signatures of virtual-stigmergy entries (`[learning] sign_entries`).

Every entry a robot writes carries its writer's signature over

    (run id, key, writer, Lamport timestamp, SHA-256 of the value)

made by the writer when it writes (`Keyring.sign`), and every replica checks it before it merges
the entry (`Keyring.verify`, through `flowfl.learning.entry_checks`). Relays forward the entry as
they hold it, signature included, and never sign it again: a robot cannot write an entry that
names another writer, change a value, move a timestamp, or bring an entry from another run (the
run id is signed, and each run has its own keys).

Keys: one Ed25519 key pair per robot. `RunKeys.fresh` makes them from `os.urandom` when the run's
credentials are written (`flowfl.procs.credentials`): robot N's credentials file holds its own
private key and every robot's public key (`Keyring.to_json`). `RunKeys.derived` makes them from
the run's name and seed, for the one-process replay (which plays every robot, so it holds every
key anyway) and tests: a signature is 64 bytes whatever the key, so payload sizes, radio timing
and every output of a replay are those of the live run.

FL with a server (`flowfl.learning.fl_server`) uses the same keys for the robots' updates: robot N
signs each update it sends over (run id, `FL_UPDATE_KEY`, round, N, SHA-256 of the update's sample
count and weights, `update_value`), and the server, whose credentials file holds every public key
and no private one, checks it before it accepts the update (`Keyring.sign_update`,
`Keyring.verify_update`).

The primitives are libsodium's, through PyNaCl (`nacl.signing`); nothing here is home-made crypto.
libsodium verifies an Ed25519 signature in about half the time OpenSSL takes through the
`cryptography` package on our machines (`python -m tools.bench_signing`), and a replica verifies
every entry of the swarm once. Ed25519 signatures are deterministic, so both give the same bytes.
"""

from __future__ import annotations

import functools
import hashlib
import os
import struct
from dataclasses import dataclass, field

import numpy as np
from nacl.exceptions import BadSignatureError
from nacl.signing import SigningKey, VerifyKey

from flowfl.errors import ConfigError

#: Bytes of an Ed25519 signature.
SIG_BYTES = 64
#: Bytes of an Ed25519 key (private seed or public key).
KEY_BYTES = 32
#: Prefix of every signed message: a signature of flowfl entries means nothing anywhere else.
DOMAIN = b"flowfl stigmergy entry v1\0"

_U64 = struct.Struct(">QQ")

#: The key an FL update's signature is made under (no stigmergy key has this form).
FL_UPDATE_KEY = "fl-update"


def signed_message(run_id: str, key: str, writer: int, timestamp: int, value: bytes) -> bytes | None:
    """The bytes a writer signs for one entry (None: writer or timestamp not a 64-bit natural)."""
    if not (0 <= writer < 1 << 64 and 0 <= timestamp < 1 << 64):
        return None
    run, k = run_id.encode(), key.encode()
    return b"".join((DOMAIN, struct.pack(">I", len(run)), run, struct.pack(">I", len(k)), k,
                     _U64.pack(writer, timestamp), hashlib.sha256(value).digest()))


def update_value(n_samples: int, weights: np.ndarray) -> bytes | None:
    """The bytes an FL update's signature covers: its sample count (8 bytes) and its float32 weights
    as sent (None: the count is not a 64-bit natural)."""
    if isinstance(n_samples, bool) or not isinstance(n_samples, int) or not 0 <= n_samples < 1 << 64:
        return None
    return struct.pack(">Q", n_samples) + np.ascontiguousarray(weights, dtype="<f4").tobytes()


@functools.lru_cache(maxsize=1024)
def _public_key(public: bytes) -> VerifyKey:
    return VerifyKey(public)


@functools.lru_cache(maxsize=8192)
def _verify(public: bytes, sig: bytes, message: bytes) -> bool:
    """Whether `sig` is `public`'s signature of `message` (cached: a replay's K replicas check each entry once)."""
    try:
        _public_key(public).verify(message, sig)
    except (BadSignatureError, ValueError):
        return False
    return True


def _public_of(private: bytes) -> bytes:
    return bytes(SigningKey(private).verify_key)


@dataclass(frozen=True)
class Keyring:
    """What one robot holds: the run id, every robot's public key, and its own private key."""

    run_id: str
    public: tuple[bytes, ...]
    """Robot i's raw public key at index i."""
    robot: int | None = None
    """Whose private key `private` is (None: verify only)."""
    private: bytes | None = field(default=None, repr=False)
    _signer: SigningKey | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.private is not None:
            object.__setattr__(self, "_signer", SigningKey(self.private))

    def sign(self, key: str, writer: int, timestamp: int, value: bytes) -> bytes:
        """This robot's signature of the entry it writes under `key`."""
        if self._signer is None or writer != self.robot:
            raise ValueError(f"robot {self.robot} holds no private key to sign as writer {writer}")
        message = signed_message(self.run_id, key, writer, timestamp, value)
        if message is None:
            raise ValueError(f"cannot sign an entry with writer {writer}, timestamp {timestamp}")
        return self._signer.sign(message).signature

    def verify(self, key: str, writer: int, timestamp: int, value: bytes, sig: bytes) -> bool:
        """Whether `sig` is robot `writer`'s signature of this entry in this run."""
        if not isinstance(sig, bytes) or len(sig) != SIG_BYTES or not 0 <= writer < len(self.public):
            return False
        message = signed_message(self.run_id, key, writer, timestamp, value)
        return message is not None and _verify(self.public[writer], sig, message)

    def sign_update(self, round_: int, n_samples: int, weights: np.ndarray) -> bytes:
        """This robot's signature of the FL update it sends for round `round_`."""
        value = update_value(n_samples, weights)
        if value is None:
            raise ValueError(f"cannot sign an update of {n_samples!r} samples")
        if self.robot is None:
            raise ValueError("this keyring only verifies: it holds no private key")
        return self.sign(FL_UPDATE_KEY, self.robot, round_, value)

    def verify_update(self, writer: int, round_: int, n_samples: int, weights: np.ndarray, sig: bytes | None) -> bool:
        """Whether `sig` is robot `writer`'s signature of this FL update in this run."""
        if not isinstance(weights, np.ndarray) or weights.dtype != np.dtype("<f4"):
            return False
        value = update_value(n_samples, weights)
        return value is not None and self.verify(FL_UPDATE_KEY, writer, round_, value, sig)

    def verifier(self) -> Keyring:
        """The same run's public keys without this robot's private key (the FL server's)."""
        return Keyring(self.run_id, self.public)

    def to_json(self) -> dict:
        """The `signing` field of a credentials file (hex keys)."""
        d: dict = {"run_id": self.run_id, "public_keys": [p.hex() for p in self.public]}
        if self.private is not None:
            d["robot"], d["private_key"] = self.robot, self.private.hex()
        return d

    @classmethod
    def from_json(cls, d: object, source: str) -> Keyring:
        """A keyring from a credentials file's `signing` field; ConfigError names `source`."""
        def bad(what: str) -> ConfigError:
            return ConfigError(f"{source}: field 'signing' {what}: copy the file again from the run directory")

        if not isinstance(d, dict) or not isinstance(d.get("run_id"), str) or not d["run_id"]:
            raise bad("has no run_id")
        keys = d.get("public_keys")
        if not isinstance(keys, list) or not keys:
            raise bad("has no public_keys")
        try:
            public = tuple(bytes.fromhex(p) for p in keys)
            private = bytes.fromhex(d["private_key"]) if "private_key" in d else None
        except (TypeError, ValueError):
            raise bad("holds a key that is not hex") from None
        if any(len(p) != KEY_BYTES for p in public) or (private is not None and len(private) != KEY_BYTES):
            raise bad(f"holds a key that is not {KEY_BYTES} bytes")
        robot = d.get("robot")
        if private is not None:
            if isinstance(robot, bool) or not isinstance(robot, int) or not 0 <= robot < len(public):
                raise bad("has a private key but no robot id of the run")
            if _public_of(private) != public[robot]:
                raise bad(f"holds a private key that is not robot {robot}'s")
        return cls(d["run_id"], public, robot if private is not None else None, private)


@dataclass(frozen=True)
class RunKeys:
    """Every robot's key pair of one run (made by the credentials step, or derived for a replay)."""

    run_id: str
    private: tuple[bytes, ...] = field(repr=False)

    @classmethod
    def fresh(cls, run: str, k: int) -> RunKeys:
        """New random keys and a random run id (the live run's credentials step)."""
        return cls(f"{run}/{os.urandom(8).hex()}", tuple(os.urandom(KEY_BYTES) for _ in range(k)))

    @classmethod
    def derived(cls, run: str, seed: int, k: int) -> RunKeys:
        """Keys that are a function of the run's name and seed (replay and tests; not secret)."""
        def h(*parts: object) -> bytes:
            return hashlib.sha256("\0".join(map(str, ("flowfl signing", run, seed, *parts))).encode()).digest()

        return cls(f"{run}/derived-{h('run').hex()[:16]}", tuple(h("robot", i) for i in range(k)))

    def public(self) -> tuple[bytes, ...]:
        return tuple(_public_of(p) for p in self.private)

    def keyring(self, robot: int) -> Keyring:
        """Robot `robot`'s keyring: its private key and every public key."""
        return Keyring(self.run_id, self.public(), robot, self.private[robot])

    def keyrings(self) -> list[Keyring]:
        """Every robot's keyring, public keys computed once."""
        public = self.public()
        return [Keyring(self.run_id, public, i, p) for i, p in enumerate(self.private)]
