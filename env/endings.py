"""How games end: each death's cause, and how close the nearest other agent stood before it.

A question the learning curves cannot answer is *how* a player wins. Against the rule-based
opponent, a planner that models it wins most of its games by the opponent's own bombs,
which an agent that only waits never sees; whether it brings those deaths about by playing
close to the opponent (taking its escape cells) is a matter of where it stood. This module
reads that from recorded games (`env.replays.replay.Replay`): for every death, whose blast
killed the agent (its own, another's, or both), and the Manhattan distance to the nearest
other living agent over the steps before it.

Pure functions over replays and the states they replay to; `pi-a3c analyze endings` plays
the games and prints `endings_report`.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Iterable, Sequence

from .replays.replay import Replay, replay
from .state import State

OWN, OTHER, BOTH, UNKNOWN = "own bomb", "another's bomb", "own and another's", "unknown"
CAUSES = (OWN, OTHER, BOTH, UNKNOWN)


@dataclass(frozen=True)
class Death:
    """One agent's death in one game."""

    game: int
    slot: int
    step: int
    """The step count of the state in which the agent is dead."""
    cause: str
    """`OWN`, `OTHER` or `BOTH`: whose blasts and flames covered its cell (the replay's
    ``by`` and ``burned_by``); `UNKNOWN` where the replay names no owner (a version-1
    replay keeps no flame owners)."""
    nearest: tuple[int | None, ...]
    """Manhattan distance to the nearest other living agent in each of the states before
    the death (oldest first; None where no other agent lived)."""

    @property
    def closest(self) -> int | None:
        """The smallest of `nearest` (None when no other agent lived in the window)."""
        seen = [d for d in self.nearest if d is not None]
        return min(seen) if seen else None


def nearest_other(state: State, slot: int) -> int | None:
    """Manhattan distance from ``slot`` to the nearest other living agent of ``state``."""
    n = state.config.board_size
    r, c = divmod(state.agents[slot].position, n)
    best = None
    for other in state.agents:
        if other.id == slot or not other.alive:
            continue
        ro, co = divmod(other.position, n)
        d = abs(r - ro) + abs(c - co)
        best = d if best is None else min(best, d)
    return best


def cause_of(slot: int, by: Iterable[int]) -> str:
    """Whose blasts killed ``slot``: its own, another's, both, or unknown (no owner)."""
    owners = set(by)
    if not owners:
        return UNKNOWN
    own, others = slot in owners, bool(owners - {slot})
    return BOTH if own and others else OWN if own else OTHER


def deaths_of(rep: Replay, game: int = 0, window: int = 6) -> list[Death]:
    """Every death of a replayed game, with the distances over the ``window`` states before
    it (``window`` >= 1)."""
    if window < 1:
        raise ValueError(f"window must be at least 1, got {window}")
    deaths = rep.result.get("deaths", {})
    if not deaths:
        return []
    states = list(replay(rep, verify=False))
    out = []
    for key, entry in sorted(deaths.items(), key=lambda kv: (kv[1]["step"], int(kv[0]))):
        slot, step = int(key), int(entry["step"])
        owners = list(entry.get("by", ())) + list(entry.get("burned_by", ()))
        before = [s for s in states if step - window <= s.step_count < step]
        out.append(Death(game, slot, step, cause_of(slot, owners),
                         tuple(nearest_other(s, slot) for s in before)))
    return out


def outcome_of(rep: Replay, slot: int) -> str:
    """``"win"``, ``"tie"`` or ``"loss"`` for ``slot`` in a finished game (a game cut short,
    ``Incomplete``, counts as a tie: nobody won it)."""
    if rep.result["result"] == "Win":
        return "win" if slot in rep.result.get("winners", ()) else "loss"
    return "tie"


def endings_report(agents: Sequence[str], results: Sequence[Counter], deaths: Sequence[Death],
                   games: int, window: int) -> str:
    """The table `pi-a3c analyze endings` prints: per seat its W/T/L, and its deaths by cause
    with how close the nearest other agent came in the ``window`` steps before each."""
    lines = []
    for slot, spec in enumerate(agents):
        res = results[slot]
        lines.append(f"seat {slot} ({spec}): win {res['win']} / tie {res['tie']} / loss "
                     f"{res['loss']} of {games}")
        mine = [d for d in deaths if d.slot == slot]
        for cause in CAUSES:
            these = [d for d in mine if d.cause == cause]
            if not these:
                continue
            closest = Counter(d.closest for d in these)
            near = sum(1 for d in these if d.closest is not None and d.closest <= 2)
            shown = ", ".join(f"{'-' if k is None else k}: {v}" for k, v in sorted(
                closest.items(), key=lambda kv: (kv[0] is None, kv[0] or 0)))
            lines.append(f"  died by {cause}: {len(these)}; the nearest other agent within 2 "
                         f"cells in the last {window} steps in {near} ({near / len(these):.0%});"
                         f" closest distance: {shown}")
        if not mine:
            lines.append("  no deaths")
    return "\n".join(lines)
