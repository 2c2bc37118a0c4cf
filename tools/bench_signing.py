"""What signed stigmergy entries cost (`[learning] sign_entries`): microseconds and bytes per entry.

    python -m tools.bench_signing
    python -m tools.bench_signing --repeat 5000 --hidden 32

For each kind of entry a Flow-FL robot writes (a barrier mark, a drop entry, an update of the
paper and of the delta model), it prints the time to sign the entry as its writer does
(`flowfl.wire.signing.Keyring.sign`: the message with the value's SHA-256, then Ed25519) and to
verify it as a replica does the first time it hears it (the verification cache bypassed), the
median of `--repeat` calls, and the encoded radio payload's size unsigned and signed. The
signature adds 66 bytes to every payload (64 and msgpack's bin8 header) whatever the entry.
"""

from __future__ import annotations

import argparse
import statistics
import time


def _median_us(fn, repeat: int) -> float:
    times = []
    for i in range(repeat):
        t0 = time.perf_counter_ns()
        fn(i)
        times.append(time.perf_counter_ns() - t0)
    return statistics.median(times) / 1000.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_signing", description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2000, help="calls timed per figure (default 2000)")
    ap.add_argument("--hidden", type=int, default=16, help="LSTM hidden size of the models (default 16)")
    args = ap.parse_args(argv)


    from flowfl.learning import model
    from flowfl.learning.barrier import READY, barrier_key, drop_key, encode_drop, weights_key
    from flowfl.wire import codec, signing
    from flowfl.wire.messages import Put

    keys = signing.RunKeys.derived("bench", 0, 60)
    writer, reader = keys.keyring(7), keys.keyring(8)
    entries = [("barrier mark", barrier_key(3, 7), READY),
               ("drop entry (3 robots)", drop_key(3, 7), encode_drop({4, 11, 52}))]
    for kind in ("paper", "delta"):
        w = model.initial_weights(0, args.hidden, kind=kind)
        entries.append((f"update, {kind} model ({w.size} weights)", weights_key(3, 7),
                        codec.encode_update(20, 0.01, w)))
    verify_raw = signing._verify.__wrapped__  # the uncached check: a replica's first hearing

    print(f"Ed25519 via PyNaCl (libsodium); median of {args.repeat} calls; K = 60 public keys")
    print(f"{'entry':34} {'value B':>8} {'sign us':>8} {'verify us':>9} {'payload B':>10} {'signed B':>9}")
    for name, key, value in entries:
        sig_us = _median_us(lambda i, key=key, value=value: writer.sign(key, 7, i + 1, value), args.repeat)
        sigs = [writer.sign(key, 7, i + 1, value) for i in range(args.repeat)]

        def verify(i, key=key, value=value, sigs=sigs):
            msg = signing.signed_message(reader.run_id, key, 7, i + 1, value)
            assert verify_raw(reader.public[7], sigs[i], msg)

        ver_us = _median_us(verify, args.repeat)
        plain = len(codec.encode_vs(Put(key, value, 1, 7)))
        signed = len(codec.encode_vs(Put(key, value, 1, 7, sigs[0])))
        print(f"{name:34} {len(value):8d} {sig_us:8.1f} {ver_us:9.1f} {plain:10d} {signed:9d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
