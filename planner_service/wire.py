"""The planner service's wire format: one msgpack map per message, validated on decode.

Every message has ``v`` (protocol version), ``kind`` and ``id``. Kinds:

* ``plan`` (client -> service): ``agent_id``, ``deadline_ms`` (how long the client will
  wait, counted from when the service receives it: relative, so clocks need not agree),
  ``settings`` (a subset of `MCTSConfig`'s fields; the service's defaults fill the rest,
  except the named variants of `VARIANTS_OFF`, which a request leaves out when off and
  the service then takes as off: so a client of this version still plans on a service
  that predates a variant, as long as it does not ask for it),
  ``seed`` (int or nil) and the state, either ``state`` (the compact binary form below) or
  ``state_json`` (the spec's state JSON object).
* ``stats`` (client -> service): asks for the counters.
* ``result`` (service -> client): ``result``, a `SearchResult` as a map.
* ``error`` (service -> client): ``code`` (one of `ERROR_CODES`) and ``reason``.
* ``stats`` (service -> client): ``counters`` (and gauges), ``workers`` (planner process
  ids) and ``busy`` (the ids of those planning now).

The compact state is a msgpack array ``[config, max_steps, step_count, board, agents,
bombs, flames, items]``: ``board`` is the n*n board codes as bytes, the others flat int
arrays of 5 (position, alive, ammo, blast_strength, can_kick), 5 (position, life,
blast_strength, moving_direction, owner), 2 (position, life) and 2 (cell, code) per entry,
positions flat ``row * n + col``. About 150 bytes for a `mini` state against ~1.5 kB of JSON.
"""
from __future__ import annotations

import math
from dataclasses import fields as dataclass_fields, replace
from typing import Any

import msgpack

from env.config import get_config
from env.compiled.kernel import capacity_problems
from env.state import AgentState, Bomb, Flame, State, StateFormatError, is_consistent, \
    state_from_dict, state_to_dict

from .settings import MCTSConfig, SearchResult

VERSION = 1
MAX_MESSAGE_BYTES = 1 << 20

PLAN, STATS, RESULT, ERROR = "plan", "stats", "result", "error"
REQUEST_KINDS = (PLAN, STATS)

BAD_REQUEST = "bad_request"
DEADLINE = "deadline"
PLANNER_DIED = "planner_died"
INTERNAL = "internal"
BUSY = "busy"
"""The client has as many requests in flight as the service allows one client."""
ERROR_CODES = (BAD_REQUEST, DEADLINE, PLANNER_DIED, INTERNAL, BUSY)
MAX_DEADLINE_MS = 30_000.0
"""The longest a request may ask for: a demonstrator's move is worth seconds, not an hour, and a
planner is held no longer than this (plus the broker's grace) by any one request."""

# Settings a request may carry; `seed` travels separately, per request.
SETTING_TYPES: dict[str, tuple[type, ...]] = {
    "rollouts": (int,), "budget_ms": (int, float, type(None)), "depth": (int,),
    "c": (int, float), "rollout_policy": (str,), "discount": (int, float),
    "policy_batch": (int,), "engine": (str,), "hot_rollouts": (int, type(None)),
    "hot_radius": (int,), "tie_break": (str,), "leaf_value": (bool,),
    "leaf_progress": (int, float),
}
VARIANTS_OFF: dict[str, Any] = {"hot_rollouts": None, "tie_break": "lowest",
                                "leaf_value": False, "leaf_progress": 0.0}
"""Settings of the named variants added to the wire after its first version, at their off
values (the paper's search). `wire_settings` leaves them out when off, and `_config` reads
a missing one as off, whatever the service's defaults: a variant is chosen per request."""


def wire_settings(settings: MCTSConfig) -> dict[str, Any]:
    """What a plan request carries for ``settings``: every field but the seed (which each
    request draws), less the named variants that are off (and ``hot_radius``, which only
    ``hot_rollouts`` reads)."""
    values = {k: v for k, v in settings.to_dict().items() if k != "seed"}
    for name, off in VARIANTS_OFF.items():
        if values[name] == off:
            del values[name]
    if "hot_rollouts" not in values:
        del values["hot_radius"]
    return values


# Bounds that keep one request from holding a planner for hours; the deadline does the rest.
MAX_ROLLOUTS = 100_000
MAX_DEPTH = 1_000


class WireError(ValueError):
    """A message that cannot be accepted; ``str(e)`` is the reason sent back."""


# -- compact state -------------------------------------------------------------------------


def encode_state(state: State) -> bytes:
    """The compact binary form of a state (flames without their owners, which only blame
    deaths: a decoded state has owners 0)."""
    agents = [v for a in state.agents
              for v in (a.position, int(a.alive), a.ammo, a.blast_strength, int(a.can_kick))]
    bombs = [v for b in state.bombs for v in b]
    # Position and life only: a flame's owners decide nothing a search looks at.
    flames = [v for f in state.flames for v in (f.position, f.life)]
    items = [v for it in state.items for v in it]
    return msgpack.packb([state.config.name, state.config.max_steps, state.step_count,
                          state.board, agents, bombs, flames, items], use_bin_type=True)


_INT_ONLY = {int}


def _ints(value: Any, width: int, what: str) -> list[tuple[int, ...]]:
    if not isinstance(value, list) or len(value) % width:
        raise WireError(f"state: {what} must be a flat int array of {width} per entry")
    # Exactly int (bool and float refused), checked in C: a generator costs ~4 us a state.
    if value and set(map(type, value)) != _INT_ONLY:
        raise WireError(f"state: {what} must hold only ints")
    return [tuple(value[i:i + width]) for i in range(0, len(value), width)]


def decode_state(data: bytes) -> State:
    """Parse and validate a compact state; raises `WireError` with the reason."""
    try:
        fields = msgpack.unpackb(data, raw=False)
    except Exception as e:  # msgpack raises several unrelated types
        raise WireError(f"state: not msgpack ({e})") from None
    if not isinstance(fields, list) or len(fields) != 8:
        raise WireError("state: expected an array of 8 fields")
    name, max_steps, step_count, board, agents, bombs, flames, items = fields
    try:
        cfg = get_config(name) if isinstance(name, str) else None
    except ValueError as e:
        raise WireError(f"state: {e}") from None
    if cfg is None:
        raise WireError("state: config must be a name")
    if type(max_steps) is not int or max_steps < 1 or type(step_count) is not int \
            or not 0 <= step_count < max_steps:
        raise WireError("state: max_steps and step_count must be ints, 0 <= step < max")
    if max_steps != cfg.max_steps:
        cfg = replace(cfg, max_steps=max_steps)
    n = cfg.board_size
    if not isinstance(board, bytes) or len(board) != n * n:
        raise WireError(f"state: board must be {n * n} bytes for {cfg.name}")
    if max(board) > 13:
        raise WireError("state: board holds a code above 13")
    cells = range(n * n)
    agent_rows = _ints(agents, 5, "agents")
    if len(agent_rows) != cfg.num_agents:
        raise WireError(f"state: {cfg.name} has {cfg.num_agents} agents, got {len(agent_rows)}")
    agent_list = []
    for i, (pos, alive, ammo, blast, kick) in enumerate(agent_rows):
        if pos not in cells or alive not in (0, 1) or kick not in (0, 1) or ammo < 0 \
                or not 1 <= blast <= 99:
            raise WireError(f"state: agent {i} has an impossible field")
        agent_list.append(AgentState(i, pos, bool(alive), ammo, blast, bool(kick)))
    bomb_list = []
    for pos, life, strength, direction, owner in _ints(bombs, 5, "bombs"):
        if pos not in cells or not 1 <= life <= 99 or not 1 <= strength <= 99 \
                or not 0 <= direction <= 4 or not 0 <= owner < cfg.num_agents:
            raise WireError("state: a bomb has an impossible field")
        bomb_list.append(Bomb(pos, life, strength, direction, owner))
    flame_list = []
    for pos, life in _ints(flames, 2, "flames"):
        if pos not in cells or not 0 <= life <= 2:
            raise WireError("state: a flame has an impossible field")
        flame_list.append(Flame(pos, life))
    item_list = []
    for cell, code in _ints(items, 2, "items"):
        if cell not in cells or code not in (6, 7, 8):
            raise WireError("state: an item has an impossible field")
        item_list.append((cell, code))
    state = State(cfg, step_count, board, tuple(agent_list), tuple(bomb_list),
                  tuple(flame_list), tuple(item_list))
    problems = is_consistent(state)
    if problems:
        raise WireError(f"state: inconsistent: {problems[0]}")
    _check_holdable(state, "state")
    return state


def _check_holdable(state: State, what: str) -> None:
    """Refuse, as bad input, a consistent state no game reaches and the compiled search
    cannot hold (two items on one cell, too many flames): met inside the kernel it would be
    answered as an internal error."""
    problems = capacity_problems(state)
    if problems:
        raise WireError(f"{what}: no game holds this: {problems[0]}")


# -- messages ------------------------------------------------------------------------------


def pack(message: dict[str, Any]) -> bytes:
    return msgpack.packb({"v": VERSION, **message}, use_bin_type=True)


def plan_request(request_id: int, state: State, agent_id: int, deadline_ms: float,
                 settings: dict[str, Any] | None = None, seed: int | None = None,
                 as_json: bool = False) -> bytes:
    """Encode a ``plan`` request (compact state unless ``as_json``)."""
    message: dict[str, Any] = {"kind": PLAN, "id": request_id, "agent_id": agent_id,
                               "deadline_ms": float(deadline_ms), "settings": settings or {},
                               "seed": seed}
    if as_json:
        message["state_json"] = state_to_dict(state)
    else:
        message["state"] = encode_state(state)
    return pack(message)


def stats_request(request_id: int) -> bytes:
    return pack({"kind": STATS, "id": request_id})


# `SearchResult.to_dict` is `dataclasses.asdict`, which deep-copies (~20 us); a reply only
# needs the field values, which are already plain ints, floats, tuples and bools.
_RESULT_FIELDS = tuple(f.name for f in dataclass_fields(SearchResult))


def result_reply(request_id: int, result: SearchResult) -> bytes:
    return pack({"kind": RESULT, "id": request_id,
                 "result": {name: getattr(result, name) for name in _RESULT_FIELDS}})


def error_reply(request_id: int | None, code: str, reason: str) -> bytes:
    return pack({"kind": ERROR, "id": request_id, "code": code, "reason": reason})


def stats_reply(request_id: int, counters: dict[str, int], workers: list[int],
                busy: list[int] = ()) -> bytes:
    return pack({"kind": STATS, "id": request_id, "counters": counters, "workers": workers,
                 "busy": list(busy)})


def _unpack(data: bytes, null_id: bool = False) -> dict[str, Any]:
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        message = msgpack.unpackb(data, raw=False)
    except Exception as e:
        raise WireError(f"not msgpack ({e})") from None
    if not isinstance(message, dict):
        raise WireError("message must be a map")
    if message.get("v") != VERSION:
        raise WireError(f"protocol version {message.get('v')!r}, this service speaks {VERSION}")
    request_id = message.get("id")
    if request_id is None and null_id:
        return message
    if type(request_id) is not int or not 0 <= request_id < 2**64:
        raise WireError("id must be a non-negative int")
    return message


def peek_id(data: bytes) -> int | None:
    """The request id of a message if one can be read (for error replies), else None."""
    try:
        message = msgpack.unpackb(data, raw=False) if len(data) <= MAX_MESSAGE_BYTES else None
    except Exception:
        return None
    request_id = message.get("id") if isinstance(message, dict) else None
    # Only an id a reply may carry: echoing -1 would make the error reply itself invalid.
    return request_id if type(request_id) is int and 0 <= request_id < 2**64 else None


class PlanRequest:
    """A validated ``plan`` request."""

    __slots__ = ("id", "state", "agent_id", "deadline_ms", "config", "seed")

    def __init__(self, request_id: int, state: State, agent_id: int, deadline_ms: float,
                 config: MCTSConfig, seed: int | None) -> None:
        self.id = request_id
        self.state = state
        self.agent_id = agent_id
        self.deadline_ms = deadline_ms
        self.config = config
        self.seed = seed


class RequestHeader:
    """What the broker needs of a request: its kind, id and (``plan``) deadline."""

    __slots__ = ("deadline_ms", "id", "kind")

    def __init__(self, kind: str, request_id: int, deadline_ms: float) -> None:
        self.kind = kind
        self.id = request_id
        self.deadline_ms = deadline_ms


def _header(message: dict[str, Any]) -> RequestHeader:
    kind = message.get("kind")
    if kind == STATS:
        return RequestHeader(STATS, message["id"], 0.0)
    if kind != PLAN:
        raise WireError(f"kind {kind!r} is not one of {REQUEST_KINDS}")
    deadline_ms = message.get("deadline_ms")
    if type(deadline_ms) not in (int, float) or not 0 < deadline_ms <= MAX_DEADLINE_MS \
            or not math.isfinite(deadline_ms):
        raise WireError(f"deadline_ms must be a number in (0, {MAX_DEADLINE_MS:.0f}]")
    return RequestHeader(PLAN, message["id"], float(deadline_ms))


def decode_header(data: bytes) -> RequestHeader:
    """Validate a request's envelope only (size, msgpack map, version, kind, id and, for a
    ``plan``, the deadline): a few microseconds, where `decode_request` also checks the
    settings and the whole state. Raises `WireError` with the reason."""
    return _header(_unpack(data))


# Validated settings maps, keyed by (defaults, names, value types, values): every request of
# a client carries the same settings, and `dataclasses.replace` with its checks costs ~5 us.
# Only accepted settings are kept; the types are part of the key so that 1 and 1.0 (equal as
# keys) are checked separately.
_CONFIGS: dict[tuple, MCTSConfig] = {}
_MAX_CONFIGS = 256


def _config(defaults: MCTSConfig, settings: Any) -> MCTSConfig:
    if not isinstance(settings, dict):
        raise WireError("settings must be a map")
    try:
        key = (defaults, tuple(settings), tuple(map(type, settings.values())),
               tuple(settings.values()))
        config = _CONFIGS.get(key)
    except TypeError:  # an unhashable value (a list, a map): refused below
        key, config = None, None
    if config is not None:
        return config
    for name, value in settings.items():
        types = SETTING_TYPES.get(name)
        if types is None:
            raise WireError(f"unknown setting {name!r}; known: {sorted(SETTING_TYPES)}")
        if type(value) not in types:
            raise WireError(f"setting {name} has type {type(value).__name__}")
    if settings.get("rollout_policy") == "policy":
        raise WireError("rollout_policy 'policy' needs the actor network: plan in-process")
    if settings.get("leaf_value"):
        raise WireError("leaf_value needs the critic network: plan in-process")
    if (settings.get("rollouts", 1) > MAX_ROLLOUTS or (settings.get("hot_rollouts") or 1)
            > MAX_ROLLOUTS or settings.get("depth", 0) > MAX_DEPTH):
        raise WireError(f"rollouts <= {MAX_ROLLOUTS} and depth <= {MAX_DEPTH} per request")
    try:
        config = replace(defaults, seed=None, **{**VARIANTS_OFF, **settings})
    except (TypeError, ValueError) as e:
        raise WireError(f"settings: {e}") from None
    if key is not None:
        if len(_CONFIGS) >= _MAX_CONFIGS:
            _CONFIGS.clear()
        _CONFIGS[key] = config
    return config


def decode_request(data: bytes, defaults: MCTSConfig = MCTSConfig()) -> PlanRequest | int:
    """Validate a request: a `PlanRequest`, or the id of a ``stats`` request. Raises
    `WireError` with the reason for anything else."""
    message = _unpack(data)
    header = _header(message)
    if header.kind == STATS:
        return header.id
    agent_id = message.get("agent_id")
    deadline_ms = header.deadline_ms
    seed = message.get("seed")
    if seed is not None and (type(seed) is not int or not 0 <= seed < 2**63):
        raise WireError("seed must be nil or an int in [0, 2**63)")
    config = _config(defaults, message.get("settings", {}))
    if "state" in message:
        if not isinstance(message["state"], bytes):
            raise WireError("state must be bytes (the compact form)")
        state = decode_state(message["state"])
    elif "state_json" in message:
        try:
            state = state_from_dict(message["state_json"])
        except (StateFormatError, AttributeError, KeyError, TypeError, ValueError) as e:
            raise WireError(f"state_json: {e}") from None
        problems = is_consistent(state)
        if problems:
            raise WireError(f"state_json: inconsistent: {problems[0]}")
        _check_holdable(state, "state_json")
    else:
        raise WireError("a plan request needs state or state_json")
    if type(agent_id) is not int or not 0 <= agent_id < len(state.agents):
        raise WireError(f"agent_id {agent_id!r} is not an agent of this game")
    return PlanRequest(header.id, state, agent_id, deadline_ms, config, seed)


def decode_reply(data: bytes) -> dict[str, Any]:
    """Validate a reply; returns the message map (``result`` already a `SearchResult`)."""
    message = _unpack(data, null_id=True)
    kind = message.get("kind")
    if kind == RESULT:
        try:
            message["result"] = SearchResult.from_dict(message["result"])
        except (KeyError, TypeError, ValueError) as e:
            raise WireError(f"result: {e!r}") from None
    elif kind == ERROR:
        if message.get("code") not in ERROR_CODES or not isinstance(message.get("reason"), str):
            raise WireError("error reply without a known code and a reason")
    elif kind == STATS:
        if not isinstance(message.get("counters"), dict):
            raise WireError("stats reply without counters")
    else:
        raise WireError(f"reply kind {kind!r} is not result, error or stats")
    return message


__all__ = ["BAD_REQUEST", "BUSY", "DEADLINE", "MAX_DEADLINE_MS", "ERROR_CODES", "INTERNAL", "PLANNER_DIED", "VERSION",
           "PlanRequest", "RequestHeader", "WireError", "decode_header", "decode_reply",
           "decode_request", "decode_state", "encode_state", "error_reply", "pack", "peek_id",
           "plan_request", "result_reply", "stats_reply", "stats_request"]
