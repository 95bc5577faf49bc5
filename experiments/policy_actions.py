"""What a trained policy does with its moves: ``pi-a3c analyze policy RUN_DIR``.

An evaluation's win rate says a greedy policy ties every game; it does not say whether the
policy stands still, walks into a wall, or wanders. This plays the policy (greedy or
sampled) in the learner's seat against an opponent and counts its actions: the share of
each action over all its moves, and the games it played with one action only (at least
`ONE_ACTION_SHARE` of its moves), which is what a policy that does not read the board does
(docs/results.md, section 10).

It also counts the games whose state came back: a state (everything but the step count)
equal to one the game had already been in. For a greedy policy against Static, that is a
cycle the game never leaves, so a tie to the last step, whichever actions make it up
(walking into a wall, stopping, or stepping back and forth): the rules draw no random
numbers, Static never acts, and what the greedy network sees is then a function of the
state alone; for a network with the recent-cells plane (`TrainConfig.recent_cells`), of
the state and its last 6 cells, so the watch then counts a repeat of both. Against an
opponent with a memory or a random stream (the rule-based agents, another network), or for
a sampled policy, a repeat says only that the game went back to where it was.

With a teacher (``--teacher SPEC``: the demonstrator's search, e.g. ``mcts:75:rule-based``,
or its agent), the teacher is asked in every state the policy acts in, and the report says
how often the policy plays the teacher's choice there and its cross-entropy to it, quiet
states (no bomb, no flame) apart. That is imitation measured where it matters, in the
states the learner's own play reaches (DAgger's point): a held-out loss on the teacher's
recorded games (`pi-a3c analyze planner`) can be low while the learner, a few mistakes in,
is in states the teacher never showed it. Against it stands the entropy of the teacher's
choices' marginal, which a policy blind to the board would reach at best. For a search
teacher the moves where its search was decisive (its Q values tell the actions apart by
`DECISIVE_QGAP`: the escapes and kills that win its games, beside the quiet moves where its
choice is a tie broken by rule) are counted apart too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

import planner_service  # noqa: F401  (registers mcts, which a spec may name)
import workers  # noqa: F401  (registers policy: a trained network as a player)
from env.constants import ACTION_NAMES, NUM_ACTIONS
from env.agents import make_agent
from env.agents.base import Agent, ask
from env.play import GameRecord, game_seed, play_game
from env.rules import StepResult
from env.features import RecentCells
from env.state import State
from experiments.diagnose import entropy, is_quiet
from planner_service.settings import decisive
from workers.policy_agent import PolicyAgent

ONE_ACTION_SHARE = 0.9
"""A game counts as played with one action when that action made this share of the moves."""
DECISIVE_QGAP = 0.1
"""A search teacher's choice is decisive when its Q leads every other visited action's by
this much (the q-gap test of the imitation gate, at its default threshold)."""


@dataclass
class PolicyActions:
    """One policy's moves over a match (slot 0; only the steps it was alive)."""

    spec: str
    opponent: str
    game: str
    games: int
    wins: int = 0
    ties: int = 0
    losses: int = 0
    moves: int = 0
    counts: list[int] = field(default_factory=lambda: [0] * NUM_ACTIONS)
    one_action_games: int = 0
    lengths: list[int] = field(default_factory=list)
    repeat_steps: list[int] = field(default_factory=list)
    """Per game whose state came back, the step at which it first did."""
    cycle_lengths: list[int] = field(default_factory=list)
    """Per such game, the steps between the two equal states: 1 for a policy that stands
    still or pushes against a wall, 2 for one that steps back and forth between two cells."""
    teacher: TeacherAgreement | None = None

    @property
    def shares(self) -> list[float]:
        return [c / self.moves if self.moves else 0.0 for c in self.counts]

    def add(self, record: GameRecord, first_repeat: int | None = None,
            cycle_length: int | None = None) -> None:
        """Count one finished game of slot 0 (``first_repeat``: the step at which its state
        first came back, if it did, ``cycle_length`` steps after it was first seen)."""
        alive_moves = record.decisions[0]
        mine = [joint[0] for joint in record.actions[:alive_moves]]
        game = [0] * NUM_ACTIONS
        for action in mine:
            game[action] += 1
        self.moves += len(mine)
        self.counts = [a + b for a, b in zip(self.counts, game)]
        self.one_action_games += bool(mine) and max(game) >= ONE_ACTION_SHARE * len(mine)
        self.lengths.append(record.steps)
        if first_repeat is not None:
            self.repeat_steps.append(first_repeat)
            self.cycle_lengths.append(cycle_length)
        if 0 in record.winners:
            self.wins += 1
        elif record.winners:
            self.losses += 1
        else:
            self.ties += 1

    def summary(self) -> str:
        shares = ", ".join(f"{name} {share:.0%}" for name, share in zip(ACTION_NAMES,
                                                                         self.shares))
        mean = sum(self.lengths) / len(self.lengths) if self.lengths else 0.0
        # The cycle reading holds only for a greedy policy against Static (module doc).
        cycle = (" (for a greedy policy against Static a cycle to the end)"
                 if self.spec.endswith(":greedy") and self.opponent == "static" else "")
        lengths = sorted(set(self.cycle_lengths))
        first = (f", first at step {min(self.repeat_steps)}-{max(self.repeat_steps)}; cycle "
                 f"lengths (steps): " + ", ".join(f"{n} in {self.cycle_lengths.count(n)}"
                                                  for n in lengths)
                 if self.repeat_steps else "")
        return (f"{self.spec} vs {self.opponent} on {self.game}, {self.games} games: "
                f"W/T/L {self.wins}/{self.ties}/{self.losses}, mean length {mean:.0f}\n"
                f"  action shares: {shares}\n"
                f"  games played with one action (>= {ONE_ACTION_SHARE:.0%} of its moves): "
                f"{self.one_action_games} of {self.games}\n"
                f"  games whose state came back{cycle}: {len(self.repeat_steps)} of "
                f"{self.games}{first}"
                + ("\n" + self.teacher.summary() if self.teacher is not None else ""))


def _entropy(counts: list[int]) -> float:
    """The entropy of the distribution ``counts`` make (nan for none)."""
    total = sum(counts)
    return entropy(np.asarray(counts, dtype=np.float64) / total) if total else math.nan


@dataclass
class TeacherAgreement:
    """The teacher's choices in the states the policy's own games reached, against the
    policy's moves and probabilities there; quiet states (`experiments.diagnose.is_quiet`)
    and the rest apart (index 0 and 1)."""

    teacher: str
    moves: list[int] = field(default_factory=lambda: [0, 0])
    agreed: list[int] = field(default_factory=lambda: [0, 0])
    """Moves where the policy played the teacher's choice."""
    nll: list[float] = field(default_factory=lambda: [0.0, 0.0])
    """Sum of -log(the policy's probability of the teacher's choice)."""
    choices: list[list[int]] = field(default_factory=lambda: [[0] * NUM_ACTIONS,
                                                              [0] * NUM_ACTIONS])
    """The teacher's choices per action."""
    searched: int = 0
    """Moves where the teacher searched (it has a `SearchResult`: an mcts teacher)."""
    decisive: int = 0
    """Of those, the moves whose search was decisive by the q-gap test (`DECISIVE_QGAP`):
    where its values tell the actions apart (a bomb to escape, a kill), not rollout noise."""
    decisive_agreed: int = 0
    decisive_choices: list[int] = field(default_factory=lambda: [0] * NUM_ACTIONS)

    def add(self, quiet: bool, action: int, teacher_action: int, probs,
            decisive: bool | None = None) -> None:
        """Count one move (``decisive``: None for a teacher that did not search)."""
        kind = 0 if quiet else 1
        self.moves[kind] += 1
        self.agreed[kind] += action == teacher_action
        self.nll[kind] -= math.log(max(float(probs[teacher_action]), 1e-12))
        self.choices[kind][teacher_action] += 1
        if decisive is not None:
            self.searched += 1
            if decisive:
                self.decisive += 1
                self.decisive_agreed += action == teacher_action
                self.decisive_choices[teacher_action] += 1

    def agreement(self, kind: int | None = None) -> float:
        moves = sum(self.moves) if kind is None else self.moves[kind]
        agreed = sum(self.agreed) if kind is None else self.agreed[kind]
        return agreed / moves if moves else math.nan

    def cross_entropy(self, kind: int | None = None) -> float:
        moves = sum(self.moves) if kind is None else self.moves[kind]
        nll = sum(self.nll) if kind is None else self.nll[kind]
        return nll / moves if moves else math.nan

    def marginal_entropy(self, kind: int | None = None) -> float:
        counts = ([a + b for a, b in zip(*self.choices)] if kind is None
                  else self.choices[kind])
        return _entropy(counts)

    def summary(self) -> str:
        def three(measure, fmt: str) -> str:
            return (f"{format(measure(), fmt)} (quiet {format(measure(0), fmt)}, other "
                    f"{format(measure(1), fmt)})")

        counts = [a + b for a, b in zip(*self.choices)]
        total = sum(counts)
        shares = ", ".join(f"{name} {c / total:.0%}" for name, c in zip(ACTION_NAMES, counts)
                           ) if total else "none"
        return (f"  teacher {self.teacher}, asked in the policy's own states: the policy "
                f"played its choice in {three(self.agreement, '.1%')} of {sum(self.moves)} "
                f"moves ({self.moves[0]} quiet)\n"
                f"  cross-entropy to the teacher's choices {three(self.cross_entropy, '.3f')}; "
                f"their marginal's entropy (a board-blind policy's best) "
                f"{three(self.marginal_entropy, '.3f')}\n"
                f"  the teacher's choices: {shares}" + self._decisive_line())

    def _decisive_line(self) -> str:
        if not self.searched:
            return ""
        if not self.decisive:
            return (f"\n  decisive searches (q-gap {DECISIVE_QGAP}): none of "
                    f"{self.searched}")
        shares = ", ".join(f"{name} {c / self.decisive:.0%}"
                           for name, c in zip(ACTION_NAMES, self.decisive_choices))
        return (f"\n  decisive searches (q-gap {DECISIVE_QGAP}): {self.decisive} of "
                f"{self.searched} ({self.decisive / self.searched:.1%}); the policy played "
                f"their choice in {self.decisive_agreed / self.decisive:.1%}; their choices: "
                f"{shares}")


class Shadowed(Agent):
    """The policy in its seat, playing its own moves, with a teacher asked in every state
    it acts in (given the same observation and state, so a teacher with a memory of the
    episode, as the rule-based agent, keeps one of this game)."""

    wants_state = True

    def __init__(self, policy: PolicyAgent, teacher: Agent, agreement: TeacherAgreement
                 ) -> None:
        super().__init__()
        self.policy = policy
        self.teacher = teacher
        self.agreement = agreement

    def init_agent(self, agent_id, config) -> None:
        super().init_agent(agent_id, config)
        self.policy.init_agent(agent_id, config)
        self.teacher.init_agent(agent_id, config)

    def reset(self) -> None:
        self.policy.reset()
        self.teacher.reset()

    def episode_end(self, reward: int) -> None:
        self.policy.episode_end(reward)
        self.teacher.episode_end(reward)

    def shutdown(self) -> None:
        self.policy.shutdown()
        self.teacher.shutdown()

    def act(self, observation, state: State | None = None) -> int:
        teacher_action = int(ask(self.teacher, observation, state))
        probs = self.policy.probabilities(observation)
        action = self.policy.choose(probs)
        result = getattr(self.teacher, "last_result", None)  # an mcts teacher's search
        self.agreement.add(is_quiet(state), action, teacher_action, probs,
                           None if result is None
                           else decisive(result, "q-gap", DECISIVE_QGAP))
        return action


class RepeatWatch:
    """A `play_game` renderer that notes the first step whose state equals an earlier one
    of the same game; with ``recent_of`` (an agent id), whose state and that agent's last
    cells (`env.features.RecentCells`, what a recent-cells network sees) both do."""

    def __init__(self, recent_of: int | None = None) -> None:
        self.recent_of = recent_of
        self._recent = RecentCells() if recent_of is not None else None
        self.seen: dict[tuple, int] = {}
        """State key -> the step it was first seen at."""
        self.first_repeat: int | None = None
        self.cycle_length: int | None = None

    def __call__(self, state: State, result: StepResult | None) -> None:
        if self.first_repeat is not None:
            return
        # Everything but the step count, which always differs. The fields are immutable
        # values (bytes and tuples of named tuples), so the tuple of them is a key. Flames
        # keep their owners, which do not change play: a repeat can be missed, never
        # invented.
        key: tuple = (state.board, state.agents, state.bombs, state.flames, state.items)
        if self._recent is not None:
            agent = state.agents[self.recent_of]
            self._recent.see(state.step_count, agent.position if agent.alive else -1)
            key += (tuple(self._recent.history()),)
        if key in self.seen:
            self.first_repeat = state.step_count
            self.cycle_length = state.step_count - self.seen[key]
        else:
            self.seen[key] = state.step_count


def policy_actions(spec: str, opponent: str = "static", game: str = "mini", games: int = 20,
                   seed: int = 0, teacher: str | None = None) -> PolicyActions:
    """Play ``spec`` (an agent spec, e.g. ``policy:RUN_DIR:greedy``) against ``opponent``
    for ``games`` games and count its moves; with ``teacher`` (an agent spec), also ask the
    teacher in every state the policy acts in (``out.teacher``, a `TeacherAgreement`).
    The policy's games are the same with a teacher as without."""
    out = PolicyActions(spec, opponent, game, games)
    if teacher is not None:
        out.teacher = TeacherAgreement(teacher)
    for index in range(games):  # as `run_games` seeds them, keeping every game's actions
        agents = [make_agent(s, seed=game_seed(seed, index, slot))
                  for slot, s in enumerate((spec, opponent))]
        learner = agents[0]
        if teacher is not None:
            if not isinstance(learner, PolicyAgent):
                for agent in agents:
                    agent.shutdown()
                raise ValueError(f"--teacher compares a trained policy's probabilities with "
                                 f"the teacher's choices; {spec!r} is not a policy")
            # The teacher's seed is its own (slot 2's), so the two seats' are unchanged.
            agents[0] = Shadowed(learner, make_agent(teacher, seed=game_seed(seed, index, 2)),
                                 out.teacher)
        watch = RepeatWatch(0 if isinstance(learner, PolicyAgent) and learner.model.recent_cells
                            else None)
        try:
            out.add(play_game(game, agents, game_seed(seed, index), render=watch),
                    watch.first_repeat, watch.cycle_length)
        finally:
            for agent in agents:
                agent.shutdown()
    return out


__all__ = ["DECISIVE_QGAP", "ONE_ACTION_SHARE", "PolicyActions", "RepeatWatch", "Shadowed", "TeacherAgreement",
           "policy_actions"]
