"""One joint action from a set of agents: the loop every game driver shares."""
from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np

from ..constants import STOP
from ..observe import observe
from ..state import State
from .base import Agent, ask


def joint_action(state: State, agents: Sequence[Agent],
                 observations: Sequence[dict[str, Any]] | None = None,
                 think: list[float] | None = None) -> list[int]:
    """Ask every living agent for its action, Stop for the dead (as the reference's
    ``env.act``); agents with ``wants_state`` also get ``state=``. ``observations`` default
    to `observe` of each living agent. ``think``, when given, accumulates each agent's CPU
    seconds. An answer that is not an action in 0..5 is refused with the agent named."""
    actions = []
    for slot, (agent, a) in enumerate(zip(agents, state.agents)):
        if not a.alive:
            actions.append(STOP)
            continue
        obs = observations[slot] if observations is not None else observe(state, slot)
        t0 = time.process_time() if think is not None else 0.0
        act = ask(agent, obs, state)
        if think is not None:
            think[slot] += time.process_time() - t0
        if isinstance(act, bool) or not isinstance(act, (int, np.integer)) or not 0 <= act <= 5:
            raise ValueError(f"agent {slot} ({agent!r}) chose {act!r}, not an action in 0..5")
        actions.append(int(act))
    return actions
