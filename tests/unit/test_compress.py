"""Compressed updates (`[learning] compress`): the wire forms, their error bounds, their sizes, the
malformed ones refused, and replicas that agree bit for bit on rounds of compressed updates."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from flowfl import config
from flowfl.errors import ConfigError, MessageError
from flowfl.learning.barrier import weights_key
from flowfl.learning.fedavg import fedavg
from flowfl.learning.scheduling import Update
from flowfl.learning.stigmergy_board import StigmergyBoard
from flowfl.wire import codec, compress
from flowfl.wire.messages import FlUpdate, Put

weights = hnp.arrays(np.float32, st.integers(1, 700), elements=st.floats(-50, 50, width=32))


def test_none_is_the_float32_form_of_before_byte_for_byte():
    w = np.linspace(-2, 2, 3040).astype(np.float32)
    old = msgpack.packb([codec.TAG_UPDATE, 17, 0.25, codec.encode_array(w)], use_bin_type=True)
    assert codec.encode_update(17, 0.25, w) == codec.encode_update(17, 0.25, w, "none")
    assert codec.decode_update(codec.encode_update(17, 0.25, w, "none"))[2].tobytes() == w.tobytes()
    assert codec.decode_update(old)[2].tobytes() == w.tobytes()


@settings(max_examples=60, deadline=None)
@given(weights)
def test_float16_is_within_half_an_ulp_of_half_precision(w):
    back = codec.roundtrip_weights(w, "float16")
    assert back.dtype == np.float32 and back.shape == w.shape
    assert np.all(np.abs(back - w) <= np.maximum(np.abs(w) * 2.0 ** -11, 2.0 ** -25))


@settings(max_examples=60, deadline=None)
@given(weights)
def test_int8_is_within_half_a_step_of_its_block(w):
    back = codec.roundtrip_weights(w, "int8")
    scales, _codes = compress.quantize_int8(w)
    step = np.repeat(scales, compress.INT8_BLOCK)[:w.size]
    assert back.dtype == np.float32 and back.shape == w.shape
    assert np.all(np.abs(back - w) <= step * 0.5 * (1 + 1e-5) + 1e-30)
    # Decoding is a pure function of the bytes: twice, the same bits.
    data = codec.encode_update(3, 0.5, w, "int8")
    assert codec.decode_update(data)[2].tobytes() == codec.decode_update(data)[2].tobytes()


def test_sizes_per_weight():
    w = np.random.default_rng(0).normal(0, 1, 3040).astype(np.float32)
    sizes = {s: len(codec.encode_update(20, 0.1, w, s)) for s in compress.SCHEMES}
    for s in compress.SCHEMES:
        assert compress.wire_bytes(3040, s) <= sizes[s] <= compress.wire_bytes(3040, s) + 64, sizes
    assert sizes["none"] / sizes["int8"] > 3.8 and sizes["none"] / sizes["float16"] > 1.95


def test_a_zero_block_and_the_largest_weight_are_exact():
    w = np.zeros(600, np.float32)
    w[300] = -3.5
    w[10] = 1.0
    back = codec.roundtrip_weights(w, "int8")
    assert back[300] == pytest.approx(-3.5, rel=1e-6) and back[10] == pytest.approx(1.0, rel=1e-6)
    assert not back[512:].any()


@pytest.mark.parametrize("form, why", [
    (["i8", 256, codec.encode_array(np.ones(1, np.float32)), codec.encode_array(np.ones(300, np.int8))], "scales for"),
    (["i8", 0, codec.encode_array(np.ones(1, np.float32)), codec.encode_array(np.ones(3, np.int8))], "block"),
    (["i8", 256, codec.encode_array(np.array([np.nan], np.float32)), codec.encode_array(np.ones(3, np.int8))],
     "finite"),
    (["i8", 256, codec.encode_array(np.array([-1.0], np.float32)), codec.encode_array(np.ones(3, np.int8))], ">= 0"),
    (["i8", 256, codec.encode_array(np.ones(1, np.float32)), codec.encode_array(np.ones(3, np.int16))], "dtype"),
    (["i8", 256, codec.encode_array(np.ones(1, np.float32))], "list of 4"),
    (["f16", codec.encode_array(np.array([np.inf], np.float16))], "not finite"),
    (["f16", codec.encode_array(np.ones(3, np.float32))], "dtype"),
    (["f32", codec.encode_array(np.ones(3, np.float32))], "list of 3"),
])
def test_malformed_forms_are_message_errors(form, why):
    data = msgpack.packb([codec.TAG_UPDATE, 5, 0.1, form], use_bin_type=True)
    with pytest.raises(MessageError, match=why):
        codec.decode_update(data)


def test_the_config_refuses_an_unknown_scheme():
    with pytest.raises(ConfigError, match="compress"):
        config.from_dict({"learning": {"mode": "flowfl", "compress": "zip"}})


def test_an_fl_update_carries_its_wire_form_and_decodes_to_its_weights():
    w = np.random.default_rng(1).normal(0, 1, 1000).astype(np.float32)
    packed = codec.encode_weights(w, "int8")
    dec = codec.decode_weights(packed, "w")
    msg = codec.decode_fl(codec.encode_fl(FlUpdate(2, 4, 20, 0.3, dec, None, packed)))
    assert isinstance(msg, FlUpdate) and msg.weights.tobytes() == dec.tobytes()
    assert len(codec.encode_fl(FlUpdate(2, 4, 20, 0.3, dec, None, packed))) < 0.3 * len(
        codec.encode_fl(FlUpdate(2, 4, 20, 0.3, w)))


@pytest.mark.parametrize("scheme", ["float16", "int8"])
def test_replicas_and_the_writer_agree_bit_for_bit_on_a_compressed_round(scheme):
    """Three writers share compressed updates of round 1; every replica, the writers included,
    receives the others' entries (in its own order) and aggregates: one model, FedAvg of the
    decoded updates, not of what the writers trained."""
    k, size = 4, 700
    rng = np.random.default_rng(5)
    boards = [StigmergyBoard(i, k, 0.75, size, compress=scheme, initial=np.zeros(size, np.float32)) for i in range(k)]
    trained = [rng.normal(0, 1, size).astype(np.float32) for _ in range(3)]
    for j in range(3):
        boards[j].put_update(1, Update(trained[j], 10 + j, 0.1))
    key = {j: weights_key(1, j) for j in range(3)}
    entries = {j: boards[j].vs.peek(key[j]) for j in range(3)}
    for i, b in enumerate(boards):
        for j in sorted(range(3), key=lambda j: (j + i) % 3):
            if j != i:
                e = entries[j]
                b.vs.receive(Put(key[j], e.value, e.timestamp, e.writer, e.sig))
    models = {b._aggregate(1, b.initial).tobytes() for b in boards}
    assert len(models) == 1
    decoded = [codec.decode_update(entries[j].value)[2] for j in range(3)]
    assert [len(b.updates(1)) for b in boards] == [3, 3, 3, 3]
    assert fedavg([(decoded[j], 10 + j) for j in range(3)]).tobytes() in models
    assert fedavg([(trained[j], 10 + j) for j in range(3)]).tobytes() not in models
