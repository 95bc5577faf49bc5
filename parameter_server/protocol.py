"""The wire protocol shared by the parameter server and the workers (one module, both sides).

## Frames
Every message is a multipart ZeroMQ message::

    [kind (1 byte), msgpack header (map)]                  # no tensors
    [kind (1 byte), msgpack header (map), tensor buffer]   # tensors

The header always carries ``"v"`` (``PROTOCOL_VERSION``) and ``"seq"`` (the request number the
client chose; a reply repeats it so a client can drop a late reply to an earlier request).
Requests also carry ``"role"`` and ``"wid"`` (worker id), so the server can track a worker even
when it was restarted and never saw that worker's ``HELLO``. When a message holds tensors, the
header's ``"tensors"`` is a list of ``[name, dtype, shape]`` and the one buffer frame holds those
tensors back to back in that order, each C-contiguous little-endian float32 (so the buffer is
the sum of their sizes). One buffer rather than one per tensor (protocol 1) because both ends
hold the tensors as one flat vector: the server's weights snapshot goes out as it is (no copy),
and a gradient in the server's layout is handed to Adam as received (no copy on the server,
which is the one serial stage of training; the packing copy happens in each worker).
Buffers are sent with ``copy=False`` and decoded as read-only numpy views of the received
frame (no copy).

## Kinds (``worker -> server`` requests, ``server -> worker`` replies)
| request | header fields | reply |
|---|---|---|
| ``HELLO`` | ``protocol``, ``have_version``, ``meta`` (flat, bounded: ``validate_meta``) | ``WELCOME`` (version + weights, trained) |
| ``PUSH`` | ``epoch``, ``base_version``, ``frames``, ``episodes``, ``want_weights``; gradients | ``PUSH_REPLY`` |
| ``PULL`` | ``epoch``, ``have_version`` | ``WEIGHTS`` (version + weights, trained) or ``UP_TO_DATE`` |
| ``HEARTBEAT`` | (none) | ``ACK`` |
| ``REPORT`` | ``episodes``, ``frames`` | ``ACK`` |
| any malformed request | | ``ERROR`` (``reason``) |

``PUSH_REPLY`` holds ``accepted``, ``reason`` (why a push was refused: ``"stale"``,
``"non-finite"``, ...; ``None`` when accepted), ``version`` and the current weights only when the
push asked for them and the pushing worker's ``base_version`` differs from the server's version.
Every reply that can carry weights (``WELCOME``, ``WEIGHTS``, ``PUSH_REPLY``) also says how far
the run has trained: ``trained_s`` (the server's uptime, resumed sessions included) and
``trained_frames`` (env frames, all roles), the clocks a worker's schedules run on (the
opponent lapse's; the learning rate's decay runs on the same two at the server).
A client numbers its requests upwards (``seq``), so a PUSH whose ``seq`` is not above the last
PUSH the server handled from that worker since its HELLO is a duplicate: refused as
``"duplicate"``, never applied twice (a new client of the same worker says HELLO first).
``want_weights`` (a boolean, default true when absent) lets a pusher ask for an acknowledgement
only: 1.2 MB fewer per update for a worker that does not need the new weights after every push
(it can PULL them when it does, and a PULL sends nothing when it is up to date).

## Epochs
Every server process draws a random ``epoch`` (a positive 63-bit integer) when it starts; every
reply carries it, and PUSH and PULL carry the epoch of the weights they were computed on (the
one the client last received; 0 before any). Version numbers alone cannot tell two server
lifetimes apart: a server resumed from an older checkpoint counts the same versions again. So
a PUSH of another epoch is refused as ``"epoch"`` (with the new weights when it asked for
them), and a PULL of another epoch is answered with the weights whatever its version says.

The stats socket is separate: a ``STATS_REQUEST`` (kind byte, then a header) is answered by
``[STATS_REPLY, JSON text]``; the JSON is the server's snapshot (see ``parameter_server.stats``).

## Roles
A fixed set, ``ROLES``: ``a3c`` and ``demonstrator`` (the paper's, ``TRAINING_ROLES``),
``evaluator`` and ``observer`` (tools that read weights or report games). Any other role is refused when
decoded, so a client cannot make the server grow a new role (and a new metrics column).

## Episode reports
``{"reward": float, "length": int, "result": "win"|"tie"|"loss", "suicide": bool,
"frames": int}`` and optionally ``"suicide_blast": bool``; other keys are ignored. Validated
by ``validate_episode``. ``suicide`` is the paper's count (a death caused by the agent's own
earlier bomb: its blast, or its flames walked into later), ``suicide_blast`` the narrower one
(its own blast on the explosion step).

## Errors
Every ``decode_*`` validates the kind, protocol version, header types, buffer count, dtypes,
shapes, sizes (against an expected tensor spec when one is given) and finiteness, and raises
``ProtocolError(reason)`` before anything is used.

Finiteness is checked with one float32 sum of squares over the whole buffer: NaN and Inf
propagate through squares and addition (NaN + x = NaN, Inf + finite = Inf), so a finite sum
proves every element finite, and it is the squared L2 norm, which a decoded PUSH carries
(``Push.norm``) so that the server can cap it at no extra cost. A sum of finite values can
itself overflow to Inf (elements beyond ~1.8e19); only then is each tensor scanned exactly, so
such a push is judged by its elements (its norm computed in float64), and a genuine NaN/Inf is
named by tensor.
"""
from __future__ import annotations

import functools
import json
import math
import sys
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import msgpack
import numpy as np

PROTOCOL_VERSION = 4

# Message kinds: one byte each (zguide style), so a router can dispatch on frame 0 alone.
HELLO = b"\x01"
WELCOME = b"\x02"
PUSH = b"\x03"
PUSH_REPLY = b"\x04"
PULL = b"\x05"
WEIGHTS = b"\x06"
UP_TO_DATE = b"\x07"
HEARTBEAT = b"\x08"
REPORT = b"\x09"
ACK = b"\x0a"
ERROR = b"\x0b"
STATS_REQUEST = b"\x10"
STATS_REPLY = b"\x11"

KIND_NAMES: dict[bytes, str] = {
    HELLO: "HELLO", WELCOME: "WELCOME", PUSH: "PUSH", PUSH_REPLY: "PUSH_REPLY", PULL: "PULL",
    WEIGHTS: "WEIGHTS", UP_TO_DATE: "UP_TO_DATE", HEARTBEAT: "HEARTBEAT", REPORT: "REPORT",
    ACK: "ACK", ERROR: "ERROR", STATS_REQUEST: "STATS_REQUEST", STATS_REPLY: "STATS_REPLY",
}
REQUEST_KINDS = frozenset({HELLO, PUSH, PULL, HEARTBEAT, REPORT})
REPLY_KINDS = frozenset({WELCOME, PUSH_REPLY, WEIGHTS, UP_TO_DATE, ACK, ERROR})

ROLE_A3C = "a3c"
ROLE_DEMONSTRATOR = "demonstrator"
ROLE_EVALUATOR = "evaluator"
ROLE_OBSERVER = "observer"
ROLES = (ROLE_A3C, ROLE_DEMONSTRATOR, ROLE_EVALUATOR, ROLE_OBSERVER)
TRAINING_ROLES = (ROLE_A3C, ROLE_DEMONSTRATOR)
"""The roles of the processes that learn and push gradients (the paper's two); the others
read weights or report games."""

RESULTS = ("win", "tie", "loss")

# The server holds float32 tensors only; anything else on the wire is a client bug.
DTYPES: dict[str, np.dtype] = {"float32": np.dtype("<f4")}

# Bounds that keep a hostile or corrupt header from making the decoder allocate or loop a lot.
MAX_HEADER_BYTES = 4 << 20
MAX_TENSORS = 1024
MAX_NDIM = 8
MAX_ELEMENTS = 1 << 28
MAX_NAME_LEN = 256
MAX_ROLE_LEN = 64
MAX_EPISODES = 10_000
# Report values: any honest report is far inside these; a value beyond them (1.7e308 sums to
# inf) would poison the stats' running sums for the server's life.
MAX_ABS_REWARD = 1e6
MAX_FRAMES = 1 << 24
"""Bound on an episode's length and frames and on a message's frame count."""
MAX_EPOCH = (1 << 63) - 1
MAX_TRAINED_FRAMES = (1 << 63) - 1
"""Bound on a reply's ``trained_frames`` (msgpack's signed 64-bit range)."""
# A HELLO's ``meta`` (the worker's pid, host, ...) is kept in the stats and written with every
# metrics row, so it is bounded at decode: a flat map of plain scalars, a few KiB at most.
# (A 963-byte HELLO with a map nested 900 deep once made every later JSON write of the stats
# raise RecursionError.)
MAX_META_ENTRIES = 32
MAX_META_KEY_LEN = 64
MAX_META_STR_LEN = 256
MAX_META_BYTES = 4096
"""Bound on a meta map's keys and text values together, in UTF-8 bytes."""


def new_epoch() -> int:
    """A random epoch for a server process that starts (never 0: that means none yet)."""
    import secrets

    return secrets.randbelow(MAX_EPOCH) + 1


def max_message_bytes(num_params: int) -> int:
    """The largest frame a server for ``num_params`` float32 parameters may receive: the
    header cap plus the model's size (the bound ZeroMQ enforces before allocating)."""
    return MAX_HEADER_BYTES + 4 * int(num_params)

TensorSpec = Mapping[str, tuple[int, ...]]
"""Expected tensors: name -> shape (all float32), as fixed by the server's initial weights."""

FLOAT32 = DTYPES["float32"]


class TensorLayout:
    """Named float32 tensors laid out back to back in one flat vector, in this order.

    Built once for a model (``TensorLayout(spec.items())`` or ``TensorLayout.of(spec)``) and
    passed to the decoders as the expected spec: a message whose header lists exactly
    ``wire`` is then checked with one list comparison instead of entry by entry.
    """

    __slots__ = ("names", "shapes", "offsets", "sizes", "size", "spec", "wire")

    def __init__(self, items: Iterable[tuple[str, Sequence[int]]]) -> None:
        names: list[str] = []
        shapes: list[tuple[int, ...]] = []
        for name, shape in items:
            if not isinstance(name, str) or not name or len(name) > MAX_NAME_LEN:
                raise ProtocolError(f"tensor name {name!r} is invalid")
            dims = tuple(int(d) for d in shape)
            if len(dims) > MAX_NDIM or any(d < 0 for d in dims):
                raise ProtocolError(f"tensor {name!r} has invalid shape {list(dims)!r}")
            names.append(name)
            shapes.append(dims)
        if len(set(names)) != len(names):
            twice = sorted({n for n in names if names.count(n) > 1})
            raise ProtocolError(f"tensor {twice[0]!r} appears twice")
        self.names = tuple(names)
        self.shapes = tuple(shapes)
        self.sizes = tuple(math.prod(s) for s in shapes)
        offsets, off = [], 0
        for n in self.sizes:
            offsets.append(off)
            off += n
        self.offsets = tuple(offsets)
        self.size = off
        self.spec: dict[str, tuple[int, ...]] = dict(zip(names, shapes))
        # Exactly what msgpack gives back for this header entry list.
        self.wire = [[n, "float32", list(s)] for n, s in zip(names, shapes)]

    @classmethod
    def of(cls, spec: "TensorSpec | TensorLayout") -> "TensorLayout":
        """``spec`` itself when it is a layout, else its layout (in the mapping's order)."""
        return spec if isinstance(spec, TensorLayout) else cls(spec.items())

    def views(self, vector: np.ndarray) -> dict[str, np.ndarray]:
        """Named views (no copies) into ``vector``, a 1-D array of ``size`` elements."""
        return {name: vector[off:off + n].reshape(shape) for name, shape, off, n in
                zip(self.names, self.shapes, self.offsets, self.sizes)}

    def __eq__(self, other: object) -> bool:
        return isinstance(other, TensorLayout) and self.wire == other.wire

    def __hash__(self) -> int:
        return hash((self.names, self.shapes))

    def __repr__(self) -> str:
        return f"TensorLayout({list(zip(self.names, self.shapes))!r})"


@dataclass(frozen=True, eq=False)
class Packed:
    """Tensors already packed as the wire wants them: ``vector`` (1-D, C-contiguous float32,
    ``layout.size`` elements) holds them back to back as ``layout`` says. Encoding a Packed
    sends ``vector`` itself; encoding a mapping of arrays packs them with one copy."""

    layout: TensorLayout
    vector: np.ndarray

    def __post_init__(self) -> None:
        v = self.vector
        if (not isinstance(v, np.ndarray) or v.dtype != FLOAT32 or v.ndim != 1
                or not v.flags.c_contiguous or v.size != self.layout.size):
            raise ProtocolError(f"a Packed vector must be a 1-D C-contiguous float32 array of "
                                f"{self.layout.size} elements")

    def views(self) -> dict[str, np.ndarray]:
        """The named tensors as views of ``vector``."""
        return self.layout.views(self.vector)


Tensors = Mapping[str, Any] | Packed
"""What the encoders take: named arrays (numpy or CPU torch), or an already packed vector."""


class ProtocolError(ValueError):
    """A message that does not follow this protocol; ``reason`` says what is wrong.

    When the request's header could be read, ``kind``, ``seq``, ``role`` and ``worker_id`` say
    whose message it was, so the server can answer and count the refusal against that worker.
    """

    def __init__(self, reason: str, kind: bytes | None = None, seq: int | None = None,
                 role: str | None = None, worker_id: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.kind = kind
        self.seq = seq
        self.role = role
        self.worker_id = worker_id


# ---------------------------------------------------------------------------------------------
# Decoded messages
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Hello:
    """A worker registers: its role, id, protocol version, the weights version it holds."""

    seq: int
    role: str
    worker_id: str
    protocol: int
    have_version: int
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Push:
    """Gradients computed on ``base_version``, the env frames played and finished episodes."""

    seq: int
    role: str
    worker_id: str
    base_version: int
    frames: int
    episodes: list[dict[str, Any]]
    grads: dict[str, np.ndarray]
    want_weights: bool = True
    flat: np.ndarray | None = None
    """The received gradient buffer as one read-only float32 vector, in ``grads``' order."""
    epoch: int = 0
    """The server epoch of the weights the gradient was computed on."""
    norm: float = 0.0
    """The gradient's L2 norm (from the finiteness check; the server caps it)."""


@dataclass(frozen=True)
class Pull:
    """Ask for weights newer than ``have_version``."""

    seq: int
    role: str
    worker_id: str
    have_version: int
    epoch: int = 0


@dataclass(frozen=True)
class Heartbeat:
    """I am alive (sent while a worker is busy, e.g. a long planner search)."""

    seq: int
    role: str
    worker_id: str


@dataclass(frozen=True)
class Report:
    """Episode statistics (and env frames) without a gradient."""

    seq: int
    role: str
    worker_id: str
    episodes: list[dict[str, Any]]
    frames: int


@dataclass(frozen=True)
class WeightsReply:
    """The server's weights at ``version`` (reply to HELLO and to a PULL when behind)."""

    version: int
    weights: dict[str, np.ndarray]
    seq: int = -1
    epoch: int = 0
    trained_s: float = 0.0
    """The server's training time when it sent these weights (resumed sessions included)."""
    trained_frames: int = 0
    """The env frames the server had counted then (all roles)."""


@dataclass(frozen=True)
class PushReply:
    """Whether a push was applied; fresh weights when the pusher's version is behind."""

    accepted: bool
    reason: str | None
    version: int
    weights: dict[str, np.ndarray] | None
    seq: int = -1
    epoch: int = 0
    trained_s: float = 0.0
    """As `WeightsReply`'s."""
    trained_frames: int = 0


@dataclass(frozen=True)
class UpToDate:
    """Reply to a PULL when the worker already holds the current version."""

    version: int
    seq: int = -1
    epoch: int = 0


@dataclass(frozen=True)
class Ack:
    """Reply to HEARTBEAT and REPORT, with the server's current version."""

    version: int
    seq: int = -1
    epoch: int = 0


@dataclass(frozen=True)
class ErrorReply:
    """The server could not decode a request; ``reason`` is its ProtocolError."""

    reason: str
    seq: int = -1


Request = Hello | Push | Pull | Heartbeat | Report
Reply = WeightsReply | PushReply | UpToDate | Ack | ErrorReply


# ---------------------------------------------------------------------------------------------
# Low-level frame packing
# ---------------------------------------------------------------------------------------------


def spec_of(tensors: Mapping[str, np.ndarray]) -> dict[str, tuple[int, ...]]:
    """The tensor spec (name -> shape) of a dict of arrays."""
    return {name: tuple(int(d) for d in np.shape(a)) for name, a in tensors.items()}


def _wire_array(name: str, value: Any) -> np.ndarray:
    """A C-contiguous little-endian float32 view of ``value`` (copies only when it must)."""
    if not isinstance(name, str) or not name or len(name) > MAX_NAME_LEN:
        raise ProtocolError(f"tensor name must be a non-empty string of <= {MAX_NAME_LEN} chars")
    if hasattr(value, "detach"):  # a torch tensor: share its memory when it is on the CPU
        value = value.detach().cpu().numpy()
    arr = np.asarray(value)
    if arr.dtype != DTYPES["float32"]:
        raise ProtocolError(f"tensor {name!r} has dtype {arr.dtype}, expected float32")
    if arr.ndim > MAX_NDIM:
        raise ProtocolError(f"tensor {name!r} has {arr.ndim} dims (max {MAX_NDIM})")
    # Not np.ascontiguousarray: it turns a 0-d array into shape (1,).
    return arr if arr.flags.c_contiguous else arr.copy(order="C")


@functools.lru_cache(maxsize=64)
def layout_of_shapes(items: tuple[tuple[str, tuple[int, ...]], ...]) -> TensorLayout:
    """The layout of ``((name, shape), ...)``, built once per distinct layout: a worker packs
    the same names and shapes on every push, and building a layout validates every entry."""
    return TensorLayout(items)


def _packed(tensors: Tensors) -> Packed:
    """``tensors`` as one wire vector: a Packed as it is, a mapping packed with one copy."""
    if isinstance(tensors, Packed):
        return tensors
    arrays = [(name, _wire_array(name, value)) for name, value in tensors.items()]
    layout = layout_of_shapes(tuple((name, arr.shape) for name, arr in arrays))
    if len(arrays) == 1:  # one tensor is its own vector: a view, no copy
        return Packed(layout, arrays[0][1].reshape(-1))
    return Packed(layout, np.concatenate([arr.reshape(-1) for _, arr in arrays]))


def pack(kind: bytes, header: dict[str, Any], tensors: Tensors | None = None) -> list[Any]:
    """Frames for ``send_multipart(frames, copy=False)``: kind, header, then the tensor buffer.

    The vector itself is the last frame, so ZeroMQ sends its memory without a copy; the caller
    must not modify it until the message has gone (the server sends immutable snapshots for
    exactly this reason, and a mapping of arrays is packed into a new vector).
    """
    if kind not in KIND_NAMES:
        raise ProtocolError(f"unknown message kind {kind!r}")
    header = dict(header)
    header["v"] = PROTOCOL_VERSION
    if tensors is None or (not isinstance(tensors, Packed) and not tensors):
        return [kind, msgpack.packb(header, use_bin_type=True)]
    packed = _packed(tensors)
    header["tensors"] = packed.layout.wire
    return [kind, msgpack.packb(header, use_bin_type=True), packed.vector]


def _buffer(frame: Any) -> memoryview:
    """The bytes of a received frame (``zmq.Frame`` with copy=False, or bytes) without copying."""
    buf = getattr(frame, "buffer", None)
    if buf is None:
        buf = frame
    try:
        return memoryview(buf)
    except TypeError as exc:
        raise ProtocolError(f"frame of type {type(frame).__name__} is not a buffer") from exc


def _kind(frames: Sequence[Any]) -> bytes:
    if len(frames) < 2:
        raise ProtocolError(f"message has {len(frames)} frames, expected at least 2")
    kind = bytes(_buffer(frames[0]))
    if kind not in KIND_NAMES:
        raise ProtocolError(f"unknown message kind {kind!r}")
    return kind


def _header(frame: Any) -> dict[str, Any]:
    raw = _buffer(frame)
    if raw.nbytes > MAX_HEADER_BYTES:
        raise ProtocolError(f"header of {raw.nbytes} bytes exceeds {MAX_HEADER_BYTES}")
    try:
        header = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types for corrupt input
        raise ProtocolError(f"header is not valid msgpack: {exc}") from exc
    if not isinstance(header, dict):
        raise ProtocolError(f"header is a {type(header).__name__}, expected a map")
    version = header.get("v")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {version!r}, this side speaks {PROTOCOL_VERSION}")
    return header


def _int(header: Mapping[str, Any], key: str, minimum: int | None = None,
         maximum: int | None = None) -> int:
    value = header.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"header field {key!r} must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ProtocolError(f"header field {key!r} = {value} is below {minimum}")
    if maximum is not None and value > maximum:
        raise ProtocolError(f"header field {key!r} = {value} is above {maximum}")
    return value


def _str(header: Mapping[str, Any], key: str, max_len: int = MAX_NAME_LEN) -> str:
    value = header.get(key)
    if not isinstance(value, str) or not value or len(value) > max_len:
        raise ProtocolError(f"header field {key!r} must be a non-empty string of <= {max_len} "
                            f"chars, got {value!r}")
    return value


def _layout_of(entries: list[Any]) -> TensorLayout:
    """The layout a header's ``tensors`` list describes, every entry validated."""
    seen: set[str] = set()
    items = []
    for entry in entries:
        if not (isinstance(entry, list) and len(entry) == 3):
            raise ProtocolError(f"tensor entry {entry!r} is not [name, dtype, shape]")
        name, dtype_name, shape = entry
        if not isinstance(name, str) or not name or len(name) > MAX_NAME_LEN:
            raise ProtocolError(f"tensor name {name!r} is invalid")
        if name in seen:
            raise ProtocolError(f"tensor {name!r} appears twice")
        seen.add(name)
        dtype = DTYPES.get(dtype_name) if isinstance(dtype_name, str) else None
        if dtype is None:
            raise ProtocolError(f"tensor {name!r} has dtype {dtype_name!r}, expected float32")
        if (not isinstance(shape, list) or len(shape) > MAX_NDIM
                or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0
                           for d in shape)):
            raise ProtocolError(f"tensor {name!r} has invalid shape {shape!r}")
        count = math.prod(shape)
        if count > MAX_ELEMENTS:
            raise ProtocolError(f"tensor {name!r} has {count} elements (max {MAX_ELEMENTS})")
        items.append((name, shape))
    return TensorLayout(items)


def _check_spec(layout: TensorLayout, spec: TensorLayout) -> None:
    """Same names and shapes as the model (the order may differ)."""
    if set(layout.spec) != set(spec.spec):
        missing = sorted(set(spec.spec) - set(layout.spec))
        extra = sorted(set(layout.spec) - set(spec.spec))
        raise ProtocolError(f"tensor names differ from the model: missing {missing}, "
                            f"unexpected {extra}")
    for name, shape in layout.spec.items():
        if shape != spec.spec[name]:
            raise ProtocolError(f"tensor {name!r} has shape {shape}, expected {spec.spec[name]}")


def all_finite(vector: np.ndarray) -> bool:
    """Whether a float32 vector has no NaN/Inf, by one sum; only a sum that is not finite
    (a NaN/Inf element, or finite elements whose sum overflows) gets an exact scan."""
    # einsum sums in float32 with SIMD and no temporary (np.isfinite(v).all() allocates a
    # bool array per call; np.sum is pairwise and ~4x slower here; np.dot may start BLAS
    # threads that spin on a busy machine).
    if np.isfinite(np.einsum("i->", vector)):
        return True
    return bool(np.isfinite(vector).all())


def _sum_of_squares(vector: np.ndarray) -> float:
    """The float32 sum of the squares of a 1-D float32 vector, in one pass. torch.dot when this
    process has torch loaded (the server and the workers, which run torch on one thread):
    as fast as the plain sum; otherwise numpy (np.dot may start BLAS threads that spin on a
    busy machine, so einsum)."""
    torch = sys.modules.get("torch")
    if torch is not None and vector.size:
        view = vector.view()
        try:
            view.flags.writeable = True  # torch.from_numpy warns on read-only memory; dot reads
        except ValueError:
            pass
        else:
            return float(torch.dot(torch.from_numpy(view), torch.from_numpy(view)))
    return float(np.einsum("i,i->", vector, vector))


def finite_squared_norm(vector: np.ndarray) -> float | None:
    """The squared L2 norm of a float32 vector, or None when an element is NaN or Inf: both
    from one sum of squares, since NaN and Inf propagate through squares and sums, so a finite
    sum proves every element finite and is the squared norm. Only a sum that is not finite
    (a NaN/Inf element, or finite elements whose squares overflow float32, beyond ~1.8e19)
    gets an exact scan, and then a float64 norm."""
    squares = _sum_of_squares(vector)
    if math.isfinite(squares):
        return squares
    if not np.isfinite(vector).all():
        return None
    wide = vector.astype(np.float64)
    return float(np.dot(wide, wide))


def _tensors(header: Mapping[str, Any], buffers: Sequence[Any], spec: TensorLayout | None,
             check_finite: bool) -> tuple[dict[str, np.ndarray], np.ndarray | None, float]:
    """Read-only views over the tensor buffer as the header describes, validated before use,
    the whole buffer as one read-only vector (None when the message has no tensors) and, with
    ``check_finite``, its squared L2 norm (computed by the finiteness check itself)."""
    entries = header.get("tensors", [])
    if not isinstance(entries, list) or len(entries) > MAX_TENSORS:
        raise ProtocolError(f"header 'tensors' must be a list of <= {MAX_TENSORS} entries")
    if not entries:
        if buffers:
            raise ProtocolError(f"header names no tensors but {len(buffers)} buffers came")
        return {}, None, 0.0
    if len(buffers) != 1:
        raise ProtocolError(f"header names {len(entries)} tensors, which travel in one buffer, "
                            f"but {len(buffers)} buffers came")
    # The common case, a message in the model's own layout, costs one list comparison
    # (values compare equal to the layout's ints, so they mean those sizes).
    if spec is not None and entries == spec.wire:
        layout = spec
    else:
        layout = _layout_of(entries)
        if spec is not None:
            _check_spec(layout, spec)
    buf = _buffer(buffers[0])
    if buf.nbytes != layout.size * FLOAT32.itemsize:
        raise ProtocolError(f"tensor buffer of {buf.nbytes} bytes, the tensors {layout.size} "
                            f"float32 values need {layout.size * FLOAT32.itemsize}")
    flat = np.frombuffer(buf, dtype=FLOAT32)
    flat.flags.writeable = False
    views = layout.views(flat)
    squared_norm = 0.0
    if check_finite:
        found = finite_squared_norm(flat)
        if found is None:
            for name, arr in views.items():
                if not np.isfinite(arr).all():
                    raise ProtocolError(f"non-finite values (NaN/Inf) in tensor {name!r}")
        squared_norm = found or 0.0
    return views, flat, squared_norm


# ---------------------------------------------------------------------------------------------
# Episodes
# ---------------------------------------------------------------------------------------------


def episode_report(reward: float, length: int, result: str, suicide: bool,
                   suicide_blast: bool = False, lapse: float = 0.0) -> dict[str, Any]:
    """An episode report as workers send it (the one place it is built; `validate_episode`
    is the one place it is checked). One env frame per learner step. ``suicide``: the
    learner's death was caused by its own earlier bomb, its blast or its flames later (the
    paper's definition; info's "burned_by"); ``suicide_blast``: by its own blast on the
    explosion step (info's "deaths", the older and narrower count); ``lapse``: the chance
    of each opponent move lapsing to Stop at the episode's end (`TrainConfig.opponent_lapse`;
    0 for the opponent as it is)."""
    return {"reward": float(reward), "length": int(length), "result": result,
            "suicide": bool(suicide), "frames": int(length),
            "suicide_blast": bool(suicide_blast), "lapse": float(lapse)}


def validate_episode(ep: Any) -> dict[str, Any]:
    """A clean copy of one episode report, or ProtocolError naming the bad field."""
    if not isinstance(ep, Mapping):
        raise ProtocolError(f"episode report must be a map, got {type(ep).__name__}")
    reward = ep.get("reward")
    if isinstance(reward, bool) or not isinstance(reward, (int, float)) or not math.isfinite(
            reward) or abs(reward) > MAX_ABS_REWARD:
        raise ProtocolError(f"episode 'reward' must be a finite number in "
                            f"[-{MAX_ABS_REWARD:g}, {MAX_ABS_REWARD:g}], got {reward!r}")
    clean: dict[str, Any] = {"reward": float(reward)}
    for key in ("length", "frames"):
        value = ep.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_FRAMES:
            raise ProtocolError(f"episode {key!r} must be an integer in [0, {MAX_FRAMES}], "
                                f"got {value!r}")
        clean[key] = int(value)
    result = ep.get("result")
    if result not in RESULTS:
        raise ProtocolError(f"episode 'result' must be one of {RESULTS}, got {result!r}")
    clean["result"] = result
    suicide = ep.get("suicide")
    if not isinstance(suicide, bool):
        raise ProtocolError(f"episode 'suicide' must be a boolean, got {suicide!r}")
    clean["suicide"] = suicide
    # Optional (older workers do not send it): a death by the agent's own blast on the
    # explosion step; "suicide" is the paper's wider count (its own blast or flames).
    if "suicide_blast" in ep:
        blast = ep["suicide_blast"]
        if not isinstance(blast, bool):
            raise ProtocolError(f"episode 'suicide_blast' must be a boolean, got {blast!r}")
        clean["suicide_blast"] = blast
    if "lapse" in ep:  # optional: a report without it is of the opponent as it is
        lapse = ep["lapse"]
        if (isinstance(lapse, bool) or not isinstance(lapse, (int, float))
                or not 0.0 <= lapse <= 1.0):  # NaN fails the range
            raise ProtocolError(f"episode 'lapse' must be a number in [0, 1], got {lapse!r}")
        clean["lapse"] = float(lapse)
    return clean


def validate_meta(meta: Any) -> dict[str, Any]:
    """A HELLO's ``meta`` as a clean copy, or ProtocolError saying what breaks the bounds: a
    map of at most ``MAX_META_ENTRIES`` string keys, each value None, a boolean, a 64-bit
    integer, a finite float or a short string (nothing nested), ``MAX_META_BYTES`` of text in
    all."""
    if not isinstance(meta, dict):
        raise ProtocolError(f"HELLO 'meta' must be a map, got {type(meta).__name__}")
    if len(meta) > MAX_META_ENTRIES:
        raise ProtocolError(f"HELLO 'meta' has {len(meta)} entries (max {MAX_META_ENTRIES})")
    clean: dict[str, Any] = {}
    size = 0
    for key, value in meta.items():
        if not isinstance(key, str) or not key or len(key) > MAX_META_KEY_LEN:
            raise ProtocolError(f"HELLO 'meta' key {str(key)[:40]!r} must be a non-empty "
                                f"string of <= {MAX_META_KEY_LEN} chars")
        size += len(key.encode("utf-8"))
        if isinstance(value, str):
            if len(value) > MAX_META_STR_LEN:
                raise ProtocolError(f"HELLO 'meta' value {key!r} is a string of {len(value)} "
                                    f"chars (max {MAX_META_STR_LEN})")
            size += len(value.encode("utf-8"))
        elif isinstance(value, float):
            if not math.isfinite(value):
                raise ProtocolError(f"HELLO 'meta' value {key!r} is not finite")
        elif isinstance(value, int) and not isinstance(value, bool):
            if not -(1 << 63) <= value < (1 << 63):
                raise ProtocolError(f"HELLO 'meta' value {key!r} is not a 64-bit integer")
        elif value is not None and not isinstance(value, bool):
            raise ProtocolError(f"HELLO 'meta' value {key!r} is a {type(value).__name__}; "
                                f"only null, booleans, numbers and strings are kept")
        clean[key] = value
    if size > MAX_META_BYTES:
        raise ProtocolError(f"HELLO 'meta' holds {size} bytes of text (max {MAX_META_BYTES})")
    return clean


def _episodes(value: Any) -> list[dict[str, Any]]:
    if not isinstance(value, list) or len(value) > MAX_EPISODES:
        raise ProtocolError(f"'episodes' must be a list of <= {MAX_EPISODES} reports")
    return [validate_episode(ep) for ep in value]


def _request_header(seq: int, role: str, worker_id: str) -> dict[str, Any]:
    if not isinstance(role, str) or not role or len(role) > MAX_ROLE_LEN:
        raise ProtocolError(f"role must be a non-empty string of <= {MAX_ROLE_LEN} chars")
    if role not in ROLES:
        raise ProtocolError(f"unknown role {role!r}; roles are {', '.join(ROLES)}")
    if not isinstance(worker_id, str) or not worker_id or len(worker_id) > MAX_NAME_LEN:
        raise ProtocolError(f"worker id must be a non-empty string of <= {MAX_NAME_LEN} chars")
    return {"seq": int(seq), "role": role, "wid": worker_id}


# ---------------------------------------------------------------------------------------------
# Encoders
# ---------------------------------------------------------------------------------------------


def encode_hello(seq: int, role: str, worker_id: str, have_version: int = -1,
                 meta: Mapping[str, Any] | None = None) -> list[Any]:
    """HELLO: register ``worker_id`` in ``role``; ``meta`` is any msgpack-able map."""
    header = _request_header(seq, role, worker_id)
    header.update(protocol=PROTOCOL_VERSION, have_version=int(have_version),
                  meta=validate_meta(dict(meta or {})))
    return pack(HELLO, header)


def encode_push(seq: int, role: str, worker_id: str, base_version: int, grads: Tensors,
                frames: int = 0, episodes: Iterable[Mapping[str, Any]] = (),
                want_weights: bool = True, epoch: int = 0) -> list[Any]:
    """PUSH: gradients computed on ``base_version`` of server ``epoch`` plus frames played and
    finished episodes; ``want_weights=False`` asks for an acknowledgement without the new
    weights."""
    header = _request_header(seq, role, worker_id)
    header.update(epoch=int(epoch), base_version=int(base_version), frames=int(frames),
                  episodes=[validate_episode(ep) for ep in episodes],
                  want_weights=bool(want_weights))
    return pack(PUSH, header, grads)


def encode_pull(seq: int, role: str, worker_id: str, have_version: int,
                epoch: int = 0) -> list[Any]:
    """PULL: weights are wanted only if the server's version differs from ``have_version``
    or its epoch from ``epoch``."""
    header = _request_header(seq, role, worker_id)
    header["have_version"] = int(have_version)
    header["epoch"] = int(epoch)
    return pack(PULL, header)


def encode_heartbeat(seq: int, role: str, worker_id: str) -> list[Any]:
    """HEARTBEAT: keeps the worker's last-seen time fresh."""
    return pack(HEARTBEAT, _request_header(seq, role, worker_id))


def encode_report(seq: int, role: str, worker_id: str,
                  episodes: Iterable[Mapping[str, Any]], frames: int = 0) -> list[Any]:
    """REPORT: episode statistics (and frames) without a gradient."""
    header = _request_header(seq, role, worker_id)
    header.update(episodes=[validate_episode(ep) for ep in episodes], frames=int(frames))
    return pack(REPORT, header)


Trained = tuple[float, int]
"""How far a run has trained: (training time in seconds, env frames)."""


def _trained_fields(trained: Trained) -> dict[str, Any]:
    seconds, frames = float(trained[0]), int(trained[1])
    if not (math.isfinite(seconds) and seconds >= 0 and frames >= 0):
        raise ProtocolError(f"trained must be a finite time >= 0 and frames >= 0, got {trained}")
    return {"trained_s": seconds, "trained_frames": frames}


def encode_weights(seq: int, version: int, weights: Tensors,
                   kind: bytes = WEIGHTS, epoch: int = 0,
                   trained: Trained = (0.0, 0)) -> list[Any]:
    """WEIGHTS (or WELCOME with ``kind=WELCOME``): the weights at ``version`` of ``epoch``,
    and how far the run had ``trained`` then."""
    if kind not in (WEIGHTS, WELCOME):
        raise ProtocolError("weights travel only in WEIGHTS or WELCOME")
    header = {"seq": int(seq), "version": int(version), "epoch": int(epoch),
              **_trained_fields(trained)}
    return pack(kind, header, weights)


def encode_push_reply(seq: int, accepted: bool, reason: str | None, version: int,
                      weights: Tensors | None = None, epoch: int = 0,
                      trained: Trained = (0.0, 0)) -> list[Any]:
    """PUSH_REPLY: outcome of a push, with weights when the pusher is behind."""
    header = {"seq": int(seq), "accepted": bool(accepted), "reason": reason,
              "version": int(version), "has_weights": weights is not None,
              "epoch": int(epoch), **_trained_fields(trained)}
    return pack(PUSH_REPLY, header, weights)


def encode_up_to_date(seq: int, version: int, epoch: int = 0) -> list[Any]:
    """UP_TO_DATE: the puller already has ``version``."""
    return pack(UP_TO_DATE, {"seq": int(seq), "version": int(version), "epoch": int(epoch)})


def encode_ack(seq: int, version: int, epoch: int = 0) -> list[Any]:
    """ACK: reply to HEARTBEAT and REPORT."""
    return pack(ACK, {"seq": int(seq), "version": int(version), "epoch": int(epoch)})


def encode_error(seq: int, reason: str) -> list[Any]:
    """ERROR: the request could not be decoded."""
    return pack(ERROR, {"seq": int(seq), "reason": str(reason)})


def encode_stats_request() -> list[Any]:
    """STATS_REQUEST: ask the stats socket for a snapshot."""
    return pack(STATS_REQUEST, {})


def encode_stats_reply(snapshot: Mapping[str, Any]) -> list[Any]:
    """STATS_REPLY: the kind byte and the snapshot as JSON text (readable by any client)."""
    return [STATS_REPLY, json.dumps(snapshot, allow_nan=False).encode("utf-8")]


# ---------------------------------------------------------------------------------------------
# Decoders
# ---------------------------------------------------------------------------------------------


def _request_fields(header: Mapping[str, Any]) -> tuple[int, str, str]:
    role = _str(header, "role", MAX_ROLE_LEN)
    if role not in ROLES:
        raise ProtocolError(f"unknown role {role!r}; roles are {', '.join(ROLES)}")
    return (_int(header, "seq"), role, _str(header, "wid"))


def _trained(header: Mapping[str, Any]) -> Trained:
    seconds = header.get("trained_s")
    if (isinstance(seconds, bool) or not isinstance(seconds, (int, float))
            or not math.isfinite(seconds) or seconds < 0):
        raise ProtocolError(f"header field 'trained_s' must be a finite number >= 0, "
                            f"got {seconds!r}")
    return float(seconds), _int(header, "trained_frames", 0, MAX_TRAINED_FRAMES)


def _epoch(header: Mapping[str, Any]) -> int:
    epoch = _int(header, "epoch", 0)
    if epoch > MAX_EPOCH:
        raise ProtocolError(f"header field 'epoch' = {epoch} is above {MAX_EPOCH}")
    return epoch


def decode_request(frames: Sequence[Any],
                   spec: TensorSpec | TensorLayout | None = None) -> Request:
    """Validate and decode a worker's request (server side).

    ``spec`` fixes the gradient names and shapes a PUSH must carry (a ``TensorLayout`` built
    once is cheapest); gradients must be finite.
    """
    layout = TensorLayout.of(spec) if spec is not None else None
    kind = _kind(frames)
    if kind not in REQUEST_KINDS:
        raise ProtocolError(f"{KIND_NAMES[kind]} is not a request")
    try:
        header = _header(frames[1])
        seq, role, wid = _request_fields(header)
    except ProtocolError as exc:
        raise ProtocolError(exc.reason, kind) from None
    try:
        return _decode_request_body(kind, header, seq, role, wid, frames[2:], layout)
    except ProtocolError as exc:
        raise ProtocolError(exc.reason, kind, seq, role, wid) from None


def _decode_request_body(kind: bytes, header: Mapping[str, Any], seq: int, role: str, wid: str,
                         buffers: Sequence[Any], spec: TensorLayout | None) -> Request:
    if kind != PUSH and buffers:
        raise ProtocolError(f"{KIND_NAMES[kind]} carries no buffers, got {len(buffers)}")
    if kind == HELLO:
        meta = validate_meta(header.get("meta", {}))
        return Hello(seq, role, wid, _int(header, "protocol"), _int(header, "have_version", -1),
                     meta)
    if kind == PUSH:
        epoch = _epoch(header)
        base = _int(header, "base_version", 0)
        frames_played = _int(header, "frames", 0, MAX_FRAMES)
        episodes = _episodes(header.get("episodes", []))
        want_weights = header.get("want_weights", True)
        if not isinstance(want_weights, bool):
            raise ProtocolError(f"PUSH 'want_weights' must be a boolean, got {want_weights!r}")
        grads, flat, squared_norm = _tensors(header, buffers, spec, check_finite=True)
        if not grads:
            raise ProtocolError("PUSH carries no gradients")
        return Push(seq, role, wid, base, frames_played, episodes, grads, want_weights, flat,
                    epoch, math.sqrt(squared_norm))
    if kind == PULL:
        return Pull(seq, role, wid, _int(header, "have_version", -1), _epoch(header))
    if kind == HEARTBEAT:
        return Heartbeat(seq, role, wid)
    return Report(seq, role, wid, _episodes(header.get("episodes", [])),
                  _int(header, "frames", 0, MAX_FRAMES))


def decode_reply(frames: Sequence[Any], spec: TensorSpec | TensorLayout | None = None) -> Reply:
    """Validate and decode the server's reply (worker side); weights must be finite."""
    spec = TensorLayout.of(spec) if spec is not None else None
    kind = _kind(frames)
    if kind not in REPLY_KINDS:
        raise ProtocolError(f"{KIND_NAMES[kind]} is not a reply")
    header = _header(frames[1])
    seq = _int(header, "seq")
    buffers = frames[2:]
    if kind == ERROR:
        if buffers:
            raise ProtocolError(f"ERROR carries no buffers, got {len(buffers)}")
        reason = header.get("reason")
        if not isinstance(reason, str):
            raise ProtocolError("ERROR 'reason' must be a string")
        return ErrorReply(reason, seq)
    epoch = _epoch(header)
    if kind in (WELCOME, WEIGHTS):
        version = _int(header, "version", 0)
        weights = _tensors(header, buffers, spec, check_finite=True)[0]
        if not weights:
            raise ProtocolError(f"{KIND_NAMES[kind]} carries no weights")
        return WeightsReply(version, weights, seq, epoch, *_trained(header))
    if kind == PUSH_REPLY:
        accepted = header.get("accepted")
        reason = header.get("reason")
        has_weights = header.get("has_weights")
        if not isinstance(accepted, bool) or not isinstance(has_weights, bool):
            raise ProtocolError("PUSH_REPLY 'accepted' and 'has_weights' must be booleans")
        if reason is not None and not isinstance(reason, str):
            raise ProtocolError("PUSH_REPLY 'reason' must be a string or nil")
        version = _int(header, "version", 0)
        if not has_weights and buffers:
            raise ProtocolError("PUSH_REPLY without weights carries buffers")
        weights = _tensors(header, buffers, spec, check_finite=True)[0] if has_weights else None
        return PushReply(accepted, reason, version, weights, seq, epoch, *_trained(header))
    if buffers:
        raise ProtocolError(f"{KIND_NAMES[kind]} carries no buffers, got {len(buffers)}")
    if kind == UP_TO_DATE:
        return UpToDate(_int(header, "version", 0), seq, epoch)
    return Ack(_int(header, "version", 0), seq, epoch)


def decode_stats_request(frames: Sequence[Any]) -> None:
    """Validate a STATS_REQUEST (it carries nothing but the protocol version)."""
    kind = _kind(frames)
    if kind != STATS_REQUEST:
        raise ProtocolError(f"stats socket expects STATS_REQUEST, got {KIND_NAMES[kind]}")
    _header(frames[1])
    if len(frames) != 2:
        raise ProtocolError("STATS_REQUEST carries no buffers")


def decode_stats_reply(frames: Sequence[Any]) -> dict[str, Any]:
    """The snapshot dict of a STATS_REPLY."""
    if len(frames) != 2:
        raise ProtocolError(f"STATS_REPLY has {len(frames)} frames, expected 2")
    if bytes(_buffer(frames[0])) != STATS_REPLY:
        raise ProtocolError("expected STATS_REPLY")
    try:
        snapshot = json.loads(bytes(_buffer(frames[1])).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError(f"stats snapshot is not JSON: {exc}") from exc
    if not isinstance(snapshot, dict):
        raise ProtocolError("stats snapshot must be a JSON object")
    return snapshot
