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
    assert frames[0] == P.PUSH
    # The arrays are the frames themselves: sent without a copy.
    assert any(isinstance(f, np.ndarray) and np.shares_memory(f, GRADS["bias"]) for f in frames)
    msg = P.decode_request(as_bytes(frames), SPEC)
    assert isinstance(msg, P.Push)
    assert (msg.seq, msg.role, msg.worker_id, msg.base_version, msg.frames) == (
        7, "a3c", "a3c-0", 41, 120)
    assert msg.episodes == [EP]
    for name, arr in GRADS.items():
        np.testing.assert_array_equal(msg.grads[name], arr)
        assert msg.grads[name].dtype == np.float32
        assert not msg.grads[name].flags.writeable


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


def test_stats_round_trip_is_plain_json():
    P.decode_stats_request(as_bytes(P.encode_stats_request()))
    frames = P.encode_stats_reply({"version": 3, "roles": {}})
    assert json.loads(frames[1]) == {"version": 3, "roles": {}}
    assert P.decode_stats_reply(frames) == {"version": 3, "roles": {}}
    with pytest.raises(P.ProtocolError, match="JSON"):
        P.decode_stats_reply([P.STATS_REPLY, b"{nope"])


def _push_frames(**header_changes):
    frames = as_bytes(P.encode_push(1, "a3c", "w", 0, GRADS))
    header = msgpack.unpackb(frames[1])
    header.update(header_changes)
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
    (lambda f: f[:-1], "2 tensors but 1 buffers"),
    (lambda f: [*f[:-1], f[-1][:-4]], "buffer of 4 bytes"),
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
