"""The planner as a player: ``mcts[:ROLLOUTS[:OPTION...]]`` for ``make_agent``.

Options after the rollout count, each its own ``:``-separated token: ``dN`` rollout depth,
``msX`` time budget per move in ms (replaces the count), ``cX`` UCB constant, ``gX``
discount, ``hotN`` N simulations when a bomb, flame or opponent is near (``MCTSConfig.
hot_rollouts``; ``rX`` sets how near, in cells), ``random``, ``rule-based`` or ``safe``
rollout policy, ``jit`` or ``python`` search engine (default: the compiled search, which
runs all three), ``random-ties`` to break ties among the most visited actions at random,
``progressX`` to value a rollout left undecided by its progress towards the nearest enemy
at weight X (`MCTSConfig.leaf_progress`, `planner_service.progress`), and
``fallback-AGENT`` (e.g. ``fallback-rule-based``) to act as that agent wherever the search
is not decisive, by the test ``qgapX`` (the chosen action's Q leads every other visited one by
X, the default 0.1) or ``marginX`` (its visits lead by a share X).
Examples: ``mcts``, ``mcts:75``, ``mcts:150:d20``, ``mcts:75:rule-based``, ``mcts:75:safe``,
``mcts:ms50``, ``mcts:75:python``, ``mcts:50:hot150``, ``mcts:75:safe:progress0.5``."""
from __future__ import annotations

from dataclasses import replace
from typing import Any, NamedTuple


from env.agents.base import Agent
from env.state import State

from .mcts import COMPILED_POLICIES, MCTSConfig, SearchResult, search
from .settings import decisive


def parse_spec(argument: str | None, base: MCTSConfig = MCTSConfig()) -> MCTSConfig:
    """The `MCTSConfig` an agent argument such as ``"150:d20"`` describes."""
    if not argument:
        return base
    changes: dict[str, Any] = {}
    try:
        for token in argument.split(":"):
            if token.isdigit():
                changes["rollouts"] = int(token)
            elif token in COMPILED_POLICIES:
                changes["rollout_policy"] = token
            elif token in ("jit", "python"):
                changes["engine"] = token
            elif token == "random-ties":
                changes["tie_break"] = "random"
            elif token.startswith("progress"):
                changes["leaf_progress"] = float(token[len("progress"):])
            elif token.startswith("ms"):
                changes["budget_ms"] = float(token[2:])
            elif token.startswith("hot") and token[3:].isdigit():
                changes["hot_rollouts"] = int(token[3:])
            elif token.startswith("r") and token[1:].isdigit():
                changes["hot_radius"] = int(token[1:])
            elif token.startswith("d") and token[1:].isdigit():
                changes["depth"] = int(token[1:])
            elif token.startswith("c"):
                changes["c"] = float(token[1:])
            elif token.startswith("g"):
                changes["discount"] = float(token[1:])
            else:
                raise ValueError(f"unknown option {token!r}")
        return replace(base, **changes)
    except ValueError as e:
        raise ValueError(f"bad mcts agent spec {argument!r}: {e} (expected e.g. 'mcts:75', "
                         f"'mcts:150:d20', 'mcts:75:rule-based', 'mcts:75:safe', 'mcts:ms50', "
                         f"'mcts:50:hot150')") from None


class Fallback(NamedTuple):
    """Where a search is not decisive (`settings.decisive` by ``gate`` at ``threshold``),
    act as the agent ``spec`` instead."""

    spec: str
    gate: str = "q-gap"
    threshold: float = 0.1


def split_fallback(argument: str | None) -> tuple[str | None, Fallback | None]:
    """The search's part of an agent argument and its fallback, if it names one
    (``75:fallback-rule-based:qgap0.05`` -> ``75``, ``Fallback("rule-based", "q-gap", 0.05)``)."""
    if not argument:
        return argument, None
    rest, spec, gate, threshold = [], None, "q-gap", 0.1
    for token in argument.split(":"):
        if token.startswith("fallback-") and len(token) > len("fallback-"):
            spec = token[len("fallback-"):]
        elif token.startswith("qgap") or token.startswith("margin"):
            gate = "q-gap" if token.startswith("qgap") else "margin"
            number = token[4:] if gate == "q-gap" else token[6:]
            try:
                threshold = float(number)
            except ValueError:
                raise ValueError(f"bad mcts agent spec {argument!r}: {token!r} needs a number "
                                 f"(e.g. qgap0.1, margin0.2)") from None
        else:
            rest.append(token)
    if spec is None:
        if len(rest) != len(argument.split(":")):
            raise ValueError(f"bad mcts agent spec {argument!r}: a decisiveness test without "
                             f"a fallback-AGENT")
        return argument, None
    return ":".join(rest), Fallback(spec, gate, threshold)


class MCTSAgent(Agent):
    """Plans every move with `search` on the true state it is given (``wants_state``).

    With a `Fallback`, a move whose search was not decisive is the fallback agent's: the
    search decides where its values tell the actions apart (a blast to escape, a kill), the
    agent elsewhere (where every value is about 0 and the search's choice is rollout
    noise). The fallback agent is asked every move, so its memory of the episode holds."""

    name = "mcts"
    wants_state = True

    def __init__(self, config: MCTSConfig = MCTSConfig(), seed: int | None = None,
                 fallback: Fallback | None = None) -> None:
        super().__init__(seed)
        self.mcts_config = config
        self.last_result: SearchResult | None = None
        self.fallback = fallback
        self.fallback_agent: Agent | None = None
        self.fell_back = 0
        """Moves the fallback agent chose (of ``moves``)."""
        self.moves = 0
        if fallback is not None:
            from env.agents import make_agent

            self.fallback_agent = make_agent(fallback.spec, seed=int(self.rng.integers(2**31)))

    def init_agent(self, agent_id: int, game_config: Any) -> None:
        super().init_agent(agent_id, game_config)
        if self.fallback_agent is not None:
            self.fallback_agent.init_agent(agent_id, game_config)

    def reset(self) -> None:
        super().reset()
        if self.fallback_agent is not None:
            self.fallback_agent.reset()

    def shutdown(self) -> None:
        if self.fallback_agent is not None:
            self.fallback_agent.shutdown()
        super().shutdown()

    def act(self, observation: dict[str, Any], state: State | None = None) -> int:
        if state is None:
            raise ValueError("the mcts agent plans on the game state: call act(obs, state=...)")
        if self.agent_id is None:
            raise ValueError("init_agent(agent_id, config) must be called before act")
        self.last_result = search(state, self.agent_id, self.mcts_config, self.rng)
        self.last_visits = self.last_result.visits
        self.moves += 1
        if self.fallback_agent is None:
            return self.last_result.action
        from env.agents import ask

        other = int(ask(self.fallback_agent, observation, state))
        if decisive(self.last_result, self.fallback.gate, self.fallback.threshold):
            return self.last_result.action
        self.fell_back += 1
        return other


def make_mcts_agent(argument: str | None, seed: int | None) -> MCTSAgent:
    """Factory registered as ``mcts``."""
    search_part, fallback = split_fallback(argument)
    if fallback is not None:
        from env.agents import agent_names

        if fallback.spec.partition(":")[0] not in agent_names():
            raise ValueError(f"bad mcts agent spec {argument!r}: unknown fallback agent "
                             f"{fallback.spec!r}")
    return MCTSAgent(parse_spec(search_part), seed, fallback)


__all__ = ["Fallback", "MCTSAgent", "make_mcts_agent", "parse_spec", "split_fallback"]
