"""The wire protocol: round trips of every kind, zero-copy decoding, refusal of bad frames."""
from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from parameter_server import protocol as P
from parameter_server.client import reconnect_backoff

GRADS = {"conv.w": np.arange(24, dtype=np.float32).reshape(2, 3, 4),
         "bias": np.array([0.5, -1.5], dtype=np.float32)}
SPEC = P.spec_of(GRADS)
EP = {"reward": -1.0, "length": 37, "result": "loss", "suicide": True, "frames": 37}


def as_bytes(frames):
    """What a receiver gets: every frame as bytes (as recv_multipart(copy=True) gives)."""
    return [f.tobytes() if isinstance(f, np.ndarray) else bytes(f) for f in frames]


def test_push_round_trip_keeps_every_field_and_array():
    frames = P.encode_push(7, "a3c", "a3c-0", 41, GRADS, frames=120, episodes=[EP])
    # kind, header and ONE buffer holding the tensors back to back in the header's order.
    assert frames[0] == P.PUSH and len(frames) == 3
    assert frames[2].nbytes == 4 * sum(a.size for a in GRADS.values())
    msg = P.decode_request(as_bytes(frames), SPEC)
    assert isinstance(msg, P.Push)
    assert (msg.seq, msg.role, msg.worker_id, msg.base_version, msg.frames) == (
        7, "a3c", "a3c-0", 41, 120)
    assert msg.episodes == [EP] and msg.want_weights is True
    for name, arr in GRADS.items():
        np.testing.assert_array_equal(msg.grads[name], arr)
        assert msg.grads[name].dtype == np.float32
        assert not msg.grads[name].flags.writeable
    # The whole buffer is there too, read-only, and the named arrays are views of it.
    np.testing.assert_array_equal(msg.flat, np.concatenate([a.ravel() for a in GRADS.values()]))
    assert not msg.flat.flags.writeable
    assert all(np.shares_memory(msg.flat, g) for g in msg.grads.values())


def test_a_packed_vector_is_sent_as_it_is():
    layout = P.TensorLayout(SPEC.items())
    vector = np.arange(layout.size, dtype=np.float32)
    frames = P.encode_weights(1, 3, P.Packed(layout, vector))
    assert frames[2] is vector  # no copy: ZeroMQ sends this memory
    reply = P.decode_reply(as_bytes(frames), layout)
    np.testing.assert_array_equal(reply.weights["bias"], [24.0, 25.0])
    assert reply.weights["conv.w"].shape == (2, 3, 4)
    one = {"only": np.ones((2, 2), np.float32)}
    assert np.shares_memory(P.encode_push(1, "a3c", "w", 0, one)[2], one["only"])
    with pytest.raises(P.ProtocolError, match="1-D C-contiguous float32"):
        P.Packed(layout, vector[:-1])
    with pytest.raises(P.ProtocolError, match="1-D C-contiguous float32"):
        P.Packed(layout, vector.astype(np.float64))


def test_want_weights_travels_and_defaults_to_true():
    ack_only = P.decode_request(as_bytes(P.encode_push(1, "a3c", "w", 0, GRADS,
                                                       want_weights=False)), SPEC)
    assert ack_only.want_weights is False
    # A header without the field (the documented default) asks for the weights.
    assert P.decode_request(_push_frames(want_weights=None, _drop=("want_weights",)),
                            SPEC).want_weights is True
    with pytest.raises(P.ProtocolError, match="'want_weights' must be a boolean"):
        P.decode_request(_push_frames(want_weights=1), SPEC)


def test_tensors_in_another_order_decode_by_name():
    reordered = dict(reversed(list(GRADS.items())))
    msg = P.decode_request(as_bytes(P.encode_push(1, "a3c", "w", 0, reordered)),
                           P.TensorLayout(SPEC.items()))
    assert list(msg.grads) == ["bias", "conv.w"]  # the message's order, checked by name
    for name, arr in GRADS.items():
        np.testing.assert_array_equal(msg.grads[name], arr)
    np.testing.assert_array_equal(msg.flat[:2], GRADS["bias"])


def test_an_older_peer_is_told_the_version_mismatch():
    for old in (1, 2, 3):  # 2 had no epochs, 3 no training clocks in its weights replies
        with pytest.raises(P.ProtocolError,
                           match=f"protocol version {old}, this side speaks 4"):
            P.decode_request(_push_frames(v=old), SPEC)


def test_tensor_layout_offsets_views_and_refusals():
    layout = P.TensorLayout([("a", (2, 3)), ("b", ()), ("c", (0, 4)), ("d", (4,))])
    assert (layout.offsets, layout.sizes, layout.size) == ((0, 6, 7, 7), (6, 1, 0, 4), 11)
    views = layout.views(np.arange(11, dtype=np.float32))
    assert views["b"].shape == () and float(views["b"]) == 6.0
    np.testing.assert_array_equal(views["d"], [7, 8, 9, 10])
    assert layout == P.TensorLayout.of(dict(layout.spec)) and P.TensorLayout.of(layout) is layout
    assert layout != P.TensorLayout([("d", (4,)), ("a", (2, 3)), ("b", ()), ("c", (0, 4))])
    with pytest.raises(P.ProtocolError, match="appears twice"):
        P.TensorLayout([("a", (1,)), ("a", (2,))])
    with pytest.raises(P.ProtocolError, match="invalid shape"):
        P.TensorLayout([("a", (1, -1))])


def test_decoded_arrays_view_the_received_buffer():
    frames = as_bytes(P.encode_weights(1, 3, GRADS))
    buf = bytearray(frames[2])
    frames[2] = buf
    reply = P.decode_reply(frames, SPEC)
    buf[0:4] = np.float32(99.0).tobytes()  # changing the frame shows through: no copy was made
    assert reply.weights["conv.w"].flat[0] == 99.0


@pytest.mark.parametrize("frames, cls, fields", [
    (P.encode_hello(1, "demonstrator", "d-3", have_version=5, meta={"pid": 9}), P.Hello,
     {"role": "demonstrator", "worker_id": "d-3", "have_version": 5, "meta": {"pid": 9},
      "protocol": P.PROTOCOL_VERSION}),
    (P.encode_pull(2, "a3c", "w", 11), P.Pull, {"have_version": 11}),
    (P.encode_heartbeat(3, "evaluator", "e"), P.Heartbeat, {"role": "evaluator"}),
    (P.encode_report(4, "a3c", "w", [EP], frames=9), P.Report, {"episodes": [EP], "frames": 9}),
])
def test_request_round_trips(frames, cls, fields):
    msg = P.decode_request(as_bytes(frames), SPEC)
    assert isinstance(msg, cls)
    for key, value in fields.items():
        assert getattr(msg, key) == value


def test_reply_round_trips():
    welcome = P.decode_reply(as_bytes(P.encode_weights(1, 5, GRADS, P.WELCOME)), SPEC)
    assert isinstance(welcome, P.WeightsReply) and welcome.version == 5 and welcome.seq == 1
    with_w = P.decode_reply(as_bytes(P.encode_push_reply(2, True, None, 6, GRADS)), SPEC)
    assert with_w.accepted and with_w.reason is None and with_w.version == 6
    np.testing.assert_array_equal(with_w.weights["bias"], GRADS["bias"])
    without = P.decode_reply(as_bytes(P.encode_push_reply(3, False, "stale", 6)), SPEC)
    assert (without.accepted, without.reason, without.weights) == (False, "stale", None)
    assert P.decode_reply(as_bytes(P.encode_up_to_date(4, 6))) == P.UpToDate(6, 4)
    assert P.decode_reply(as_bytes(P.encode_ack(5, 6))) == P.Ack(6, 5)
    assert P.decode_reply(as_bytes(P.encode_error(6, "bad"))) == P.ErrorReply("bad", 6)


def test_weights_replies_say_how_far_the_run_has_trained():
    weights = P.decode_reply(as_bytes(P.encode_weights(1, 5, GRADS, trained=(61.5, 9000))), SPEC)
    assert (weights.trained_s, weights.trained_frames) == (61.5, 9000)
    push = P.decode_reply(as_bytes(P.encode_push_reply(2, True, None, 6, GRADS, 7,
                                                       trained=(3, 12))), SPEC)
    assert (push.trained_s, push.trained_frames, push.epoch) == (3.0, 12, 7)
    default = P.decode_reply(as_bytes(P.encode_push_reply(3, False, "stale", 6)), SPEC)
    assert (default.trained_s, default.trained_frames) == (0.0, 0)
    for bad in ((float("nan"), 0), (-1.0, 0), (0.0, -5)):
        with pytest.raises(P.ProtocolError, match="trained must be a finite time"):
            P.encode_weights(1, 5, GRADS, trained=bad)


@pytest.mark.parametrize("field, value, message", [
    ("trained_s", float("inf"), "'trained_s' must be a finite number >= 0"),
    ("trained_s", -0.5, "'trained_s' must be a finite number >= 0"),
    ("trained_s", True, "'trained_s' must be a finite number >= 0"),
    ("trained_s", None, "'trained_s' must be a finite number >= 0"),
    ("trained_frames", -1, "'trained_frames' = -1 is below 0"),
    ("trained_frames", 1.5, "'trained_frames' must be an integer"),
])
def test_a_weights_reply_with_a_bad_training_clock_is_refused(field, value, message):
    for frames in (P.encode_weights(1, 5, GRADS), P.encode_push_reply(2, True, None, 6, GRADS)):
        frames = as_bytes(frames)
        header = msgpack.unpackb(frames[1])
        header[field] = value
        frames[1] = msgpack.packb(header)
        with pytest.raises(P.ProtocolError, match=message):
            P.decode_reply(frames, SPEC)


def test_stats_round_trip_is_plain_json():
    P.decode_stats_request(as_bytes(P.encode_stats_request()))
    frames = P.encode_stats_reply({"version": 3, "roles": {}})
    assert json.loads(frames[1]) == {"version": 3, "roles": {}}
    assert P.decode_stats_reply(frames) == {"version": 3, "roles": {}}
    with pytest.raises(P.ProtocolError, match="JSON"):
        P.decode_stats_reply([P.STATS_REPLY, b"{nope"])


def _push_frames(_drop=(), **header_changes):
    frames = as_bytes(P.encode_push(1, "a3c", "w", 0, GRADS))
    header = msgpack.unpackb(frames[1])
    header.update(header_changes)
    for key in _drop:
        del header[key]
    frames[1] = msgpack.packb(header)
    return frames


@pytest.mark.parametrize("mutate, match", [
    (lambda f: [b"\x7f", *f[1:]], "unknown message kind"),
    (lambda f: [P.WEIGHTS, *f[1:]], "not a request"),
    (lambda f: f[:1], "at least 2"),
    (lambda f: [f[0], b"\xc1", *f[2:]], "not valid msgpack"),
    (lambda f: [f[0], msgpack.packb([1, 2]), *f[2:]], "expected a map"),
    (lambda f: _push_frames(v=99), "protocol version 99"),
    (lambda f: _push_frames(seq="1"), "'seq' must be an integer"),
    (lambda f: _push_frames(role=""), "'role'"),
    (lambda f: _push_frames(base_version=-2), "below 0"),
    (lambda f: f[:-1], "2 tensors, which travel in one buffer, but 0 buffers came"),
    (lambda f: [*f, f[-1]], "but 2 buffers came"),
    (lambda f: [*f[:-1], f[-1][:-4]],
     "buffer of 100 bytes, the tensors 26 float32 values need 104"),
    (lambda f: _push_frames(tensors=[]), "names no tensors but 1 buffers"),
    (lambda f: _push_frames(tensors="x"), "must be a list"),
    (lambda f: _push_frames(tensors=[["conv.w", "float32"], ["bias", "float32", [2]]]),
     "not \\[name, dtype, shape\\]"),
    (lambda f: _push_frames(tensors=[["conv.w", "float32", [2, 3, True]],
                                     ["bias", "float32", [2]]]), "invalid shape"),
    (lambda f: _push_frames(tensors=[["conv.w", "float64", [2, 3, 4]], ["bias", "float32", [2]]]),
     "dtype 'float64'"),
    (lambda f: _push_frames(tensors=[["conv.w", "float32", [4, 3, 2]], ["bias", "float32", [2]]]),
     "expected \\(2, 3, 4\\)"),
    (lambda f: _push_frames(tensors=[["conv.w", "float32", [2, 3, 4]], ["other", "float32", [2]]]),
     "missing \\['bias'\\]"),
    (lambda f: _push_frames(tensors=[["conv.w", "float32", [2, 3, 4]], ["conv.w", "float32", [2]]]),
     "appears twice"),
    (lambda f: _push_frames(tensors=[["conv.w", "float32", [2, -3, 4]], ["bias", "float32", [2]]]),
     "invalid shape"),
    (lambda f: _push_frames(episodes=[dict(EP, result="draw")]), "'result'"),
    (lambda f: _push_frames(episodes=[dict(EP, reward=float("nan"))]), "finite number"),
    (lambda f: _push_frames(episodes=[dict(EP, length=-1)]), "'length'"),
    (lambda f: _push_frames(episodes=[dict(EP, suicide=1)]), "'suicide'"),
    (lambda f: _push_frames(episodes=[dict(EP, suicide_blast="no")]), "'suicide_blast'"),
    (lambda f: _push_frames(episodes=[dict(EP, lapse=1.5)]), "'lapse' must be a number in"),
    (lambda f: _push_frames(episodes=[dict(EP, lapse=float("nan"))]), "'lapse' must be a"),
    (lambda f: _push_frames(episodes=[dict(EP, lapse=True)]), "'lapse' must be a number in"),
])
def test_bad_requests_are_refused_with_a_reason(mutate, match):
    with pytest.raises(P.ProtocolError, match=match):
        P.decode_request(mutate(as_bytes(P.encode_push(1, "a3c", "w", 0, GRADS))), SPEC)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_gradients_are_refused_and_attributed(bad):
    grads = {k: v.copy() for k, v in GRADS.items()}
    grads["bias"][1] = bad
    with pytest.raises(P.ProtocolError, match="non-finite.*'bias'") as info:
        P.decode_request(as_bytes(P.encode_push(8, "demonstrator", "d-1", 0, grads)), SPEC)
    assert (info.value.kind, info.value.seq, info.value.role, info.value.worker_id) == (
        P.PUSH, 8, "demonstrator", "d-1")


@settings(max_examples=150, deadline=None)
@given(size=st.integers(1, 3000), data=st.data())
def test_one_sum_finds_every_nan_and_inf_wherever_it_is(size, data):
    # The sum runs in SIMD lanes and a scalar tail; a bad value in any lane or the tail, and
    # +Inf and -Inf together (whose sum is NaN), must all be found.
    vector = np.random.default_rng(size).standard_normal(size).astype(np.float32)
    bad = data.draw(st.lists(st.tuples(st.integers(0, size - 1),
                                       st.sampled_from([np.nan, np.inf, -np.inf])),
                             min_size=1, max_size=3))
    for i, value in bad:
        vector[i] = value
    assert P.all_finite(vector) is False
    half = size // 2
    layout = P.TensorLayout([("a", (half,)), ("b", (size - half,))])
    first_bad = "a" if min(i for i, _ in bad) < half else "b"
    frames = as_bytes(P.encode_push(1, "a3c", "w", 0, P.Packed(layout, vector)))
    with pytest.raises(P.ProtocolError, match=f"non-finite.*'{first_bad}'"):
        P.decode_request(frames, layout)


def test_finite_values_whose_sum_overflows_are_still_accepted():
    # float32 sums of values near the top of the range overflow to Inf; every element is
    # finite, so the exact scan that follows accepts them (the push is judged by its elements).
    huge = np.full(1000, 3e38, np.float32)
    assert not np.isfinite(np.einsum("i->", huge))
    assert P.all_finite(huge) is True
    msg = P.decode_request(as_bytes(P.encode_push(1, "a3c", "w", 0, {"h": huge})),
                           {"h": (1000,)})
    assert msg.grads["h"][0] == np.float32(3e38)
    assert P.all_finite(np.zeros(0, np.float32)) is True


def test_non_finite_weights_are_refused_by_the_worker_side():
    weights = {k: v.copy() for k, v in GRADS.items()}
    weights["conv.w"][0, 0, 0] = np.nan
    with pytest.raises(P.ProtocolError, match="non-finite"):
        P.decode_reply(as_bytes(P.encode_weights(1, 2, weights)), SPEC)


def test_replies_and_requests_do_not_mix():
    with pytest.raises(P.ProtocolError, match="not a reply"):
        P.decode_reply(as_bytes(P.encode_pull(1, "a3c", "w", 0)))
    with pytest.raises(P.ProtocolError, match="carries no buffers"):
        P.decode_request(as_bytes(P.encode_pull(1, "a3c", "w", 0)) + [b"\0" * 4])
    with pytest.raises(P.ProtocolError, match="STATS_REQUEST"):
        P.decode_stats_request(as_bytes(P.encode_pull(1, "a3c", "w", 0)))


def test_encoders_refuse_what_the_server_would_refuse():
    with pytest.raises(P.ProtocolError, match="float32"):
        P.encode_push(1, "a3c", "w", 0, {"x": np.zeros(3, np.float64)})
    with pytest.raises(P.ProtocolError, match="role"):
        P.encode_push(1, "", "w", 0, GRADS)
    with pytest.raises(P.ProtocolError, match="'result'"):
        P.encode_report(1, "a3c", "w", [dict(EP, result="?")])


def test_torch_tensors_encode_without_conversion_by_the_caller():
    torch = pytest.importorskip("torch")
    msg = P.decode_request(as_bytes(P.encode_push(1, "a3c", "w", 0,
                                                  {"t": torch.ones(2, 2)})))
    np.testing.assert_array_equal(msg.grads["t"], np.ones((2, 2), np.float32))


@settings(max_examples=40, deadline=None)
@given(shapes=st.lists(st.lists(st.integers(0, 5), max_size=4), min_size=1, max_size=5),
       seed=st.integers(0, 2**31))
def test_any_float32_tensors_round_trip(shapes, seed):
    rng = np.random.default_rng(seed)
    tensors = {f"t{i}": rng.standard_normal(s).astype(np.float32) for i, s in enumerate(shapes)}
    reply = P.decode_reply(as_bytes(P.encode_weights(1, 9, tensors)), P.spec_of(tensors))
    assert list(reply.weights) == list(tensors)
    for name, arr in tensors.items():
        np.testing.assert_array_equal(reply.weights[name], arr)


def test_reconnect_backoff_grows_is_capped_and_jittered():
    import random
    rng = random.Random(0)
    delays = [reconnect_backoff(a, base_s=0.1, max_s=2.0, rng=rng) for a in range(12)]
    for attempt, d in enumerate(delays):
        nominal = min(2.0, 0.1 * 2 ** attempt)
        assert nominal * 0.5 <= d <= nominal
    assert max(delays) <= 2.0
    with pytest.raises(ValueError):
        reconnect_backoff(-1)


VALID = [P.encode_push(1, "a3c", "w", 3, GRADS, 5, [EP]), P.encode_weights(2, 4, GRADS),
         P.encode_push_reply(3, True, None, 4, GRADS), P.encode_hello(4, "a3c", "w"),
         P.encode_report(5, "a3c", "w", [EP], 3), P.encode_ack(6, 1)]


@settings(max_examples=300, deadline=None)
@given(which=st.integers(0, len(VALID) - 1), frame=st.integers(0, 20), pos=st.integers(0, 10**6),
       byte=st.integers(0, 255), cut=st.booleans())
def test_corrupted_frames_raise_only_protocol_errors(which, frame, pos, byte, cut):
    frames = as_bytes(VALID[which])
    i = frame % len(frames)
    data = bytearray(frames[i])
    if cut:
        data = data[:pos % (len(data) + 1)]
    elif data:
        data[pos % len(data)] = byte
    frames[i] = bytes(data)
    for decode in (lambda f: P.decode_request(f, SPEC), lambda f: P.decode_reply(f, SPEC)):
        try:
            decode(frames)
        except P.ProtocolError:
            pass  # refused with a reason; any other exception type is a decoder bug


@settings(max_examples=100, deadline=None)
@given(frames=st.lists(st.binary(max_size=64), max_size=5))
def test_arbitrary_bytes_raise_only_protocol_errors(frames):
    for decode in (P.decode_request, P.decode_reply, P.decode_stats_request,
                   P.decode_stats_reply):
        try:
            decode(frames)
        except P.ProtocolError:
            pass


def test_an_episode_report_may_carry_the_blast_only_suicide_count():
    # Issue 8 item 3: workers report both counts; older workers send only "suicide".
    both = dict(EP, suicide_blast=False)
    assert P.validate_episode(both) == both
    assert P.validate_episode(EP) == EP
