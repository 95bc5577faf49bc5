"""Playing the game for learning: N games of one learner against scripted opponents,
stepped in lockstep and cut into segments of at most t_max steps (the unit of one A3C
update), with the per-episode reports.

A `Match` is one such game (`KernelMatch`: stepped by the compiled kernel, as workers and
evaluation run it). `BatchCollector` plays a worker's matches together and asks its actor
once per step for all of them: ``act(features [B, P, n, n], games) -> actions``
(`BatchActor`). The same collection serves the A3C workers (`network_actor`: sample from
the network), the demonstrators (the planner or an expert, `workers.actors`) and
evaluation (greedy or sampled network).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch

from env import GameType, Result, StepResult, get_config, new_game, outcome, step
from env.constants import STOP
from env.board import START_LAYOUTS, draws_start_layouts, start_layout
from env.agents import StaticAgent, ask, make_agent
from env.features import FeatureEncoder, plane_count
from env.compiled.kernel import (AGENT_ALIVE, AGENT_FIELDS, C_AGENT, Workspace, death_info, layout,
                        pack, step_inplace, unpack)
from env.compiled.kernel_obs import PlaneEncoder
from env.agents.compiled_rule_based import CompiledRuleBasedAgent
from env.compiled.rule_based import MEM_LEN, decide_seats
from env.observe import observe
from env.agents.safety import safe_actions
from env.state import State

from parameter_server.protocol import episode_report

from .losses import masked_logits
from .seeding import BOARDS, LAPSES, OPPONENT, as_sequence, generator, int_seed

@dataclass
class Segment:
    """Up to t_max consecutive steps of one episode, seen by the learner."""

    features: np.ndarray
    """[T, P, n, n] float32: the learner's planes before each action (P = `Match.planes`)."""
    actions: np.ndarray
    """[T] int64: the actions taken (the planner's, for a demonstrator)."""
    rewards: np.ndarray
    """[T] float32: the learner's reward after each step (the game's sparse rewards)."""
    first_step: int
    """Step count of the game at the segment's first state."""
    done: bool
    """Whether the segment ended the learner's episode (no bootstrap then)."""
    next_features: np.ndarray | None
    """[P, n, n] planes of the state after the last step when not done (for the bootstrap)."""
    episodes: list[dict[str, Any]] = field(default_factory=list)
    """Reports of the episode this segment finished (at most one)."""
    allowed: np.ndarray | None = None
    """[T, 6] bool: the actions the action filter allowed before each step (`env.agents.safety`);
    None when the filter is off."""
    targets: np.ndarray | None = None
    """[T, 6] float32: the demonstrator's soft imitation target of each step (the search's
    visit shares, `TrainConfig.imitation_target` "visits"); None otherwise."""

    def __len__(self) -> int:
        return len(self.actions)


class Match:
    """The learner against ``opponent`` agents, one episode after another.

    The learner's seat is drawn each episode (on ``mini`` the corners are drawn too), so it
    learns to play either agent id. Its episode ends when the game ends or when it dies.

    Its rewards are the game's (docs/rules.md, "Rewards"). A death settles the learner's
    score at once in FFA (-1) and OneVsOne (the game ends), but not in a team game: there the
    dead player's teammate plays on and both get their team's result when the game ends. So
    when the learner dies in a team game with its teammate alive, the game is played out (the
    learner dead, the others acting as usual) and the learner's reward for its last step is
    that final result, discounted by ``discount`` once per step played out: exactly the
    return it would see had it sat through those steps, where nothing it does counts. (Ending
    the episode at the death with the game's 0 made dying worth more than losing.)"""

    def __init__(self, game: str, opponent: str, seed: int | np.random.SeedSequence,
                 discount: float = 1.0, start_layout: str | None = None,
                 stratified: bool = False, recent_cells: bool = False) -> None:
        self.config = get_config(game)
        self.discount = float(discount)
        self.start_layout = start_layout
        """Every episode starts in this layout (`env.board.START_LAYOUTS`; evaluation by
        layout) when set; else as the game draws it."""
        if stratified and (start_layout is not None or not draws_start_layouts(self.config)):
            raise ValueError(f"stratified start layouts need a two-agent game that draws its "
                             f"corners and no fixed start_layout ({game})")
        self.stratified = stratified
        """Each episode's layout drawn uniformly among `START_LAYOUTS` (``train_layouts``)."""
        self.episode_layout: str | None = None
        """The current episode's start layout (two-agent games; None otherwise)."""
        # Boards and seats, and each opponent, draw from their own children of the seed
        # (`workers.seeding`), never from a stream another component also draws from.
        seq = as_sequence(seed)
        self.rng = generator(seq, BOARDS)
        n_agents = self.config.num_agents
        self.opponents = [make_agent(opponent, seed=int_seed(seq, OPPONENT, i))
                          for i in range(n_agents)]
        self.planes = plane_count(recent_cells)
        """Planes of the learner's features: 28, or 29 with ``recent_cells``
        (`env.features.RecentCells`)."""
        self.encoders = [FeatureEncoder(self.config, i, recent_cells) for i in range(n_agents)]
        self.lapse = 0.0
        """The chance that each opponent move is replaced by Stop (`TrainConfig.opponent_lapse`;
        the worker sets it from its weights' version). Drawn from a stream of its own, and
        only when above 0, so a match without lapses plays as it always did."""
        self._lapses = generator(seq, LAPSES)
        self.episodes = 0
        self._new_episode()

    def _new_episode(self) -> None:
        layout = self.start_layout
        if self.stratified:  # drawn from the boards' stream, so a seed still repeats
            layout = START_LAYOUTS[int(self.rng.integers(len(START_LAYOUTS)))]
        state = new_game(self.config, int(self.rng.integers(2**31)), layout)
        self.state = state
        self.episode_layout = start_layout(state) if self.config.num_agents == 2 else None
        self.learner = int(self.rng.integers(self.config.num_agents))
        for i, agent in enumerate(self.opponents):
            agent.init_agent(i, self.config)
            agent.reset()
        self.encoders[self.learner].reset()
        self.reward = 0.0

    def features(self, out: np.ndarray | None = None) -> np.ndarray:
        """The learner's planes of the current state, [planes, n, n] float32 (written into
        ``out`` when given)."""
        return self.encoders[self.learner].encode(observe(self.state, self.learner), out)

    def allowed(self) -> np.ndarray:
        """[6] bool: the learner's safe actions now (`env.agents.safety.safe_actions`)."""
        return safe_actions(observe(self.state, self.learner))

    def _actions(self, learner_action: int) -> list[int]:
        """The joint action: the learner's, and each living opponent's on its observation."""
        actions = [0] * self.config.num_agents
        for agent in self.state.agents:
            if agent.id == self.learner or not agent.alive:
                continue
            opp = self.opponents[agent.id]
            obs = observe(self.state, agent.id)
            actions[agent.id] = int(ask(opp, obs, self.state))
        if self.lapse > 0:
            self._lapse(actions)
        actions[self.learner] = int(learner_action)
        return actions

    def _lapse(self, actions: Any) -> None:
        """Replace each opponent's action by Stop with probability ``lapse`` (one draw per
        seat, the learner's included, so the stream does not depend on who is alive). A
        team game's teammate of the learner is not an opponent: it never lapses."""
        draws = self._lapses.random(len(actions))
        team = self.config.team_of(self.learner)
        for i in range(len(actions)):
            if i not in team and draws[i] < self.lapse:
                actions[i] = STOP

    def advance(self, action: int) -> tuple[float, dict[str, Any] | None]:
        """Play ``action`` for the learner; the opponents act on their own observations.
        Returns the learner's reward and, when its episode ended, its report (the next
        episode has then begun)."""
        result = step(self.state, self._actions(action))
        self.state = result.state
        return self._judge(result)

    def _judge(self, result: StepResult) -> tuple[float, dict[str, Any] | None]:
        """The learner's reward of the step that gave ``result`` (whose state is now
        ``self.state``) and, when that step ended its episode, its report."""
        reward = float(result.rewards[self.learner])
        me = self.state.agents[self.learner]
        if not (result.done or not me.alive):
            self.reward += reward
            return reward, None
        me_id = self.learner
        suicide = me_id in result.info.get("burned_by", {}).get(me_id, [])
        suicide_blast = me_id in result.info.get("deaths", {}).get(me_id, [])
        length = self.state.step_count
        if not result.done and self.config.game_type == GameType.Team:
            result, played_out = self._play_out()
            final = float(result.rewards[self.learner])
            reward += final * self.discount ** played_out
            self.reward += final
        else:
            self.reward += reward
        for i, opp in enumerate(self.opponents):
            if i != self.learner:
                opp.episode_end(int(result.rewards[i]))
        info = result.info
        if info.get("result") == Result.Win and self.learner in info.get("winners", []):
            outcome = "win"
        elif info.get("result") == Result.Tie:
            outcome = "tie"
        else:
            outcome = "loss"
        report = episode_report(self.reward, length, outcome, suicide, suicide_blast,
                                self.lapse)
        self.episodes += 1
        self._new_episode()
        return reward, report

    def _play_out(self) -> tuple[StepResult, int]:
        """Step the game to its end with the (dead) learner standing by; returns the last
        step's result and how many steps that took (rare: the reference step is enough)."""
        steps = 0
        while True:
            result = step(self.state, self._actions(0))
            self.state = result.state
            steps += 1
            if result.done:
                return result, steps


class KernelMatch(Match):
    """`Match` with the game stepped by the compiled kernel (`env.compiled.kernel`) on a packed
    state, and the learner's planes built from it (`env.compiled.kernel_obs`): the same games, the
    same segments, the same reports (`tests/test_many_games.py` plays both side by side),
    at a fraction of the cost per frame. A `State` is unpacked only when asked for (an
    opponent that needs observations, a planner, the end of an episode)."""

    def __init__(self, game: str, opponent: str, seed: int | np.random.SeedSequence,
                 discount: float = 1.0, start_layout: str | None = None,
                 stratified: bool = False, recent_cells: bool = False) -> None:
        config = get_config(game)
        self._layout = layout(config)
        self._ws = Workspace(config)
        self._s = np.zeros(self._layout.size, dtype=np.int32)
        self._acts = np.zeros(config.num_agents, dtype=np.int64)
        self._state: State | None = None
        self._planes = PlaneEncoder(config, recent_cells=recent_cells)
        self._alive_at = int(self._layout.cfg[C_AGENT]) + AGENT_ALIVE
        super().__init__(game, opponent, seed, discount, start_layout, stratified,
                         recent_cells)
        # Static opponents always Stop: no observation needed.
        self._blind = [isinstance(o, StaticAgent) for o in self.opponents]
        # Compiled rule-based opponents read the packed state, all in one call per step:
        # their memories become rows of one array that call takes.
        self._compiled = [isinstance(o, CompiledRuleBasedAgent) for o in self.opponents]
        self._memories = np.zeros((config.num_agents, MEM_LEN), dtype=np.int64)
        self._seats = np.zeros(config.num_agents, dtype=np.int64)
        self._rule_args = None
        for i, opp in enumerate(self.opponents):
            if self._compiled[i]:
                self._memories[i] = opp.memory
                opp.memory = self._memories[i]
                self._rule_args = opp.packed_args

    @property
    def state(self) -> State:
        if self._state is None:
            self._state = unpack(self._s, self.config)
        return self._state

    @state.setter
    def state(self, value: State) -> None:
        pack(value, self._s)
        self._state = value

    def _new_episode(self) -> None:
        super()._new_episode()
        self._planes.reset(self.learner)

    def features(self, out: np.ndarray | None = None) -> np.ndarray:
        if out is None:
            n = self.config.board_size
            out = np.empty((self.planes, n, n), dtype=np.float32)
        return self._planes.encode(self._s, out)

    def _alive(self, agent: int) -> bool:
        return bool(self._s[self._alive_at + AGENT_FIELDS * agent])

    def advance(self, action: int) -> tuple[float, dict[str, Any] | None]:
        acts, learner = self._acts, self.learner
        acts[:] = 0
        seats = 0
        for i, opp in enumerate(self.opponents):
            if i == learner or self._blind[i] or not self._alive(i):
                continue
            if self._compiled[i]:
                self._seats[seats] = i
                seats += 1
                continue
            state = self.state
            obs = observe(state, i)
            acts[i] = int(ask(opp, obs, state))
        if seats:
            cfg, nb, masks, ints, bits = self._rule_args
            decide_seats(cfg, nb, masks, self._s, self._memories, self._seats, seats, acts,
                         ints, bits)
        if self.lapse > 0:
            self._lapse(acts)
        acts[learner] = int(action)
        ws, lay = self._ws, self._layout
        done = bool(step_inplace(lay.cfg, lay.neighbors, self._s, acts, ws.ints, ws.cells,
                                 ws.rewards, ws.deaths))
        self._state = None
        if not done and self._alive(learner):
            reward = float(ws.rewards[learner])
            self.reward += reward
            return reward, None
        # The episode may end here: judge it on the reference's outcome and info.
        state = self.state
        ref_done, rewards, info = outcome(state)
        info.update(death_info(ws.deaths))
        return self._judge(StepResult(state, rewards, ref_done, info))


def policy_probabilities(model: torch.nn.Module) -> Callable[[np.ndarray], np.ndarray]:
    """``features [B, 28, n, n] -> probs [B, 6]`` of the actor head, for MCTS rollouts with
    the network (PI-A3C-NN; 28 planes: simulated states have no recent cells)."""
    def probs(features: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32))
            return torch.softmax(model(x).logits, 1).numpy()
    return probs


def critic_values(model: torch.nn.Module) -> Callable[[np.ndarray], np.ndarray]:
    """``features [B, 28, n, n] -> values [B]`` of the critic head, for the planner's leaf
    values (`MCTSConfig.leaf_value`)."""
    def values(features: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32))
            return model(x).value.float().numpy()
    return values


# ----------------------------------------------------------------------------------------
# Several games in lockstep (one worker, N games, one batched acting forward per step)

BatchActor = Callable[..., "Sequence[int] | Choices"]
"""``act(features, games) -> actions``: ``features`` [B, P, n, n] holds the learner's
planes of the games ``games`` (indices into the collector's matches, in that order); one
action per game. With the action filter on, the collector calls ``act(features, games,
allowed)`` with ``allowed`` [B, 6] bool, and every action must be an allowed one. An actor
that also has imitation targets returns `Choices`."""


@dataclass
class Choices:
    """A batch actor's actions with a soft imitation target per game ([B, 6] float32, each
    row a distribution over the actions), which the segments keep as ``targets``."""

    actions: Sequence[int]
    targets: np.ndarray

    def __len__(self) -> int:
        return len(self.actions)


class BatchCollector:
    """Plays N matches in lockstep, each into its own segment of at most t_max steps.

    Every step, the planes of the games still in their segment are written straight into
    one preallocated batch tensor (``[t_max + 1, N, P, n, n]``, channels-last: row t of game
    g is its state before step t of the segment; row t_max holds the bootstrap states), the
    actor is asked once for all of them, and each game advances. A game whose episode ends closes its
    segment there (done, no bootstrap; its next episode has already begun) and waits for the
    others; after t_max steps the rest close with their bootstrap planes. So an update
    always has exactly N segments, each exactly what `collect` would give for that game, and
    with N = 1 it is `collect` itself.

    The segments' arrays are views of the batch buffer: valid until the next `collect`."""

    def __init__(self, matches: Sequence[Match], t_max: int, action_filter: bool = False
                 ) -> None:
        if not matches:
            raise ValueError("a collector needs at least one match")
        if t_max < 1:
            raise ValueError(f"t_max must be positive, got {t_max}")
        self.matches = list(matches)
        self.t_max = t_max
        n = self.matches[0].config.board_size
        planes = self.matches[0].planes
        if any(m.planes != planes for m in self.matches):
            raise ValueError("a collector's matches must all encode the same planes")
        count = len(self.matches)
        # Stored channels-last (NHWC) and seen as [t_max + 1, N, P, n, n]: the planes are
        # written where the network's channels-last convolutions read them, so no step
        # converts its batch. Acting on some of the games gathers their rows into a second
        # preallocated tensor through a preallocated index: no tensor is built per step.
        storage = torch.zeros((t_max + 1, count, n, n, planes), dtype=torch.float32)
        self.buffer = storage.permute(0, 1, 4, 2, 3)
        self._planes = self.buffer.numpy()
        self._gather = torch.empty_like(self.buffer[0])
        self._index = torch.zeros(count, dtype=torch.int64)
        self._index_np = self._index.numpy()
        rows = torch.zeros(((t_max + 1) * count, n, n, planes), dtype=torch.float32)
        self._rows = rows.permute(0, 3, 1, 2)  # the learning batch, channels-last too
        self._actions = np.zeros((t_max, count), dtype=np.int64)
        self._rewards = np.zeros((t_max, count), dtype=np.float32)
        self.action_filter = action_filter
        self._allowed = np.ones((t_max, count, 6), dtype=bool)
        self._targets = np.zeros((t_max, count, 6), dtype=np.float32)
        self._all = list(range(count))

    def collect(self, act: BatchActor) -> list[Segment]:
        """One segment per match (in match order)."""
        matches, planes, t_max = self.matches, self._planes, self.t_max
        count = len(matches)
        first = [m.state.step_count for m in matches]
        lengths = [0] * count
        episodes: list[list[dict[str, Any]]] = [[] for _ in range(count)]
        active = self._all
        with_targets = False
        for t in range(t_max):
            for g in active:
                matches[g].features(planes[t, g])
            if len(active) == count:
                x = self.buffer[t]
            else:
                k = len(active)
                self._index_np[:k] = active
                x = self._gather[:k]
                torch.index_select(self.buffer[t], 0, self._index[:k], out=x)
            if self.action_filter:
                allowed = self._allowed[t]
                for g in active:
                    allowed[g] = matches[g].allowed()
                chosen = act(x, active, allowed[active])
            else:
                chosen = act(x, active)
            if len(chosen) != len(active):
                raise ValueError(f"the actor gave {len(chosen)} actions for {len(active)} "
                                 f"games")
            if isinstance(chosen, Choices):
                self._targets[t, active] = chosen.targets
                with_targets, chosen = True, chosen.actions
            still = []
            for g, a in zip(active, chosen):
                a = int(a)
                if self.action_filter and not self._allowed[t, g, a]:
                    raise ValueError(f"the actor chose action {a} in game {g}, which the "
                                     f"action filter forbids")
                r, report = matches[g].advance(a)
                self._actions[t, g] = a
                self._rewards[t, g] = r
                lengths[g] = t + 1
                if report is None:
                    still.append(g)
                else:
                    episodes[g].append(report)
            active = still
            if not active:
                break
        for g in active:
            matches[g].features(planes[t_max, g])
        open_games = set(active)
        return [Segment(features=planes[:lengths[g], g],
                        actions=self._actions[:lengths[g], g].copy(),
                        rewards=self._rewards[:lengths[g], g].copy(),
                        first_step=first[g],
                        done=g not in open_games,
                        next_features=planes[t_max, g] if g in open_games else None,
                        episodes=episodes[g],
                        allowed=(self._allowed[:lengths[g], g].copy() if self.action_filter
                                 else None),
                        targets=(self._targets[:lengths[g], g].copy() if with_targets
                                 else None))
                for g in range(count)]

    def rows(self, segments: Sequence[Segment]) -> tuple[torch.Tensor, list[int]]:
        """The learning batch of this collector's last ``segments``: every frame, game by
        game, then the bootstrap states of the open segments, gathered from the buffer in
        one copy; and the row of each open segment's bootstrap state (-1 when done)."""
        t_max, count = self.t_max, len(self.matches)
        index: list[int] = []
        for g, seg in enumerate(segments):
            index.extend(range(g, len(seg) * count, count))
        boot = []
        for g, seg in enumerate(segments):
            if seg.next_features is None:
                boot.append(-1)
            else:
                boot.append(len(index))
                index.append(t_max * count + g)
        x = self._rows[:len(index)]
        torch.index_select(self.buffer.flatten(0, 1), 0, torch.as_tensor(index), out=x)
        return x, boot



def sample_actions(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action per row of ``probs`` [B, A] float64, drawn exactly as
    ``rng.choice(A, p=row / row.sum())`` draws it row after row (the same uniform per row,
    the same normalised cumulative sums, the same right-sided search), in one pass."""
    p = probs / probs.sum(axis=1, keepdims=True)
    cdf = np.cumsum(p, axis=1)
    cdf /= cdf[:, -1:]
    u = rng.random(len(p))
    return (cdf <= u[:, None]).sum(axis=1)


def network_actor(model: torch.nn.Module, rng: np.random.Generator, greedy: bool = False
                  ) -> BatchActor:
    """`network_chooser` for a batch: one forward for every game, no autograd."""
    def act(x: torch.Tensor, games: Sequence[int], allowed: np.ndarray | None = None
            ) -> np.ndarray:
        with torch.inference_mode():
            logits = model(x).logits
            if allowed is not None:
                logits = masked_logits(logits, torch.from_numpy(allowed))
            if greedy:
                return torch.argmax(logits, 1).numpy()
            probs = torch.softmax(logits.double(), 1).numpy()
        return sample_actions(probs, rng)
    return act
